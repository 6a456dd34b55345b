"""The benches' shared harness: run header, atomic JSON, image metrics, the james scan, schedule arguments.

Every ``scripts/bench_*.py`` imports it as ``import benchkit``: ``python scripts/bench_X.py``
puts ``scripts/`` first on ``sys.path``.  mitsuface itself comes from the environment (the
editable install, or ``PYTHONPATH=CHECKOUT`` to run another checkout's package).

* :func:`run_header` -- what ran where (commit, command line, machine, versions, load);
* :func:`write_result` -- a JSON result written atomically (never half a file);
* :func:`psnr`, :func:`ssim_lum` -- image scores over a mask, with one mask rule;
  :func:`ssim_rgb` -- whole-picture SSIM of sRGB pictures (Gaussian window);
* :func:`james_scan` -- the real scan ``../shared/data/scans/james`` in the model's frame;
* :func:`add_schedule_args` / :func:`schedule_from_args` -- ``--schedule``,
  ``--schedule-scale``, ``--set STAGE.KEY=VALUE``, ``--drop STAGE``
  (:meth:`mitsuface.fit.schedule.Schedule.with_overrides`).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
"""The checkout the scripts belong to."""
OUT = ROOT / "out"
"""Where the benches write by default."""
SHARED_DATA = ROOT.parent / "shared" / "data"
"""The data shared beside the checkout (scans, the Surrey Face Model, photos)."""
JAMES_DIR = SHARED_DATA / "scans" / "james"
"""The real scan: ``james.obj`` (+ ``.mtl``, ``james.jpg``) and its 68 landmarks ``james.ljson``."""


# ------------------------------------------------------------------ run header
def _git(*args: str) -> str | None:
    try:
        r = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def run_header() -> dict:
    """What ran where, for a result's ``"run"`` entry.

    Returns:
        ``script`` and ``argv`` (the command line after the script), ``commit`` (short
        hash of :data:`ROOT`, ``None`` outside git) and ``dirty`` (tracked files changed),
        ``time`` (local, ``%Y-%m-%d %H:%M:%S``), ``host``, ``platform``, ``processor``,
        ``cpus``, the versions of ``python``, ``numpy``, ``mitsuba``, ``drjit`` and
        ``mitsuface`` (from the installed distributions; nothing is imported), and
        ``load_average`` (1, 5, 15 min): the machine may be shared.
    """
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "script": Path(sys.argv[0]).name, "argv": sys.argv[1:],
        "commit": _git("rev-parse", "--short", "HEAD"), "dirty": None if status is None else bool(status),
        "time": time.strftime("%Y-%m-%d %H:%M:%S"), "host": platform.node(), "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
        "python": platform.python_version(),
        **{name: _version(name) for name in ("numpy", "mitsuba", "drjit", "mitsuface")},
        "load_average": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
    }


def _plain(o):
    """JSON for what ``json`` does not know: numpy scalars and arrays, paths; else ``float(o)``."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return float(o)


def write_result(path, doc: dict, *, indent: int = 1) -> Path:
    """Write ``doc`` as JSON to ``path`` atomically (a temporary file beside it, then a rename).

    The text is made before anything is written, so an unserialisable ``doc`` or a kill
    leaves the previous file whole.  Numpy scalars and arrays and paths are converted,
    other unknown objects by ``float``.  The folder is created.  Returns ``path``.
    """
    path = Path(path)
    text = json.dumps(doc, indent=indent, default=_plain) + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


# ------------------------------------------------------------------ metrics
def _pixels(mask) -> np.ndarray:
    """The one mask rule: the pixels where ``mask > 0.5`` (a boolean mask as it is; a float
    mask -- a product of soft masks and alpha tests -- thresholded at one half)."""
    return np.asarray(mask) > 0.5


