"""The compiled CPU kernels of ``jmvps.tsdf`` (``native/integrate.cc``, XLA FFI targets).

``integrate`` (the block activation and the per-voxel update) and ``render`` (the march and the
refinement) run either as XLA code (the reference, and the path on every other platform) or, on
CPU, as these custom calls inside the same jitted program (:func:`dispatch`). The C++ source
ships with the package and is compiled on first use with the system's C++ compiler against
jaxlib's FFI headers (``jax.ffi.include_dir()``), into ``$JMVPS_CACHE_DIR/native``, else
``$XDG_CACHE_HOME/jmvps/native``, else ``~/.cache/jmvps/native`` (one file per source / jaxlib /
compiler / CPU hash; a few seconds, once; a cache that cannot be written: the temporary folder).
When no compiler is found or the build fails, ``available()`` is False with the reason in
``unavailable_reason()``, and both use the XLA code (same result, slower: a warning says so
once). ``JMVPS_NATIVE=0`` turns the kernels off; ``TsdfConfig(native=False)`` does so per volume.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings
from typing import Optional

__all__ = ["available", "unavailable_reason", "library_path", "dispatch", "TARGET", "TARGET_ACTIVATE", "TARGET_CAST"]

TARGET = "jmvps_tsdf_integrate"
TARGET_ACTIVATE = "jmvps_tsdf_activate"
TARGET_CAST = "jmvps_tsdf_cast"
_SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "native", "integrate.cc")
# -march=native: the kernel is built where it runs (the host's CPU features are part of the cache
# key); -fno-trapping-math lets GCC vectorise the selects of the update (5.5 -> 3.3 ms per frame).
# GCC's default -ffp-contract=fast is kept on purpose: XLA:CPU contracts multiply-adds into FMAs
# too, and with it the ray cast matches XLA's depths exactly on 99.6-99.8 % of the hits (77-82 %
# with -ffp-contract=off). The compiler's contraction choices can change with the code around
# them, so a kernel edit may move results by float rounding (same build: bit-reproducible).
_FLAGS = ["-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno", "-fno-trapping-math", "-w"]

_lock = threading.Lock()
_state: dict = {}  # memo of the one build / load per process: {"ok": bool, "reason": str, "path": str}


def _cache_dir(environ=None) -> str:
    environ = os.environ if environ is None else environ
    base = environ.get("JMVPS_CACHE_DIR")
    if base and base.strip().lower() != "off":
        return os.path.join(os.path.abspath(os.path.expanduser(base)), "native")
    root = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "jmvps", "native")


def _compiler() -> Optional[str]:
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _cpu_features() -> bytes:
    try:
        with open("/proc/cpuinfo", "rb") as f:
            return b"".join(sorted({line for line in f if line.startswith((b"flags", b"Features", b"model name"))}))
    except OSError:
        import platform

        return platform.processor().encode()


def _build(cxx: str, include: str) -> str:
    with open(_SOURCE, "rb") as f:
        source = f.read()
    import jaxlib

    try:
        version = subprocess.run([cxx, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        version = ""
    key = hashlib.sha256(b"\0".join([source, jaxlib.__version__.encode(), version.encode(), " ".join(_FLAGS).encode(),
                                     sys.platform.encode(), os.uname().machine.encode(), _cpu_features()])).hexdigest()[:16]
    folder = _cache_dir()
    path = os.path.join(folder, f"tsdf_integrate_{key}.so")
    if os.path.exists(path):
        return path
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=folder)
    except OSError:  # a read-only cache: build into this user's temporary folder instead
        folder = os.path.join(tempfile.gettempdir(), f"jmvps-native-{os.getuid() if hasattr(os, 'getuid') else 0}")
        path = os.path.join(folder, f"tsdf_integrate_{key}.so")
        if os.path.exists(path):
            return path
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=folder)
    os.close(fd)
    try:
        cmd = [cxx, *_FLAGS, "-I", include, _SOURCE, "-o", tmp]
        print(f"jmvps.tsdf: compiling the TSDF integration kernel into {folder} (once) ...", file=sys.stderr, flush=True)
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if run.returncode != 0 and "-march=native" in cmd:  # a compiler / target without it
            cmd.remove("-march=native")
            run = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if run.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({run.returncode}):\n{run.stderr[-2000:]}")
        os.replace(tmp, path)  # atomic: a concurrent build of the same key writes the same file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def _load() -> dict:
    with _lock:
        if _state:
            return _state
        if os.environ.get("JMVPS_NATIVE", "1").strip().lower() in ("0", "off", "false", "no"):
            _state.update(ok=False, reason="turned off by JMVPS_NATIVE", path=None)
            return _state
        try:
            import jax

            cxx = _compiler()
            if cxx is None:
                raise RuntimeError("no C++ compiler found (set $CXX or install g++)")
            path = _build(cxx, jax.ffi.include_dir())
            lib = ctypes.cdll.LoadLibrary(path)
            jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.JmvpsTsdfIntegrate), platform="cpu")
            jax.ffi.register_ffi_target(TARGET_ACTIVATE, jax.ffi.pycapsule(lib.JmvpsTsdfActivate), platform="cpu")
            jax.ffi.register_ffi_target(TARGET_CAST, jax.ffi.pycapsule(lib.JmvpsTsdfCast), platform="cpu")
            _state.update(ok=True, reason="", path=path, lib=lib)
        except Exception as e:  # noqa: BLE001  (any build / load failure means: use the XLA loop)
            _state.update(ok=False, reason=f"{type(e).__name__}: {e}", path=None)
            warnings.warn(f"jmvps.tsdf: the compiled integration kernel is unavailable ({_state['reason']}); "
                          "integrating with the slower XLA loop (same result)", RuntimeWarning, stacklevel=3)
        return _state


def available() -> bool:
    """Whether the compiled CPU kernel is built, loaded and registered (builds it on first call)."""
    return bool(_load()["ok"])


def unavailable_reason() -> str:
    """Why :func:`available` is False ("" when it is True)."""
    return _load()["reason"]


def library_path() -> Optional[str]:
    """The loaded shared library, or None."""
    return _load()["path"]


def dispatch(enabled: bool, native, xla):
    """``native()`` on CPU and ``xla()`` elsewhere (``lax.platform_dependent``: the other branch is
    not compiled) when ``enabled`` (``TsdfConfig.native``) and the kernel is available, else
    ``xla()``. Both must return the same pytree of arrays."""
    if not (enabled and available()):
        return xla()
    from jax import lax

    return lax.platform_dependent(cpu=native, default=xla)
