"""Choosing the Mitsuba variant, in entry points and test fixtures only (never at import).

Mitsuba's ``llvm_ad_rgb`` variant JIT-compiles through a shared libLLVM.  Seen on this
project's machines (Mitsuba 3.9.1 / Dr.Jit 1.5.0): LLVM 14 is refused, LLVM 15 and 16 make
the first render abort the whole process ("LLVM ERROR: Cannot select: fminimum", which
Python cannot catch), LLVM 19 works.  :func:`choose_variant` therefore looks for a
suitable libLLVM *before* Dr.Jit loads one, points ``DRJIT_LIBLLVM_PATH`` at it, and
otherwise raises :class:`RenderBackendError` saying what to install.  A library's version
is what the library itself reports when loaded in a child process (a file name such as
plain ``libLLVM.so`` says nothing, and loading LLVM 15/16 into this process could abort
it).
"""
from __future__ import annotations

import glob
import os
import re
from pathlib import Path

__all__ = ["choose_variant", "find_libllvm", "probe_llvm_version", "RenderBackendError", "MIN_LLVM",
           "current_variant", "set_deterministic"]

MIN_LLVM = 17
"""Oldest libLLVM major version accepted (15 and 16 crash on ``fminimum``)."""

_LIB_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib",
             "/usr/local/lib", "/opt/homebrew/opt/llvm/lib", "/usr/local/opt/llvm/lib")

_INSTALL_HINT = ("install a newer LLVM shared library: on Debian/Ubuntu `apt-get install libllvm19`, "
                 "on macOS `brew install llvm`; or point DRJIT_LIBLLVM_PATH at libLLVM.so (version "
                 f">= {MIN_LLVM})")


class RenderBackendError(RuntimeError):
    """No usable Mitsuba variant (missing or broken LLVM, no CUDA)."""


def _name_version(path: str) -> int | None:
    """The major version a file name suggests (only to order candidates; never trusted)."""
    m = re.search(r"libLLVM[-.]?(\d+)", os.path.basename(path))
    if m:
        return int(m.group(1))
    m = re.search(r"llvm[-@]?(\d+)", path)
    return int(m.group(1)) if m else None


_PROBE = r"""
import ctypes, re, sys
lib = ctypes.CDLL(sys.argv[1])
try:
    fn = lib.LLVMGetVersion
except AttributeError:
    fn = None
if fn is not None:
    v = (ctypes.c_uint * 3)()
    fn(ctypes.byref(v, 0), ctypes.byref(v, 4), ctypes.byref(v, 8))
    print("LLVM-VERSION", v[0], v[1], v[2], flush=True)
else:
    try:
        pv = lib._ZN4llvm2cl19PrintVersionMessageEv
    except AttributeError:
        print("LLVM-UNKNOWN", flush=True)
    else:
        pv()
"""
"""Run in a child process: loads the library and asks it for its version, with the C API's
``LLVMGetVersion`` (LLVM >= 16) or else ``llvm::cl::PrintVersionMessage`` (which prints
"LLVM version X.Y.Z").  A library that crashes when loaded takes only the child down."""

_PROBED: dict[tuple[str, int, int], tuple[int | None, str]] = {}


def probe_llvm_version(path: str, timeout_s: float = 30.0) -> tuple[int | None, str]:
    """Ask a libLLVM for its major version, in a child process.

    Returns:
        (major version or None, what was found: e.g. "LLVM 15.0.6", "not a loadable library").
    """
    import subprocess
    import sys

    real = os.path.realpath(path)
    try:
        st = os.stat(real)
    except OSError as e:
        return None, f"unreadable ({e.strerror})"
    key = (real, st.st_size, int(st.st_mtime))
    if key in _PROBED:
        return _PROBED[key]
    try:
        r = subprocess.run([sys.executable, "-I", "-S", "-c", _PROBE, real], capture_output=True, text=True,
                           timeout=timeout_s, env={"PATH": os.environ.get("PATH", "")})
    except subprocess.TimeoutExpired:
        res: tuple[int | None, str] = (None, f"no answer within {timeout_s:g} s")
    else:
        out = r.stdout
        m = re.search(r"LLVM-VERSION (\d+) (\d+) (\d+)", out) or re.search(r"LLVM version (\d+)\.(\d+)\.(\d+)", out)
        if m:
            res = (int(m.group(1)), "LLVM " + ".".join(m.groups()))
        elif r.returncode < 0:
            res = (None, f"a library that crashes when loaded (signal {-r.returncode})")
        elif "OSError" in r.stderr:
            last = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ""
            res = (None, f"not a loadable library ({last.removeprefix('OSError: ')})")
        else:
            res = (None, "a library that does not report an LLVM version")
    _PROBED[key] = res
    return res


