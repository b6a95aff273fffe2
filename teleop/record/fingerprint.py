"""The environment fingerprint written into every log: what could make a replay differ bit for bit.

``fingerprint() -> dict`` (JSON-able) with the keys
    packages     {distribution: version or None}: numpy, pin, placo, mcap, mcap-ros2-support,
                 rerun-sdk, teleop, zstandard
    python       sys.version; ``python_implementation``; ``executable``
    platform     platform.platform(); ``os_kernel`` (uname release and version), ``machine``
    ik_kernel    the IK code path of the run: "compiled" (the C++ kernel) or "numpy"; when not given, "compiled"
                 when the kernel is built and loads, else "numpy"
    cpu_model    /proc/cpuinfo "model name" (or platform.processor()); ``cpu_flags`` (space-separated);
                 ``cpu_count`` and ``cpu_affinity`` (os.sched_getaffinity, when available)
    blas         numpy.show_config(mode="dicts") "Build Dependencies" (BLAS/LAPACK name, version,
                 found, include/lib dirs...), or None on a numpy without it
    blas_core    the kernels OpenBLAS chose at runtime for this CPU (its get_corename(), e.g. "Haswell",
                 "SkylakeX"; a DYNAMIC_ARCH build picks them per CPU, and two cores can round differently
                 with the same build), or None when numpy's BLAS is not a loaded OpenBLAS
    numpy_simd   numpy's SIMD extensions found at runtime (baseline and dispatched), when available
    arithmetic_version   the controller arithmetic's version (teleop.control.safety.ARITHMETIC_VERSION, an
                 integer bumped by any change that alters a tick's bits; the C++ kernel reports the same)
Nothing here is read at import time; a missing piece is None, never an exception.

``compare_fingerprints(recorded, current)``: which of the fields a bit-identical replay depends on
(FINGERPRINT_FIELDS) differ between a log's fingerprint and this process's; ``arithmetic_note`` the sentence
saying the log's controller arithmetic is not this code's.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import json
import os
import platform
import sys
from pathlib import Path

PACKAGES = ("numpy", "pin", "placo", "mcap", "mcap-ros2-support", "rerun-sdk", "teleop", "zstandard")
KEYS = ("packages", "python", "python_implementation", "executable", "platform", "os_kernel", "machine",
        "ik_kernel", "cpu_model", "cpu_flags", "cpu_count", "cpu_affinity", "blas", "blas_core", "numpy_simd",
        "arithmetic_version")
# fingerprint fields a bit-identical replay depends on; the others (paths, CPU count / affinity) do not
FINGERPRINT_FIELDS = ("packages", "python", "python_implementation", "platform", "os_kernel", "machine",
                      "ik_kernel", "cpu_model", "cpu_flags", "blas", "blas_core", "numpy_simd",
                      "arithmetic_version")
# the fields naming the libraries the arithmetic runs on: a difference there can change the bits without any
# change of ours (each package version, "packages.NAME", and the BLAS build and its runtime kernels)
LIBRARY_FIELDS = ("blas", "blas_core")
# a log whose fingerprint has no "arithmetic_version" was made before it existed: controller arithmetic v1
UNVERSIONED_ARITHMETIC = 1
FINGERPRINT_IGNORED = ("executable", "cpu_count", "cpu_affinity")
_BLAS_KEYS = ("name", "version", "found", "openblas configuration")  # not the include / lib directories


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware", "processor\t: arm")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info() -> dict:
    """Where a benchmark or a comparison ran: platform, CPU model (from /proc/cpuinfo), CPU count, Python and
    libraries (the short form of the fingerprint, for reports)."""
    return {"platform": platform.platform(), "machine": platform.machine(), "cpu": _cpu_model(),
            "cpu_count": os.cpu_count(), "python": platform.python_version(),
            "implementation": sys.implementation.name,
            "versions": {d: _version(d) for d in ("teleop", "numpy", "pin", "placo")}}


def _cpuinfo() -> tuple[str | None, str | None]:
    model = flags = None
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if model is None and key in ("model name", "Model", "cpu model"):
                    model = value.strip()
                elif flags is None and key in ("flags", "Features"):
                    flags = " ".join(value.split())
                if model is not None and flags is not None:
                    break
    except OSError:
        pass
    return model or (platform.processor() or None), flags


def _blas() -> tuple[dict | None, dict | None]:
    try:
        import numpy as np
        cfg = np.show_config(mode="dicts")
    except Exception:  # older numpy: no mode="dicts"
        return None, None
    if not isinstance(cfg, dict):
        return None, None
    return cfg.get("Build Dependencies"), cfg.get("SIMD Extensions")


def _blas_core() -> str | None:
    """OpenBLAS's runtime core name, from the OpenBLAS library numpy loaded (found in /proc/self/maps)."""
    try:
        import ctypes

        import numpy  # noqa: F401  (loads its BLAS)
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as f:
            libs = sorted({line.split(None, 5)[5].strip() for line in f
                           if "openblas" in line.lower() and len(line.split(None, 5)) == 6})
        for path in libs:
            lib = ctypes.CDLL(path)  # already loaded: the same handle
            for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename",
                         "openblas_get_corename64_", "openblas_get_corename"):
                fn = getattr(lib, name, None)
                if fn is not None:
                    fn.restype = ctypes.c_char_p
                    core = fn()
                    return core.decode(errors="replace").strip() if core else None
    except Exception:  # no /proc, no ctypes, an odd library: the field is None
        return None
    return None


