"""Cylindrical maps of a face mesh: r(h, phi) and RGB(h, phi) (Blanz & Vetter 1999, §3).

The paper's Cyberware scans are radius and colour on a regular grid of height h and
angle phi about a vertical axis.  :func:`cylindrical_map` makes such maps from any mesh
in the model frame (x to the subject's left, y up, z out of the face): h = y,
phi = atan2(x, z) (0 straight ahead, growing towards +x), r = sqrt(x^2 + z^2), so a grid
point becomes ``(r sin phi, h, r cos phi)`` as in :func:`mitsuface.model.build.cylinder_to_mesh`.
Where several surface layers cover a grid point the outermost (largest r) wins, as a
scanner looking inwards would see it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.preview import rasterize

__all__ = ["CylinderGrid", "CylinderMap", "cylindrical_map", "to_cylinder", "from_cylinder", "sample_map"]


@dataclass(frozen=True)
class CylinderGrid:
    """A regular (h, phi) grid: ``rows`` heights from ``h_max`` down to ``h_min`` (row 0
    at the top, like an image) and ``cols`` angles from ``phi_min`` to ``phi_max``."""

    h_min: float
    h_max: float
    phi_min: float
    phi_max: float
    rows: int
    cols: int

    def __post_init__(self) -> None:
        if not (self.h_max > self.h_min and self.phi_max > self.phi_min and self.rows >= 2 and self.cols >= 2):
            raise ValueError(f"CylinderGrid: bad extent or size {self}")

    @property
    def h(self) -> np.ndarray:
        return np.linspace(self.h_max, self.h_min, self.rows)

    @property
    def phi(self) -> np.ndarray:
        return np.linspace(self.phi_min, self.phi_max, self.cols)

    def to_pixels(self, h, phi) -> np.ndarray:
        """(k,) heights and angles -> (k, 2) continuous pixel (x = column, y = row) with
        pixel centres at integers + 0.5 (the rasteriser's convention)."""
        x = (np.asarray(phi) - self.phi_min) / (self.phi_max - self.phi_min) * (self.cols - 1) + 0.5
        y = (self.h_max - np.asarray(h)) / (self.h_max - self.h_min) * (self.rows - 1) + 0.5
        return np.stack([x, y], axis=-1)

    def from_pixels(self, xy) -> tuple[np.ndarray, np.ndarray]:
        xy = np.asarray(xy, np.float64)
        phi = (xy[..., 0] - 0.5) / (self.cols - 1) * (self.phi_max - self.phi_min) + self.phi_min
        h = self.h_max - (xy[..., 1] - 0.5) / (self.rows - 1) * (self.h_max - self.h_min)
        return h, phi

    @property
    def mm_per_row(self) -> float:
        return (self.h_max - self.h_min) / (self.rows - 1)


@dataclass(frozen=True, eq=False)
class CylinderMap:
    """Maps on a :class:`CylinderGrid`.

    Attributes:
        radius: (rows, cols) float64 mm, NaN where the mesh does not cover the grid point.
        rgb: (rows, cols, 3) float32 linear RGB (0 where no data), or None.
        triangle: (rows, cols) int64 triangle seen at each point (-1: none); bary (rows, cols, 3).
    """

    grid: CylinderGrid
    radius: np.ndarray
    rgb: np.ndarray | None
    triangle: np.ndarray
    bary: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.radius)


def to_cylinder(points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n, 3) model-frame points -> (h, phi, r), each (n,)."""
    P = np.asarray(points, np.float64)
    return P[:, 1], np.arctan2(P[:, 0], P[:, 2]), np.hypot(P[:, 0], P[:, 2])


def from_cylinder(h, phi, r) -> np.ndarray:
    """(h, phi, r) -> (n, 3) model-frame points."""
    return np.stack([r * np.sin(phi), h, r * np.cos(phi)], axis=-1)


def cylindrical_map(vertices, triangles, grid: CylinderGrid, colors=None) -> CylinderMap:
    """Rasterise a mesh (model frame, mm) into radius and colour maps on ``grid``.

    Triangles that straddle phi = ±pi (the back of the head) are skipped.
    """
    V = np.asarray(vertices, np.float64)
    T = np.asarray(triangles, np.int64)
    h, phi, r = to_cylinder(V)
    ph = phi[T]
    keep = (ph.max(axis=1) - ph.min(axis=1)) < np.pi
    Tk = T[keep]
    xy = grid.to_pixels(h, phi)
    tri_k, bary = rasterize(xy, r, Tk, grid.cols, grid.rows)
    ids = np.nonzero(keep)[0]
    tri = np.where(tri_k >= 0, ids[np.maximum(tri_k, 0)], -1)
    hit = tri >= 0
    radius = np.full((grid.rows, grid.cols), np.nan)
    tv = T[tri[hit]]
    w = bary[hit].astype(np.float64)
    radius[hit] = np.einsum("kj,kj->k", w, r[tv])
    rgb = None
    if colors is not None:
        C = np.asarray(colors, np.float64)
        rgb = np.zeros((grid.rows, grid.cols, 3), np.float32)
        rgb[hit] = np.einsum("kj,kjc->kc", w, C[tv])
    return CylinderMap(grid, radius, rgb, tri, bary)


def sample_map(image, xy) -> np.ndarray:
    """Bilinear lookup of a (rows, cols[, c]) map at continuous pixel positions (k, 2)
    (centres at +0.5); NaN where any of the four neighbours is NaN or outside."""
    A = np.asarray(image, np.float64)
    H, W = A.shape[:2]
    x = np.asarray(xy, np.float64)[:, 0] - 0.5
    y = np.asarray(xy, np.float64)[:, 1] - 0.5
    inside = (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    xc, yc = np.clip(x, 0, W - 1), np.clip(y, 0, H - 1)
    x0 = np.minimum(np.floor(xc).astype(np.int64), W - 2)
    y0 = np.minimum(np.floor(yc).astype(np.int64), H - 2)
    fx, fy = xc - x0, yc - y0
    if A.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    out = (A[y0, x0] * (1 - fx) * (1 - fy) + A[y0, x0 + 1] * fx * (1 - fy)
           + A[y0 + 1, x0] * (1 - fx) * fy + A[y0 + 1, x0 + 1] * fx * fy)
    bad = ~inside
    if A.ndim == 3:
        out[bad] = np.nan
    else:
        out = np.where(bad, np.nan, out)
    return out
