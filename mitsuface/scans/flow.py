"""Correspondence by optic flow between cylindrical maps (Blanz & Vetter 1999, §3 and §5).

The paper brings scans into correspondence with a reference by a gradient-based optic
flow on the cylindrical representation r(h, phi), R, G, B (h, phi): for every point of
the reference's map, the displacement (dh, dphi) to the corresponding point of the scan's
map, computed coarse to fine.  Here:

1. the template (the model fit of the scan) and the scan are mapped to radius (and,
   optionally, grey-level) maps on one (h, phi) grid about the model's vertical axis;
2. a coarse-to-fine Lucas-Kanade flow (Gaussian window, Tikhonov-regularised so that
   flat regions do not move, smoothed after each update) finds u(h, phi) with
   ``map_scan(x + u(x)) ≈ map_template(x)``;
3. each template vertex the template's map sees is moved to its flowed grid position and
   given the scan's radius there; vertices it does not see (under the nose and chin,
   inside the eye sockets, ears) and vertices over scan holes follow their neighbours by
   harmonic (Laplacian) interpolation of the displacements.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..io.scan import scan_vertex_colors
from .cylinder import CylinderGrid, cylindrical_map, from_cylinder, sample_map, to_cylinder
from .nicp import edges_of

__all__ = ["FlowSettings", "flow_register", "cylinder_flow"]


@dataclass(frozen=True)
class FlowSettings:
    """Settings of the optic-flow route.

    Attributes:
        pixel_mm: grid spacing (heights) in mm; angles get the same arc length at r = 100 mm.
        phi_range: half the angular extent of the maps, radians.
        levels: pyramid levels (each halves the resolution).
        iterations: flow updates per level.
        window_px: std of the Gaussian window of the Lucas-Kanade sums, pixels.
        smooth_px: std of the Gaussian smoothing of the flow after each update, pixels.
        regularisation: Tikhonov term added to the structure tensor (units: mm^2 of
            radius gradient per pixel, squared), damping flow where the maps are flat.
        grey_weight: weight of the grey-level channel (0: geometry only; the shipped
            model's colour is synthetic, so a template's colour says little).
        visible_mm: a template vertex is "seen" by its map if its radius is within this
            of the map's.
    """

    pixel_mm: float = 0.75
    phi_range: float = 1.5
    levels: int = 4
    iterations: int = 5
    window_px: float = 2.0
    smooth_px: float = 1.5
    regularisation: float = 0.01
    grey_weight: float = 0.0
    visible_mm: float = 1.0


def _nan_blur(a, valid, sigma):
    from scipy.ndimage import gaussian_filter

    num = gaussian_filter(np.where(valid, a, 0.0), sigma)
    den = gaussian_filter(valid.astype(np.float64), sigma)
    return num / np.maximum(den, 1e-9), den


def _downsample(a, valid):
    H, W = a.shape
    H2, W2 = H // 2, W // 2
    a = np.where(valid, a, 0.0)[:2 * H2, :2 * W2].reshape(H2, 2, W2, 2)
    v = valid[:2 * H2, :2 * W2].reshape(H2, 2, W2, 2).astype(np.float64)
    s = v.sum(axis=(1, 3))
    out = a.sum(axis=(1, 3)) / np.maximum(s, 1)
    return out, s >= 2


def _warp(a, valid, u):
    """a(x + u(x)), bilinear; invalid where any neighbour is invalid."""
    from scipy.ndimage import map_coordinates

    H, W = a.shape
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    coords = [yy + u[..., 1], xx + u[..., 0]]
    out = map_coordinates(np.where(valid, a, 0.0), coords, order=1, mode="nearest")
    vin = map_coordinates(valid.astype(np.float64), coords, order=1, mode="constant", cval=0.0)
    return out, vin > 0.999


def cylinder_flow(template_maps, scan_maps, settings: FlowSettings = FlowSettings(),
                  progress: Callable[[str, float], None] | None = None) -> np.ndarray:
    """Coarse-to-fine flow u (rows, cols, 2) in pixels (x = column, y = row) with
    ``scan(x + u) ≈ template(x)``.

    Args:
        template_maps, scan_maps: lists of (channel (rows, cols) float64, valid bool, weight).
    """
    from scipy.ndimage import gaussian_filter, zoom

    s = settings
    pyr_t, pyr_s = [template_maps], [scan_maps]
    for _ in range(s.levels - 1):
        pyr_t.append([(*_downsample(a, v), w) for a, v, w in pyr_t[-1]])
        pyr_s.append([(*_downsample(a, v), w) for a, v, w in pyr_s[-1]])
    u = None
    for li, level in enumerate(range(s.levels - 1, -1, -1)):
        T, S = pyr_t[level], pyr_s[level]
        H, W = T[0][0].shape
        if u is None:
            u = np.zeros((H, W, 2))
        else:
            u = np.stack([zoom(u[..., k], (H / u.shape[0], W / u.shape[1]), order=1) for k in range(2)], -1) * 2.0
        scale = 2.0 ** level  # pixels of this level in finest-level pixels
        for it in range(s.iterations):
            Jxx = np.zeros((H, W))
            Jxy = np.zeros((H, W))
            Jyy = np.zeros((H, W))
            bx = np.zeros((H, W))
            by = np.zeros((H, W))
            for (ta, tv, w), (sa, sv, _) in zip(T, S):
                ws, wv = _warp(sa, sv, u)
                ok = wv & tv
                gy, gx = np.gradient(ws)
                e = np.where(ok, ws - ta, 0.0)
                gx, gy = np.where(ok, gx, 0.0), np.where(ok, gy, 0.0)
                Jxx += w * gx * gx
                Jxy += w * gx * gy
                Jyy += w * gy * gy
                bx += w * gx * e
                by += w * gy * e
            Jxx, Jxy, Jyy, bx, by = (gaussian_filter(a, s.window_px) for a in (Jxx, Jxy, Jyy, bx, by))
            lam = s.regularisation * scale ** 2
            det = (Jxx + lam) * (Jyy + lam) - Jxy ** 2
            dux = -((Jyy + lam) * bx - Jxy * by) / det
            duy = -((Jxx + lam) * by - Jxy * bx) / det
            du = np.stack([dux, duy], -1)
            du = np.clip(du, -1.0, 1.0)  # at most a pixel per update at each level
            u = u + du
            u = np.stack([gaussian_filter(u[..., k], s.smooth_px) for k in range(2)], -1)
            if progress:
                progress("flow", (li + (it + 1) / s.iterations) / s.levels)
    return u


def _harmonic_fill(values, known, triangles):
    """Fill unknown rows of (n, d) values by the graph-Laplacian interpolation of the known."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    n = values.shape[0]
    E = edges_of(triangles)
    A = sp.coo_matrix((np.ones(2 * len(E)), (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])), shape=(n, n)).tocsr()
    L = sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A
    unk = np.nonzero(~known)[0]
    kn = np.nonzero(known)[0]
    if unk.size == 0:
        return values
    Luu = L[unk][:, unk].tocsc() + sp.identity(unk.size) * 1e-9
    rhs = -(L[unk][:, kn] @ values[kn])
    out = values.copy()
    out[unk] = spsolve(Luu, rhs).reshape(unk.size, -1)
    return out