def _llvm_version(path: str) -> int | None:
    """The major version the library itself reports (see :func:`probe_llvm_version`)."""
    return probe_llvm_version(path)[0]


def find_libllvm() -> tuple[str | None, list[tuple[str, int | None]]]:
    """The newest suitable libLLVM on this machine, and the candidates asked.

    Candidates are ordered by the version their names suggest (newest first) and asked
    for their real version one by one (:func:`probe_llvm_version`) until one is >= MIN_LLVM.

    Returns:
        (path or None, [(candidate path, major version reported or None), ...])
    """
    names: list[str] = []
    reals: set[str] = set()
    for d in _LIB_DIRS + tuple(glob.glob("/usr/lib/llvm-*/lib")):
        for p in sorted(glob.glob(os.path.join(d, "libLLVM*.so*")) + glob.glob(os.path.join(d, "libLLVM*.dylib"))):
            real = os.path.realpath(p)
            if real in reals or not os.path.isfile(real) or p.endswith(".a"):
                continue
            reals.add(real)
            names.append(p)
    names.sort(key=lambda p: -(_name_version(os.path.realpath(p)) or _name_version(p) or 0))
    seen: list[tuple[str, int | None]] = []
    for p in names:
        v = _llvm_version(p)
        seen.append((p, v))
        if v is not None and v >= MIN_LLVM:
            return p, seen
    return None, seen


_CHOSEN: str | None = None


def current_variant() -> str | None:
    return _CHOSEN


def choose_variant(prefer: str = "auto") -> str:
    """Select and return the Mitsuba variant; register mitsuface's plugins.

    Args:
        prefer: ``"auto"`` (CUDA when a GPU is usable, else LLVM), ``"cuda"``, ``"llvm"``,
            or a full variant name such as ``"llvm_ad_rgb"``.
    Raises:
        RenderBackendError: no usable variant, with what to install.
    """
    global _CHOSEN
    wanted = {"auto": ["cuda_ad_rgb", "llvm_ad_rgb"], "cuda": ["cuda_ad_rgb"],
              "llvm": ["llvm_ad_rgb"]}.get(prefer, [prefer])
    if _CHOSEN is not None and _CHOSEN in wanted:
        return _CHOSEN
    errors = []
    for variant in wanted:
        if variant.startswith("llvm"):
            env = os.environ.get("DRJIT_LIBLLVM_PATH")
            if env:
                if not Path(env).exists():
                    errors.append(f"DRJIT_LIBLLVM_PATH={env} does not exist")
                    continue
                v, found = probe_llvm_version(env)
                if v is None:
                    errors.append(f"DRJIT_LIBLLVM_PATH={env} is {found}")
                    continue
                if v < MIN_LLVM:
                    errors.append(f"DRJIT_LIBLLVM_PATH={env} is {found} (it says so itself), "
                                  f"which Dr.Jit 1.5 refuses or crashes on")
                    continue
            else:
                path, seen = find_libllvm()
                if path is None:
                    found = ", ".join(f"{p} (LLVM {v})" if v is not None else f"{p} ({probe_llvm_version(p)[1]})"
                                      for p, v in seen) or "none"
                    errors.append(f"no libLLVM >= {MIN_LLVM} found (found: {found})")
                    continue
                os.environ["DRJIT_LIBLLVM_PATH"] = path
        if variant.startswith("cuda") and prefer == "auto" and not _cuda_present():
            errors.append("no CUDA driver")
            continue
        try:
            import mitsuba as mi

            mi.set_variant(variant)
        except (ImportError, AttributeError, RuntimeError) as e:
            errors.append(f"{variant}: {e}")
            continue
        from . import plugins

        plugins.register()
        _CHOSEN = variant
        return variant
    raise RenderBackendError("no usable Mitsuba variant (" + "; ".join(errors) + "); " + _INSTALL_HINT)


def _cuda_present() -> bool:
    if os.environ.get("MITSUFACE_NO_CUDA"):
        return False
    return any(Path(p).exists() for p in ("/dev/nvidia0", "/dev/nvidiactl")) or bool(
        glob.glob("/usr/lib/x86_64-linux-gnu/libcuda.so*") and os.path.exists("/proc/driver/nvidia"))


def set_deterministic() -> None:
    """Make renders and fits bitwise reproducible: Dr.Jit on one thread.

    Dr.Jit's LLVM backend splits kernels over a thread pool; reductions and the scatter-adds
    of the backward pass then add floating-point numbers in an order that changes from run
    to run, and the fit amplifies those last-bit differences.  On one thread the order is
    fixed.  Call after :func:`choose_variant`.  Costs the parallel speed-up (see README).
    On CUDA this does not make atomics ordered; it is meant for the CPU variant.
    """
    import drjit as dr

    dr.set_thread_count(1)
