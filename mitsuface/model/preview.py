"""A pure-numpy preview renderer: orthographic z-buffer with Lambert shading.

This is the fallback preview (``mitsuface sample --sheet`` without Mitsuba) and the tool
the model-building scripts use to look at what they build.  It is not physically based:
one directional light plus an ambient term, per-vertex colours interpolated across each
triangle.  Images are linear float32 RGB in [0, 1]; convert to sRGB only when writing a
file.

Image frame: row 0 is the top; the model's +y (up) points to the top of the image and
its +x (the subject's left) to the image's right, as seen by a camera on the +z axis
looking at the face (the front view).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .geometry import vertex_normals

__all__ = ["rasterize", "render_preview", "contact_sheet", "BACKGROUND"]

BACKGROUND = np.array([0.08, 0.08, 0.09], np.float32)
"""Linear RGB of the background of previews."""

_LIGHT_DIR = np.array([-0.35, 0.45, 1.0])  # towards the light: from the front, above, the image's left
_AMBIENT = 0.25


def rasterize(xy: np.ndarray, depth: np.ndarray, triangles: np.ndarray, width: int, height: int):
    """Z-buffer rasterisation of triangles given in pixel coordinates.

    Args:
        xy: (n, 2) vertex positions in pixels (x right, y down), pixel centres at +0.5.
        depth: (n,) depth per vertex; larger is nearer the camera.
        triangles: (F, 3) vertex ids.
        width, height: image size in pixels.
    Returns:
        ``(tri_id, bary)``: (H, W) int64 visible triangle per pixel (-1 for background) and
        (H, W, 3) float32 barycentric coordinates of the pixel centre in that triangle.
    """
    P = np.asarray(xy, np.float64)
    Z = np.asarray(depth, np.float64)
    T = np.asarray(triangles, np.int64)
    a, b, c = P[T[:, 0]], P[T[:, 1]], P[T[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    keep = np.abs(area) > 1e-12
    lo = np.floor(np.minimum(np.minimum(a, b), c) - 0.5).astype(np.int64)
    hi = np.ceil(np.maximum(np.maximum(a, b), c) - 0.5).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [width - 1, height - 1])
    keep &= np.all(hi >= lo, axis=1)
    extent = np.max(hi - lo + 1, axis=1)
    pix_all, tri_all, z_all, bary_all = [], [], [], []
    # Bucket triangles by bounding-box size so every bucket is one vectorised pass.
    size = 1
    while True:
        sel = np.nonzero(keep & (extent <= size) & (extent > size // 2))[0]
        if size == 1:
            sel = np.nonzero(keep & (extent <= 1))[0]
        for chunk in np.array_split(sel, max(1, int(np.ceil(sel.size * size * size / 4e6)))):
            if chunk.size == 0:
                continue
            oy, ox = np.mgrid[0:size, 0:size]
            px = lo[chunk, 0][:, None] + ox.reshape(1, -1)
            py = lo[chunk, 1][:, None] + oy.reshape(1, -1)
            cx, cy = px + 0.5, py + 0.5
            A, B, C = a[chunk], b[chunk], c[chunk]
            ar = area[chunk][:, None]
            w0 = ((B[:, 0:1] - cx) * (C[:, 1:2] - cy) - (B[:, 1:2] - cy) * (C[:, 0:1] - cx)) / ar
            w1 = ((C[:, 0:1] - cx) * (A[:, 1:2] - cy) - (C[:, 1:2] - cy) * (A[:, 0:1] - cx)) / ar
            w2 = 1.0 - w0 - w1
            eps = -1e-9
            inside = (w0 >= eps) & (w1 >= eps) & (w2 >= eps) & (px <= hi[chunk, 0][:, None]) \
                & (py <= hi[chunk, 1][:, None])
            ti, pi = np.nonzero(inside)
            tri = chunk[ti]
            wb = np.stack([w0[ti, pi], w1[ti, pi], w2[ti, pi]], axis=1)
            z = (wb * Z[T[tri]]).sum(axis=1)
            pix_all.append(py[ti, pi] * width + px[ti, pi])
            tri_all.append(tri)
            z_all.append(z)
            bary_all.append(wb)
        if size >= max(width, height) or not np.any(keep & (extent > size)):
            break
        size *= 2
    tri_id = np.full(height * width, -1, np.int64)
    bary = np.zeros((height * width, 3), np.float32)
    if pix_all:
        pix = np.concatenate(pix_all)
        tri = np.concatenate(tri_all)
        z = np.concatenate(z_all)
        wb = np.concatenate(bary_all)
        order = np.lexsort((-z, pix))  # by pixel, nearest first
        pix, tri, wb = pix[order], tri[order], wb[order]
        first = np.ones(pix.shape[0], bool)
        first[1:] = pix[1:] != pix[:-1]
        tri_id[pix[first]] = tri[first]
        bary[pix[first]] = wb[first]
    return tri_id.reshape(height, width), bary.reshape(height, width, 3)


def render_preview(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray | None = None, *,
                   size: int = 256, yaw_deg: float = 0.0, margin: float = 0.06,
                   extent_mm: float | None = None, centre: np.ndarray | None = None) -> np.ndarray:
    """Front (or turned) orthographic view of a coloured mesh with Lambert shading.

    Args:
        vertices: (n, 3) model-frame positions (x left of the subject, y up, z out), mm.
        triangles: (F, 3) int vertex ids, counter-clockwise seen from outside.
        colors: (n, 3) linear RGB albedo in [0, 1]; light grey when ``None``.
        size: output width and height in pixels.
        yaw_deg: rotation about the vertical axis before viewing (positive turns the face
            towards the image's right).
        extent_mm: width of the view in mm; by default the mesh's bounding box plus margin.
        centre: (3,) point at the image centre; by default the bounding-box centre.
    Returns:
        (size, size, 3) float32 linear RGB.
    """
    V = np.asarray(vertices, np.float64)
    T = np.asarray(triangles, np.int64)
    t = np.deg2rad(yaw_deg)
    R = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    Vr = V @ R.T
    N = vertex_normals(Vr, T)
    col = (np.full((V.shape[0], 3), 0.7) if colors is None
           else np.clip(np.asarray(colors, np.float64).reshape(-1, 3), 0.0, 1.0))
    if centre is None:
        ctr = 0.5 * (Vr.min(axis=0) + Vr.max(axis=0))
    else:
        ctr = np.asarray(centre, np.float64) @ R.T
    if extent_mm is None:
        span = np.max(Vr.max(axis=0)[:2] - Vr.min(axis=0)[:2])
        extent_mm = span * (1.0 + 2.0 * margin)
    scale = size / extent_mm
    xy = np.stack([(Vr[:, 0] - ctr[0]) * scale + size / 2, (ctr[1] - Vr[:, 1]) * scale + size / 2], axis=1)
    tri_id, bary = rasterize(xy, Vr[:, 2], T, size, size)
    img = np.tile(BACKGROUND, (size, size, 1)).astype(np.float32)
    hit = tri_id >= 0
    if np.any(hit):
        tv = T[tri_id[hit]]  # (h, 3)
        w = bary[hit].astype(np.float64)[:, :, None]
        n = (N[tv] * w).sum(axis=1)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        light = _LIGHT_DIR / np.linalg.norm(_LIGHT_DIR)
        lambert = np.clip(n @ light, 0.0, None)
        # Back faces seen through holes are shaded dark, as a hint that something is open.
        shade = _AMBIENT + (1.0 - _AMBIENT) * lambert
        albedo = (col[tv] * w).sum(axis=1)
        img[hit] = (albedo * shade[:, None]).astype(np.float32)
    return img


def contact_sheet(model, coefficients_list: Sequence, size: int = 256, *, columns: int | None = None,
                  yaw_deg: float = 0.0, gap: int = 4) -> np.ndarray:
    """A grid of front-view previews of faces of one model (pure numpy, no Mitsuba).

    All tiles share one scale (from the model's mean shape) so that size differences show.

    Args:
        model: a :class:`~mitsuface.model.MorphableModel`.
        coefficients_list: sequence of :class:`~mitsuface.model.FaceCoefficients`.
        size: tile width and height in pixels.
        columns: tiles per row (default: all in one row up to 6, else 4 to 6 per row, whichever
            leaves the fewest empty cells).
    Returns:
        (H, W, 3) float32 linear RGB, H = rows * size + gaps, W = columns * size + gaps.
    """
    coeffs = list(coefficients_list)
    if not coeffs:
        raise ValueError("contact_sheet: no faces given")
    cols = int(columns) if columns else _columns(len(coeffs))
    rows = int(np.ceil(len(coeffs) / cols))
    mean = model.shape.mean.reshape(-1, 3).astype(np.float64)
    lo, hi = mean.min(axis=0), mean.max(axis=0)
    centre = 0.5 * (lo + hi)
    extent = float(np.max(hi[:2] - lo[:2])) * 1.15
    H = rows * size + (rows + 1) * gap
    W = cols * size + (cols + 1) * gap
    sheet = np.empty((H, W, 3), np.float32)
    sheet[:] = BACKGROUND
    for i, c in enumerate(coeffs):
        r, q = divmod(i, cols)
        tile = render_preview(model.vertices(c), model.triangles, model.colors(c), size=size,
                              yaw_deg=yaw_deg, extent_mm=extent, centre=centre)
        y0 = gap + r * (size + gap)
        x0 = gap + q * (size + gap)
        sheet[y0:y0 + size, x0:x0 + size] = tile
    return sheet


def _columns(n: int) -> int:
    """Tiles per row of a sheet of ``n``: one row up to 6, else the width of 6, 5 or 4 that
    leaves the fewest empty cells (the wider on a tie)."""
    if n <= 6:
        return max(n, 1)
    return min((6, 5, 4), key=lambda c: (-(-n // c) * c - n, -c))