def psnr(a: np.ndarray, b: np.ndarray, mask) -> float:
    """PSNR (dB, peak 1) between images ``a`` and ``b`` over the pixels of ``mask``.

    Args:
        a, b: (H, W, C) or (H, W) float images (linear RGB in the benches).
        mask: (H, W): the pixels where ``mask > 0.5`` count.  Each bench passes its own
            mask (the face region, alpha tests, a confidence split): they differ by bench.
    Returns:
        10 log10(1 / MSE), the MSE over every channel of those pixels and floored at
        1e-12 (a perfect match scores 120 dB, not inf); NaN when the mask selects no pixel.
    """
    m = _pixels(mask)
    if not m.any():
        return float("nan")
    mse = float(np.mean((a[m] - b[m]) ** 2))
    return 10.0 * math.log10(1.0 / max(mse, 1e-12))


LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
"""Rec. 709 luminance weights of linear RGB."""


def ssim_lum(a: np.ndarray, b: np.ndarray, mask, r: int = 3) -> float:
    """Mean SSIM of the luminance of (H, W, 3) linear RGB images over the pixels of ``mask``
    (the rule of :func:`psnr`), with a (2r+1)^2 box window (7x7 at r = 3) and the usual
    C1 = 0.01^2, C2 = 0.03^2 for peak 1.  NaN when the mask selects no pixel."""
    from mitsuface.imaging import box_blur

    m = _pixels(mask)
    if not m.any():
        return float("nan")
    x, y = a @ LUMINANCE, b @ LUMINANCE
    C1, C2 = 0.01 ** 2, 0.03 ** 2
    mx, my = box_blur(x, r), box_blur(y, r)
    sxx = box_blur(x * x, r) - mx * mx
    syy = box_blur(y * y, r) - my * my
    sxy = box_blur(x * y, r) - mx * my
    s = ((2 * mx * my + C1) * (2 * sxy + C2)) / ((mx * mx + my * my + C1) * (sxx + syy + C2))
    return float(s[m].mean())


def ssim_rgb(a: np.ndarray, b: np.ndarray) -> float:
    """Mean SSIM of two (H, W, 3) images in [0, 1] (Gaussian window sigma 1.5, 11 taps)."""
    from scipy.ndimage import gaussian_filter

    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    c1, c2 = 0.01 ** 2, 0.03 ** 2

    def f(v):
        return gaussian_filter(v, (1.5, 1.5, 0), truncate=3.5)

    mx, my = f(x), f(y)
    sxx, syy, sxy = f(x * x) - mx * mx, f(y * y) - my * my, f(x * y) - mx * my
    return float(np.mean(((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))))


def angle_deg(a, b) -> float:
    """The angle (degrees) between two 3-vectors (e.g. a fitted and a true light direction)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return math.degrees(math.acos(float(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1))))


# ------------------------------------------------------------------ the james scan
@dataclass(frozen=True)
class JamesScan:
    """The james scan moved into the model's frame.

    Attributes:
        vertices: (n, 3) float64, mm, model frame.
        triangles: (m, 3) int, the file's winding.
        texcoords: (k, 2) float32 UVs; face_texcoords: (m, 3) int32 UV indices per corner.
        texture: (H, W, 3) float32 linear RGB, the scan's photo texture.
        landmarks: (68, 3) float64, mm, model frame, iBUG order.
        to_model: the :class:`~mitsuface.model.rigid.Similarity` file frame -> model frame.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    texcoords: np.ndarray
    face_texcoords: np.ndarray
    texture: np.ndarray
    landmarks: np.ndarray
    to_model: object


ALIGNMENTS = {
    "rigid_inner": "rigid (no scale) on the 51 inner landmarks onto the mean face's landmark vertices "
                   "(model.vertices(model.mean_coefficients()); bench_real)",
    "similarity_68": "similarity on all 68 landmarks onto the shape mean's landmark vertices "
                     "(model.shape.mean; bench_texture)",
}
"""The alignments of :func:`james_scan`.  Each bench keeps the one its figures were measured with."""


def _align(model, landmarks: np.ndarray, align: str):
    from mitsuface.model.rigid import umeyama

    if align == "rigid_inner":
        inner = np.arange(17, 68)
        target = model.vertices(model.mean_coefficients())[model.ibug68]
        return umeyama(landmarks[inner], target[inner], with_scale=False)
    if align == "similarity_68":
        return umeyama(landmarks, model.shape.mean.reshape(-1, 3)[model.ibug68])
    raise ValueError(f"james_scan: align must be one of {sorted(ALIGNMENTS)}, got {align!r}")


