"""Atomic output: write beside the target, then move over it only on success.

:func:`atomic_output` does this for one file, :func:`atomic_folder` for a folder of
results (a fit's outputs), which replaces the earlier folder as a set: the new folder is
built complete beside the target and swapped in; the old one is moved aside by the same
swap and removed only afterwards, so no stale file of the old result survives and the
target is never half old, half new.

Every temporary file or folder in use is listed in a registry, so that an entry point
interrupted by a signal can remove the ones a ``finally`` did not reach
(:func:`remove_temporaries`).

Test hook: when the environment variable ``MITSUFACE_TEST_PAUSE_BEFORE_SWAP`` holds a
number of seconds, :func:`atomic_folder` prints ``mitsuface: test hook: pausing before
replacing PATH`` to stderr and sleeps that long after the new folder is complete and
before the swap (used by the signal tests to interrupt a run while it is writing; nothing
else reads it).
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_output", "atomic_folder", "remove_temporaries", "live_temporaries", "PAUSE_ENV",
           "RESULT_MARKER", "is_replaceable_result"]

PAUSE_ENV = "MITSUFACE_TEST_PAUSE_BEFORE_SWAP"
RESULT_MARKER = ".mitsuface-result"
"""A small file :func:`atomic_folder` puts in every folder it writes: the folder is a result
set that the next run into it may replace as a whole (a folder without it, holding other
files, is refused by the command line's checks)."""


def is_replaceable_result(path) -> bool:
    """Whether folder ``path`` may be replaced as a set: empty, marked, or an earlier fit."""
    p = Path(path)
    if not p.is_dir():
        return False
    names = {e.name for e in p.iterdir()}
    return not names or RESULT_MARKER in names or "params.json" in names

_LIVE: set[Path] = set()
"""Temporary files and folders currently in use by the atomic writers."""


def live_temporaries() -> list[Path]:
    return sorted(_LIVE)


def remove_temporaries() -> list[Path]:
    """Remove every registered temporary file/folder still present; return those removed."""
    removed = []
    for p in list(_LIVE):
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            elif p.exists():
                p.unlink()
            removed.append(p)
        except OSError:
            pass
        _LIVE.discard(p)
    return removed


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_output(path, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success move it over ``path``.

    If the body raises, the temporary file is removed and ``path`` is left untouched.
    ``suffix`` keeps the extension for libraries that choose the format from it.  The
    final file gets the usual permissions (0666 less the umask), not mkstemp's 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp" + suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    _LIVE.add(tmp_path)
    try:
        yield tmp_path
        os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()
        _LIVE.discard(tmp_path)


@contextlib.contextmanager
def _signals_blocked() -> Iterator[None]:
    """SIGINT/SIGTERM held back (delivered on exit) around a few renames; main thread only."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


_RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux renameat2 RENAME_EXCHANGE); False if unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd = -100
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (22, 38, 95):  # EINVAL, ENOSYS, EOPNOTSUPP: the file system cannot exchange
        return False
    raise OSError(err, os.strerror(err), str(b))


def _test_pause(path: Path) -> None:
    s = os.environ.get(PAUSE_ENV)
    if not s:
        return
    try:
        seconds = float(s)
    except ValueError:
        raise ValueError(f"environment variable {PAUSE_ENV}: expected seconds (a number), found {s!r}") from None
    sys.stderr.write(f"mitsuface: test hook: pausing before replacing {path}\n")  # one write: one whole line
    sys.stderr.flush()
    time.sleep(seconds)


@contextlib.contextmanager
def atomic_folder(path) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``path``; on success it replaces ``path`` as a set.

    The earlier folder at ``path`` (if any) is swapped out in one step (or two renames
    where the file system cannot exchange) and removed afterwards; SIGINT/SIGTERM are
    held back during the swap.  If the body raises (or a signal interrupts it), the
    temporary folder is removed and ``path`` is left untouched.

    Raises:
        NotADirectoryError: ``path`` exists and is not a folder.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(20, "not a folder", str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.new.", dir=path.parent))
    _LIVE.add(tmp)
    old: Path | None = None
    try:
        yield tmp
        (tmp / RESULT_MARKER).write_text("a result folder written by mitsuface: the next run into it replaces "
                                         "it as a whole\n")
        _test_pause(path)
        os.chmod(tmp, 0o777 & ~_umask())
        with _signals_blocked():
            if path.exists():
                if _exchange(tmp, path):
                    old = tmp  # after the exchange the temporary name holds the old result
                else:
                    old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=path.parent))
                    os.rmdir(old)
                    _LIVE.add(old)
                    os.rename(path, old)
                    os.rename(tmp, path)
            else:
                os.rename(tmp, path)
        if old is not None:
            _remove(old)
    finally:
        for p in (tmp, old):
            if p is not None:
                if p != path:
                    _remove(p)
                _LIVE.discard(p)


def _remove(p: Path) -> None:
    """Remove a folder (or the symlink that was swapped out in its place)."""
    if p.is_symlink() or p.is_file():
        p.unlink(missing_ok=True)
    elif p.exists():
        shutil.rmtree(p, ignore_errors=True)