def flow_register(fitted_scan_frame, triangles, scan_mm, similarity, *, settings: FlowSettings = FlowSettings(),
                  region=None, progress: Callable[[str, float], None] | None = None) -> np.ndarray:
    """Refine a fitted template onto a scan by optic flow on cylindrical maps.

    Args:
        fitted_scan_frame: (n, 3) the model fit's vertices in the scan frame (mm).
        triangles: (F, 3) template triangles.
        scan_mm: the scan in mm (:class:`mitsuface.io.scan.Scan`).
        similarity: model frame -> scan frame (the cylinder axis is the model's y axis).
    Returns:
        (n, 3) refined vertices, scan frame.
    """
    s = settings
    inv = similarity.inverse()
    Tm = inv.apply(fitted_scan_frame)
    Sm = inv.apply(scan_mm.vertices)
    h, phi, r = to_cylinder(Tm)
    pm = s.pixel_mm / similarity.scale
    rows = int(np.ceil((h.max() - h.min()) / pm)) + 1
    cols = int(np.ceil(2 * s.phi_range * 100.0 / pm)) + 1
    grid = CylinderGrid(float(h.min()), float(h.max()), -s.phi_range, s.phi_range, rows, cols)
    use_grey = s.grey_weight > 0
    sc = scan_vertex_colors(scan_mm) if use_grey else None
    mt = cylindrical_map(Tm, triangles, grid)
    ms = cylindrical_map(Sm, scan_mm.triangles, grid, sc)
    # radius in pixel units so that gradients are slopes
    tmaps = [(np.nan_to_num(mt.radius) / pm, mt.valid, 1.0)]
    smaps = [(np.nan_to_num(ms.radius) / pm, ms.valid, 1.0)]
    if use_grey and ms.rgb is not None:
        raise NotImplementedError("the grey-level channel needs template colours; use grey_weight=0")
    u = cylinder_flow(tmaps, smaps, s, progress)
    # move the template vertices its own map sees
    px = grid.to_pixels(h, phi)
    r_seen = sample_map(mt.radius, px)
    seen = np.isfinite(r_seen) & (np.abs(r_seen - r) < s.visible_mm / similarity.scale)
    ux = sample_map(u[..., 0], px)
    uy = sample_map(u[..., 1], px)
    new_px = px + np.stack([np.nan_to_num(ux), np.nan_to_num(uy)], -1)
    r_new = sample_map(ms.radius, new_px)
    ok = seen & np.isfinite(r_new)
    h2, phi2 = grid.from_pixels(new_px)
    moved = Tm.copy()
    moved[ok] = from_cylinder(h2[ok], phi2[ok], r_new[ok])
    disp = _harmonic_fill(moved - Tm, ok, triangles)
    return similarity.apply(Tm + disp)
