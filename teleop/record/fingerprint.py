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
"""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import platform
import sys

PACKAGES = ("numpy", "pin", "placo", "mcap", "mcap-ros2-support", "rerun-sdk", "teleop", "zstandard")
KEYS = ("packages", "python", "python_implementation", "executable", "platform", "os_kernel", "machine",
        "ik_kernel", "cpu_model", "cpu_flags", "cpu_count", "cpu_affinity", "blas", "blas_core", "numpy_simd",
        "arithmetic_version")


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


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
