"""iBUG ``.pts`` landmark files.

Coordinate convention (used everywhere inside mitsuface for 2-D image points):
continuous pixel coordinates, x to the right, y down, origin at the top-left *corner* of
the top-left pixel, so pixel (column i, row j) covers [i, i+1) x [j, j+1) and has its
centre at (i + 0.5, j + 0.5).

iBUG ``.pts`` files (300-W, Multi-PIE, menpo) store 1-based pixel-centre coordinates:
the centre of the top-left pixel is (1, 1).  Hence

    internal = pts - 0.5        (reading)
    pts = internal + 0.5        (writing)

File layout::

    version: 1
    n_points:  68
    {
    x y
    ...
    }
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import InputFileError
from .image import atomic_output

__all__ = ["read_pts", "write_pts", "PTS_OFFSET"]

PTS_OFFSET = 0.5
"""What is added to internal coordinates to get ``.pts`` coordinates (1-based centres)."""


def read_pts(path, expected: int | None = 68) -> np.ndarray:
    """Read an iBUG ``.pts`` file into internal image coordinates.

    Args:
        path: the ``.pts`` file.
        expected: number of points required (68 for iBUG); ``None`` accepts any count
            that matches the ``n_points`` header.
    Returns:
        (n, 2) float64, internal pixel coordinates (x right, y down, origin at the
        top-left corner of the image): ``.pts`` values minus 0.5.
    Raises:
        InputFileError: missing file, missing ``{``/``}``, a line that is not two
            numbers, a point count differing from the header or from ``expected``, or a
            degenerate set (3 or more points on one spot or on one line).
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "an iBUG .pts landmark file", "no such file")
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        raise InputFileError(path, "an iBUG .pts landmark file (text)", "binary data") from None
    lines = [ln.strip() for ln in text.splitlines()]
    header_n = None
    for ln in lines:
        if ln.lower().startswith("n_points"):
            try:
                header_n = int(ln.split(":", 1)[1])
            except (IndexError, ValueError):
                raise InputFileError(path, "a header line 'n_points: <count>'", repr(ln)) from None
            break
    try:
        start = lines.index("{")
    except ValueError:
        raise InputFileError(path, "a '{' line opening the point list", "no '{'") from None
    try:
        end = lines.index("}", start + 1)
    except ValueError:
        raise InputFileError(path, "a '}' line closing the point list", "no '}' after the '{'") from None
    points = []
    for lineno, ln in enumerate(lines[start + 1:end], start=start + 2):
        if not ln:
            continue
        parts = ln.split()
        try:
            if len(parts) != 2:
                raise ValueError
            x, y = float(parts[0]), float(parts[1])
        except ValueError:
            raise InputFileError(path, "lines of two numbers 'x y' between '{' and '}'",
                                 f"line {lineno}: {ln!r}") from None
        if not (np.isfinite(x) and np.isfinite(y)):
            raise InputFileError(path, "finite coordinates", f"line {lineno}: {ln!r}")
        points.append((x, y))
    n = len(points)
    want = expected if expected is not None else header_n
    if (header_n is not None and header_n != n) or (want is not None and n != want):
        hdr = f"n_points header says {header_n}" if header_n is not None else "no n_points header"
        raise InputFileError(path, f"{want} points" if want is not None else f"{n} points",
                             f"{n} points between the braces ({hdr})")
    pts = np.asarray(points, dtype=np.float64).reshape(n, 2)
    _check_spread(path, pts)
    return pts - PTS_OFFSET


MIN_LANDMARK_EXTENT_PX = 4.0
"""Smallest width and height (px) of a set of 3 or more landmarks; less is a degenerate file."""
MIN_LANDMARK_ASPECT = 0.01
"""Smallest ratio of the point cloud's minor to major axis; less means the points lie on a line."""


def _check_spread(path: Path, pts: np.ndarray) -> None:
    """Refuse degenerate point sets (all points at one place or on one line)."""
    if len(pts) < 3:
        return
    extent = pts.max(axis=0) - pts.min(axis=0)
    if extent.min() < MIN_LANDMARK_EXTENT_PX:
        raise InputFileError(path, f"landmarks spread over at least {MIN_LANDMARK_EXTENT_PX:g} px in x and y",
                             f"a degenerate point set {extent[0]:.3g} x {extent[1]:.3g} px")
    sv = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    if sv[1] < MIN_LANDMARK_ASPECT * sv[0]:
        raise InputFileError(path, "landmarks spread over an area (a face)",
                             "points that lie on one line")


def write_pts(path, points) -> Path:
    """Write internal image coordinates as an iBUG ``.pts`` file (atomically).

    Args:
        points: (n, 2) internal pixel coordinates; 0.5 is added on writing.
    Returns:
        The path written.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must be (n, 2), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points contain NaN or infinity; refusing to write them")
    q = p + PTS_OFFSET
    body = "".join(f"{x:.6f} {y:.6f}\n" for x, y in q)
    text = f"version: 1\nn_points:  {p.shape[0]}\n{{\n{body}}}\n"
    path = Path(path)
    with atomic_output(path, ".pts") as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path
