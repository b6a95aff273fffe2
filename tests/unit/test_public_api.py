"""The public API of each package: its ``__all__`` (teleop._exports), every name of which imports.

The names are imported on first use (PEP 562), so importing a package imports none of its modules: the CLI's
start-up stays cheap. No exported name is that of a submodule of its package (an import of the submodule would
rebind the name on the package: teleop.replay is a module, so replay() is reached as teleop.replay.replay).
"""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys

import pytest

PACKAGES = ("teleop", "teleop.ik", "teleop.control", "teleop.record", "teleop.sources", "teleop.net",
            "teleop.bench")


@pytest.mark.parametrize("package", PACKAGES)
def test_every_exported_name_imports(package):
    pkg = importlib.import_module(package)
    names = pkg.__all__
    assert names and all(isinstance(n, str) for n in names) and len(set(names)) == len(names)
    submodules = {m.name for m in pkgutil.iter_modules(pkg.__path__)}
    for name in names:
        assert name not in submodules, f"{package}.{name} is also a submodule's name"
        ns: dict = {}
        exec(f"from {package} import {name}", ns)  # noqa: S102 - the names are this package's own
        assert ns[name] is getattr(pkg, name), name
        assert getattr(ns[name], "__module__", package).startswith("teleop"), name
        assert name in dir(pkg)
    star: dict = {}
    exec(f"from {package} import *", star)  # noqa: S102
    assert set(names) <= set(star)
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        getattr(pkg, "no_such_name")


def test_the_names_are_where_the_docs_say():
    import teleop
    from teleop.control.controller import Controller, ControllerParams
    from teleop.control.loop import FixedRateLoop
    from teleop.ik.solve import IKResult, solve
    from teleop.record.recorder import Recorder
    from teleop.replay import load_log
    from teleop.robot import Robot

    assert (teleop.Robot, teleop.solve, teleop.IKResult, teleop.Controller, teleop.ControllerParams,
            teleop.FixedRateLoop, teleop.Recorder, teleop.load_log) == (
        Robot, solve, IKResult, Controller, ControllerParams, FixedRateLoop, Recorder, load_log)
    import teleop.control
    import teleop.ik
    import teleop.record
    assert teleop.control.ControllerParams is ControllerParams and teleop.record.Recorder is Recorder
    assert teleop.ik.IKResult is IKResult
    # the modules of the same name as their main function stay modules
    import teleop.compare
    import teleop.ik.solve
    import teleop.replay
    assert all(type(m).__name__ == "module" for m in (teleop.replay, teleop.compare, teleop.ik.solve))
    assert teleop.replay.replay.__module__ == "teleop.replay" and teleop.compare.compare.__module__ == "teleop.compare"


def test_importing_the_packages_imports_none_of_their_modules():
    """Lazy: `import teleop` and the subpackages import no numpy (nor anything heavier)."""
    code = ("import sys; import " + ", ".join(PACKAGES) + "; "
            "print(sorted(m for m in ('numpy', 'pinocchio', 'rerun', 'zenoh', 'mcap') if m in sys.modules)); "
            "print(sorted(m for m in sys.modules if m.startswith('teleop')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    heavy, mods = out.stdout.strip().splitlines()
    assert heavy == "[]"
    assert set(eval(mods)) == set(PACKAGES) | {"teleop._exports", "teleop.errors"}  # noqa: S307