def _ik_kernel() -> str:
    try:
        return "compiled" if importlib.import_module("teleop.ik.kernel").available() else "numpy"
    except Exception:
        return "numpy"


def _arithmetic_version() -> int:
    from teleop.control.safety import ARITHMETIC_VERSION
    return ARITHMETIC_VERSION


def fingerprint(ik_kernel: str | None = None) -> dict:
    """The environment of this process (see the module docstring for the keys)."""
    model, flags = _cpuinfo()
    blas, simd = _blas()
    uname = platform.uname()
    try:
        affinity = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = None
    return {
        "packages": {p: _version(p) for p in PACKAGES},
        "python": sys.version,
        "python_implementation": platform.python_implementation(),
        "executable": sys.executable,
        "platform": platform.platform(),
        "os_kernel": f"{uname.system} {uname.release} {uname.version}",
        "machine": uname.machine,
        "ik_kernel": ik_kernel or _ik_kernel(),
        "cpu_model": model,
        "cpu_flags": flags,
        "cpu_count": os.cpu_count(),
        "cpu_affinity": affinity,
        "blas": blas,
        "blas_core": _blas_core(),
        "numpy_simd": simd,
        "arithmetic_version": _arithmetic_version(),
    }


# ------------------------------------------------------------------------------------- comparing
def _fp_norm(name: str, v):
    if name == "blas" and isinstance(v, dict):
        return {lib: ({k: d.get(k) for k in _BLAS_KEYS} if isinstance(d, dict) else d) for lib, d in v.items()}
    return v


def compare_fingerprints(recorded: dict, current: dict | None = None) -> dict:
    """Which fields that matter for a bit-identical replay differ between the log's fingerprint and this
    process's (teleop.record.fingerprint.fingerprint()). Package versions are compared one by one
    ("packages.numpy"); BLAS by name, version and configuration (not its paths)."""
    if current is None:
        current = fingerprint()
    current = json.loads(json.dumps(current, sort_keys=True, default=str))  # as the log stores it
    recorded = recorded or {}
    if recorded and "arithmetic_version" not in recorded:
        recorded = {**recorded, "arithmetic_version": UNVERSIONED_ARITHMETIC}
    differs, details = [], {}
    for name in FINGERPRINT_FIELDS:
        a, b = _fp_norm(name, recorded.get(name)), _fp_norm(name, current.get(name))
        if name == "packages" and isinstance(a, dict) and isinstance(b, dict):
            for pkg in sorted(set(a) | set(b)):
                if a.get(pkg) != b.get(pkg):
                    differs.append(f"packages.{pkg}")
                    details[f"packages.{pkg}"] = {"recorded": a.get(pkg), "current": b.get(pkg)}
        elif a != b:
            differs.append(name)
            details[name] = {"recorded": a, "current": b}
    ignored = [k for k in FINGERPRINT_IGNORED if recorded.get(k) != current.get(k)]
    return {"match": not differs and bool(recorded), "recorded": bool(recorded), "differs": differs,
            "details": details, "ignored_differences": ignored,
            "libraries_differ": [k for k in differs if k.startswith("packages.") or k in LIBRARY_FIELDS],
            "arithmetic_version": {"recorded": recorded.get("arithmetic_version"),
                                   "current": current.get("arithmetic_version")}}


def arithmetic_note(fp: dict) -> str | None:
    """The sentence saying the log's controller arithmetic is not this code's (None when they are the same or
    the log has no fingerprint); fp: compare_fingerprints' result."""
    v = fp.get("arithmetic_version") or {}
    if not fp.get("recorded") or v.get("recorded") == v.get("current"):
        return None
    return (f"the recording was made with controller arithmetic v{v.get('recorded')}, this code is "
            f"v{v.get('current')}: the replay is not expected to be bit-identical (remake the recording)")
