"""Choosing the Mitsuba variant, in entry points and test fixtures only (never at import).

Mitsuba's ``llvm_ad_rgb`` variant JIT-compiles through a shared libLLVM.  Seen on this
project's machines (Mitsuba 3.9.1 / Dr.Jit 1.5.0): LLVM 14 is refused, LLVM 15 and 16 make
the first render abort the whole process ("LLVM ERROR: Cannot select: fminimum", which
Python cannot catch), LLVM 19 works.  :func:`choose_variant` therefore looks for a
suitable libLLVM *before* Dr.Jit loads one, points ``DRJIT_LIBLLVM_PATH`` at it, and
otherwise raises :class:`RenderBackendError` saying what to install.
"""
from __future__ import annotations

import glob
import os
import re
from pathlib import Path

__all__ = ["choose_variant", "find_libllvm", "RenderBackendError", "MIN_LLVM", "current_variant"]

MIN_LLVM = 17
"""Oldest libLLVM major version accepted (15 and 16 crash on ``fminimum``)."""

_LIB_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib",
             "/usr/local/lib", "/opt/homebrew/opt/llvm/lib", "/usr/local/opt/llvm/lib")

_INSTALL_HINT = ("install a newer LLVM shared library: on Debian/Ubuntu `apt-get install libllvm19`, "
                 "on macOS `brew install llvm`; or point DRJIT_LIBLLVM_PATH at libLLVM.so (version "
                 f">= {MIN_LLVM})")


class RenderBackendError(RuntimeError):
    """No usable Mitsuba variant (missing or broken LLVM, no CUDA)."""


def _llvm_version(path: str) -> int | None:
    m = re.search(r"libLLVM[-.]?(\d+)", os.path.basename(path))
    if m:
        return int(m.group(1))
    m = re.search(r"llvm[-@]?(\d+)", path)
    return int(m.group(1)) if m else None


def find_libllvm() -> tuple[str | None, list[tuple[str, int | None]]]:
    """The newest suitable libLLVM on this machine, and every candidate seen.

    Returns:
        (path or None, [(candidate path, major version or None), ...])
    """
    seen: list[tuple[str, int | None]] = []
    for d in _LIB_DIRS + tuple(glob.glob("/usr/lib/llvm-*/lib")):
        for p in sorted(glob.glob(os.path.join(d, "libLLVM*.so*")) + glob.glob(os.path.join(d, "libLLVM*.dylib"))):
            if any(p == s for s, _ in seen):
                continue
            seen.append((p, _llvm_version(p)))
    good = [(v, p) for p, v in seen if v is not None and v >= MIN_LLVM]
    if not good:
        return None, seen
    return max(good)[1], seen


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
                v = _llvm_version(str(Path(env).resolve()))
                if not Path(env).exists():
                    errors.append(f"DRJIT_LIBLLVM_PATH={env} does not exist")
                    continue
                if v is not None and v < MIN_LLVM:
                    errors.append(f"DRJIT_LIBLLVM_PATH={env} is LLVM {v}, which crashes Dr.Jit 1.5")
                    continue
            else:
                path, seen = find_libllvm()
                if path is None:
                    found = ", ".join(f"{Path(p).name} ({v})" for p, v in seen) or "none"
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
