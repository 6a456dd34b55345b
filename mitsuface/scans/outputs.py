"""Files and pictures of a registration (:func:`write_registration`).

Written into the output folder (first into a temporary folder beside it, then moved into
place, so a failure leaves an existing folder as it was):

* ``registered.ply`` — the registered mesh in the scan's coordinates, per-vertex colour
  transferred from the scan (black where the scan had no data);
* ``registered.obj`` + ``.mtl`` + ``registered.png`` — the same mesh with the model's UVs
  and the UV texture map; ``texture_mask.png`` — white where the scan had data;
* ``coefficients.json`` — the model fit (RenderParameters with the model id);
* ``residual.txt`` — distance per vertex to the scan, mm (``nan`` where no data), and
  ``residual.png`` — the registered face coloured by it (0 to ``RESIDUAL_SCALE_MM``);
* ``landmarks.txt`` — the registered model's 68 landmark vertices, scan coordinates;
* ``scan_landmarks.txt`` — the scan's landmarks used (from the file, or detected);
* ``report.png`` — scan | registered | overlay | residual, front and side views;
* ``registration.json`` — format, version, model id, the similarity, figures, notes.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..io.image import write_png
from ..io.mesh import save_mesh
from ..io.scan import check_landmarks_on_scan, load_scan, load_scan_landmarks, scan_vertex_colors
from ..model.preview import BACKGROUND, render_preview
from ..params import RenderParameters
from .auto_landmarks import scan_landmarks_auto
from .register import REGISTRATION_FORMAT, REGISTRATION_VERSION, RegistrationSettings, face_region, register_scan

__all__ = ["write_registration", "report_image", "residual_colors", "RESIDUAL_SCALE_MM"]

RESIDUAL_SCALE_MM = 3.0
"""Residuals at or above this are shown at the top of the colour ramp."""


def residual_colors(residual_mm, scale_mm: float = RESIDUAL_SCALE_MM) -> np.ndarray:
    """Linear RGB ramp blue (0) -> green -> yellow -> red (>= scale); grey for NaN."""
    r = np.asarray(residual_mm, np.float64)
    t = np.clip(np.nan_to_num(r, nan=0.0) / scale_mm, 0, 1)
    stops = np.array([[0.02, 0.05, 0.6], [0.02, 0.6, 0.1], [0.9, 0.8, 0.02], [0.8, 0.02, 0.01]])
    x = t * (len(stops) - 1)
    i = np.minimum(np.floor(x).astype(int), len(stops) - 2)
    f = (x - i)[:, None]
    c = stops[i] * (1 - f) + stops[i + 1] * f
    c[~np.isfinite(r)] = 0.3
    return c.astype(np.float32)


def _ramp_bar(height: int, width: int) -> np.ndarray:
    t = np.linspace(RESIDUAL_SCALE_MM, 0, height)
    col = residual_colors(t)
    return np.repeat(col[:, None, :], width, axis=1)


def report_image(scan_v, scan_t, scan_c, reg_v, triangles, reg_c, residual, *, size: int = 320,
                 region=None) -> np.ndarray:
    """scan | registered | overlay | residual, front view (top row) and 60° side view.

    All meshes in the model frame (mm), so the views are frontal.  Returns float32 linear RGB.
    """
    V = np.asarray(reg_v, np.float64)
    sel = V if region is None else V[np.asarray(region, bool)]
    lo, hi = sel.min(axis=0), sel.max(axis=0)
    centre = 0.5 * (lo + hi)
    extent = float(np.max(hi[:2] - lo[:2])) * 1.25
    rows = []
    for yaw in (0.0, 60.0):
        kw = dict(size=size, yaw_deg=yaw, extent_mm=extent, centre=centre)
        a = render_preview(scan_v, scan_t, scan_c, **kw)
        b = render_preview(V, triangles, reg_c, **kw)
        grey = render_preview(V, triangles, None, **kw)
        hit_a = np.any(np.abs(a - BACKGROUND) > 1e-6, axis=2)
        hit_b = np.any(np.abs(grey - BACKGROUND) > 1e-6, axis=2)
        over = a.copy()
        both = hit_a & hit_b
        # overlay: scan in its colours, the registered surface tinted blue at half opacity
        tint = grey * np.array([0.45, 0.65, 1.0], np.float32)
        over[both] = 0.5 * a[both] + 0.5 * tint[both]
        over[hit_b & ~hit_a] = tint[hit_b & ~hit_a]
        d = render_preview(V, triangles, residual_colors(residual), **kw)
        gap = np.full((size, 4, 3), 1.0, np.float32)
        rows.append(np.concatenate([a, gap, b, gap, over, gap, d, gap, _ramp_bar(size, 12)], axis=1))
    return np.concatenate([rows[0], np.full((4, rows[0].shape[1], 3), 1.0, np.float32), rows[1]], axis=0)


def write_registration(out, model, reg, scan, *, extra: dict | None = None,
                       scan_landmarks=None) -> dict[str, Path]:
    """Write every output of a registration into folder ``out`` (see the module docstring).

    Args:
        model: the model registered to.  reg: the :class:`Registration`.  scan: the scan
            (its own coordinates).  extra: more JSON fields for ``registration.json``.
    Returns:
        name -> final path of each file.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        Vs = reg.vertices_in_scan()
        save_mesh(tmp / "registered.ply", Vs, model.triangles, colors=reg.colors)
        if model.texcoords is not None:
            save_mesh(tmp / "registered.obj", Vs, model.triangles, texcoords=model.texcoords,
                      face_texcoords=model.face_texcoords, texture=reg.texture)
        if reg.texture_mask is not None:
            write_png(tmp / "texture_mask.png", reg.texture_mask.astype(np.float32))
        RenderParameters(coefficients=reg.coefficients, model_id=model.id).save(tmp / "coefficients.json")
        res = reg.residual_mm
        (tmp / "residual.txt").write_text(
            f"# mitsuface residual: distance from each registered vertex to the scan, mm; nan = no scan data\n"
            f"# model {model.id}, {res.shape[0]} vertices\n" + "".join(f"{x:.4f}\n" for x in res))
        if scan_landmarks is not None:
            (tmp / "scan_landmarks.txt").write_text("# the scan's 68 iBUG landmarks used, scan coordinates\n" + "".join(
                f"{x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in np.asarray(scan_landmarks, np.float64)))
        lm = Vs[model.ibug68]
        (tmp / "landmarks.txt").write_text("# the registered model's 68 iBUG landmark vertices, scan coordinates\n"
                                           + "".join(f"{x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in lm))
        # pictures in the model frame (front view)
        inv = reg.to_scan.inverse()
        scan_model = inv.apply(scan.vertices)
        sc = scan_vertex_colors(scan)
        region = face_region(model)
        img = report_image(scan_model, scan.triangles, sc, reg.vertices, model.triangles, reg.colors, res,
                           region=region)
        write_png(tmp / "report.png", img)
        write_png(tmp / "residual.png", render_preview(reg.vertices, model.triangles, residual_colors(res), size=512,
                                                       extent_mm=None))
        info = {"format": REGISTRATION_FORMAT, "version": REGISTRATION_VERSION, "model_id": model.id,
                "scan": str(scan.source), "model_to_scan": reg.to_scan.to_dict(), "units_to_mm": reg.units_to_mm,
                "metrics": reg.metrics, "scan_notes": list(scan.notes), **(extra or {})}
        (tmp / "registration.json").write_text(json.dumps(info, indent=1))
        out.mkdir(parents=True, exist_ok=True)
        final = {}
        for src in sorted(tmp.iterdir()):
            os.replace(src, out / src.name)
            final[src.name] = out / src.name
        return final
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def register_file(scan_path, landmarks, out, model, *, settings=None, detector: str = "auto",
                  progress=None) -> tuple[object, dict[str, Path]]:
    """Read a scan and its landmarks, register it to ``model`` and write the outputs.

    Args:
        scan_path: ``.obj`` / ``.ply`` / ``.glb``.
        landmarks: a landmark file (``.ljson`` or ``x y z`` text), or ``"auto"`` (render the
            scan, detect 2D landmarks, lift them to the surface: :mod:`mitsuface.scans.auto_landmarks`).
        out: the output folder.
    Returns:
        (the :class:`Registration`, name -> path of each file written).
    Raises:
        InputFileError: bad scan or landmark file (before anything is written).
    """
    import time

    t0 = time.perf_counter()
    scan = load_scan(scan_path)
    extra = {}
    use = None
    if str(landmarks) == "auto":
        L, info = scan_landmarks_auto(scan, detector=detector)
        use = np.arange(68) >= 17  # detected jaw points lie on the silhouette, not on the jaw
        extra["landmarks"] = {"source": "auto", "used": "17-67 (not the jaw)", **info}
    else:
        L = load_scan_landmarks(landmarks)
        check_landmarks_on_scan(L, scan, landmarks)
        extra["landmarks"] = {"source": str(landmarks)}
    reg = register_scan(model, scan, L, settings=settings or RegistrationSettings(), use_landmarks=use,
                        progress=progress)
    reg.metrics["times_s"]["with_reading_s"] = round(time.perf_counter() - t0, 3)
    extra["settings"] = _settings_dict(settings or RegistrationSettings())
    files = write_registration(out, model, reg, scan, extra=extra, scan_landmarks=L)
    return reg, files


def _settings_dict(settings) -> dict:
    import dataclasses

    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return list(v)
        return v

    return plain(settings)