def james_scan(model, align: str, *, fragments: bool = False, folder: Path = JAMES_DIR) -> JamesScan:
    """The real scan (``folder``/james.obj, its texture and 68 landmarks) in ``model``'s frame.

    Args:
        model: the morphable model whose frame the scan is moved into.
        align: a key of :data:`ALIGNMENTS`: ``"rigid_inner"`` or ``"similarity_68"``.
        fragments: read every piece of the OBJ (``io.mesh.load_mesh``: 6,393 vertices, with
            five loose fragments of 54 vertices at the back of the head, 21 cm from the nose;
            bench_real's reading) instead of the scan reader's main component
            (``io.scan.load_scan``: 6,339 vertices; bench_texture's).
    Returns:
        A :class:`JamesScan`.
    """
    from mitsuface.io.scan import load_scan, load_scan_landmarks

    folder = Path(folder)
    if fragments:
        from mitsuface.io.image import read_image
        from mitsuface.io.mesh import load_mesh

        mesh, texture = load_mesh(folder / "james.obj"), read_image(folder / "james.jpg")
    else:
        mesh = load_scan(folder / "james.obj")
        texture = mesh.texture
    lm = np.asarray(load_scan_landmarks(folder / "james.ljson"), np.float64)  # reordered to iBUG
    sim = _align(model, lm, align)
    return JamesScan(sim.apply(mesh.vertices), mesh.triangles, mesh.texcoords, mesh.face_texcoords, texture,
                     sim.apply(lm), sim)


# ------------------------------------------------------------------ schedule arguments
SCHEDULE_HELP = """\
--schedule FILE.toml (default: the default schedule), then --schedule-scale F (every
stage's iterations), then the edits: --set STAGE.KEY=VALUE (STAGE a stage name or *;
KEY a Stage field, weights.FIELD, weights.sigma_rho.VAR, lr.VAR, or free+ / free- with
comma-separated variables; repeatable) and --drop STAGE (repeatable), as
mitsuface.fit.schedule.Schedule.with_overrides reads them."""


def add_schedule_args(ap: argparse.ArgumentParser) -> None:
    """Add ``--schedule``, ``--schedule-scale`` (alias ``--scale``), ``--set`` and ``--drop`` to ``ap``."""
    g = ap.add_argument_group("schedule", SCHEDULE_HELP)
    g.add_argument("--schedule", default=None, metavar="TOML",
                   help="schedule file (mitsuface.fit.schedule.load_schedule; default: the default schedule)")
    g.add_argument("--schedule-scale", "--scale", dest="schedule_scale", type=float, default=None, metavar="F",
                   help="scale every stage's iterations (before --set)")
    g.add_argument("--set", action="append", default=[], metavar="STAGE.KEY=VALUE",
                   help="edit the schedule (repeatable)")
    g.add_argument("--drop", action="append", default=[], metavar="STAGE", help="remove a stage (repeatable)")


def schedule_from_args(args, final_resolution: int = 256, *, quick_scale: float | None = None):
    """The :class:`~mitsuface.fit.schedule.Schedule` that :func:`add_schedule_args`' options ask for.

    ``--schedule`` or ``default_schedule(final_resolution)``; scaled by ``--schedule-scale``,
    or by ``quick_scale`` when neither that nor ``--schedule`` is given; then ``--drop``
    and ``--set``.  A bad file or edit exits with its message (status 2).
    """
    from mitsuface.fit.schedule import default_schedule, load_schedule

    try:
        schedule = load_schedule(args.schedule) if args.schedule else default_schedule(final_resolution)
        scale = args.schedule_scale
        if scale is None and not args.schedule:
            scale = quick_scale
        if scale is not None:
            schedule = schedule.scaled(scale)
        return schedule.with_overrides(args.set, args.drop)
    except ValueError as e:  # InputFileError included
        print(f"{Path(sys.argv[0]).name}: {e}", file=sys.stderr)
        raise SystemExit(2) from None
