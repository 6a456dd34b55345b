"""Closest points on triangle meshes, normals and boundaries (plain numpy + scipy's KD-tree).

Used by registration to match template vertices to a scan surface and back.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..model.geometry import vertex_normals
from ..model.preview import rasterize

__all__ = ["closest_on_triangles", "SurfaceQuery", "boundary_vertices", "Closest"]


def boundary_vertices(n: int, triangles) -> np.ndarray:
    """(n,) bool: vertices on an edge used by exactly one triangle (the mesh's open border)."""
    T = np.asarray(triangles, np.int64)
    e = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), axis=1)
    key = e[:, 0] * n + e[:, 1]
    uniq, counts = np.unique(key, return_counts=True)
    border = uniq[counts == 1]
    out = np.zeros(n, bool)
    out[border // n] = True
    out[border % n] = True
    return out


def closest_on_triangles(p, a, b, c) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of each triangle (a, b, c) to each point p (Ericson 2005, §5.1.5).

    Args:
        p, a, b, c: (..., 3) float64 arrays of one shape.
    Returns:
        (closest point (..., 3), barycentric weights (..., 3) of a, b, c).
    """
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("...i,...i", ab, ap)
    d2 = np.einsum("...i,...i", ac, ap)
    bp = p - b
    d3 = np.einsum("...i,...i", ab, bp)
    d4 = np.einsum("...i,...i", ac, bp)
    cp = p - c
    d5 = np.einsum("...i,...i", ab, cp)
    d6 = np.einsum("...i,...i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    safe = np.where(np.abs(denom) > 1e-30, denom, 1.0)
    v = vb / safe
    w = vc / safe
    u = 1.0 - v - w
    # edge and vertex regions, later assignments take precedence in the order of Ericson's tests
    tiny = 1e-30
    # edge BC
    m = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    t = (d4 - d3) / np.maximum((d4 - d3) + (d5 - d6), tiny)
    u, v, w = np.where(m, 0.0, u), np.where(m, 1 - t, v), np.where(m, t, w)
    # edge AC
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t = d2 / np.maximum(d2 - d6, tiny)
    u, v, w = np.where(m, 1 - t, u), np.where(m, 0.0, v), np.where(m, t, w)
    # edge AB
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t = d1 / np.maximum(d1 - d3, tiny)
    u, v, w = np.where(m, 1 - t, u), np.where(m, t, v), np.where(m, 0.0, w)
    # vertex C, B, A
    m = (d6 >= 0) & (d5 <= d6)
    u, v, w = np.where(m, 0.0, u), np.where(m, 0.0, v), np.where(m, 1.0, w)
    m = (d3 >= 0) & (d4 <= d3)
    u, v, w = np.where(m, 0.0, u), np.where(m, 1.0, v), np.where(m, 0.0, w)
    m = (d1 <= 0) & (d2 <= 0)
    u, v, w = np.where(m, 1.0, u), np.where(m, 0.0, v), np.where(m, 0.0, w)
    bary = np.stack([u, v, w], axis=-1)
    q = a * u[..., None] + b * v[..., None] + c * w[..., None]
    return q, bary


@dataclass(frozen=True)
class Closest:
    """Closest points on a surface for k query points.

    Attributes:
        points: (k, 3) closest surface points.  distance: (k,).
        triangle: (k,) triangle ids.  bary: (k, 3) barycentric weights in that triangle.
        normal: (k, 3) interpolated unit surface normals there.
        on_border: (k,) bool: the closest point lies on a triangle touching the open border.
    """

    points: np.ndarray
    distance: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray
    normal: np.ndarray
    on_border: np.ndarray


_QUERY_CHUNK = 65536


@dataclass(frozen=True, eq=False)
class SurfaceQuery:
    """Closest-point queries against one triangle mesh.

    Candidates are the ``k`` triangles with the nearest centroids (exact for meshes whose
    triangles are of similar size, the case for scans and face models).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    k: int = 12
    _tree: object = field(init=False, repr=False)
    _normals: np.ndarray = field(init=False, repr=False)
    _border_tri: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        from scipy.spatial import cKDTree

        V = np.asarray(self.vertices, np.float64)
        T = np.asarray(self.triangles, np.int64)
        object.__setattr__(self, "vertices", V)
        object.__setattr__(self, "triangles", T)
        object.__setattr__(self, "_tree", cKDTree(V[T].mean(axis=1)))
        object.__setattr__(self, "_normals", vertex_normals(V, T))
        border = boundary_vertices(V.shape[0], T)
        object.__setattr__(self, "_border_tri", np.any(border[T], axis=1))

    @property
    def normals(self) -> np.ndarray:
        return self._normals

    def query(self, points) -> Closest:
        P = np.asarray(points, np.float64).reshape(-1, 3)
        if P.shape[0] > _QUERY_CHUNK:  # blocks that stay in cache: 25 % faster for a 1024² texture
            parts = [self.query(P[i:i + _QUERY_CHUNK]) for i in range(0, P.shape[0], _QUERY_CHUNK)]
            return Closest(*(np.concatenate([getattr(c, f) for c in parts])
                             for f in ("points", "distance", "triangle", "bary", "normal", "on_border")))
        k = min(self.k, self.triangles.shape[0])
        _, cand = self._tree.query(P, k=k)
        cand = cand.reshape(P.shape[0], k)
        V, T = self.vertices, self.triangles
        tri = T[cand]  # (q, k, 3)
        q, bary = closest_on_triangles(P[:, None, :], V[tri[..., 0]], V[tri[..., 1]], V[tri[..., 2]])
        d2 = np.sum((q - P[:, None, :]) ** 2, axis=-1)
        best = np.argmin(d2, axis=1)
        r = np.arange(P.shape[0])
        tid = cand[r, best]
        b = bary[r, best]
        n = np.einsum("kj,kji->ki", b, self._normals[T[tid]])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        return Closest(q[r, best], np.sqrt(d2[r, best]), tid, b, n, self._border_tri[tid])


def view_directions(max_yaw_deg: float = 90.0, max_pitch_deg: float = 45.0, step_deg: float = 22.5) -> np.ndarray:
    """(k, 3) unit directions towards the viewer on a yaw x pitch grid around +z (the face's front).

    The default grid covers where a face scanner's cameras sit: the front half of the head
    from ear to ear, and 45 degrees above and below.
    """
    yaw = np.deg2rad(np.arange(-max_yaw_deg, max_yaw_deg + 1e-9, step_deg))
    pitch = np.deg2rad(np.arange(-max_pitch_deg, max_pitch_deg + 1e-9, step_deg))
    Y, P = np.meshgrid(yaw, pitch, indexing="ij")
    d = np.stack([np.sin(Y) * np.cos(P), np.sin(P), np.cos(Y) * np.cos(P)], axis=-1)
    return d.reshape(-1, 3)


def visible_vertices(vertices, triangles, directions, *, pixel_mm: float = 0.5,
                     tolerance_mm: float = 0.75) -> np.ndarray:
    """(n,) bool: vertices seen by an orthographic view along at least one of ``directions``.

    For every direction the mesh is z-buffered on a grid of ``pixel_mm`` pixels; a vertex
    is seen when it faces the viewer and lies no more than ``tolerance_mm`` behind the
    nearest surface at its pixel.  Surfaces that no scanner records (the inner lips, the
    insides of the nostrils, the eye sockets behind the lids) come out unseen.
    """
    V = np.asarray(vertices, np.float64)
    T = np.asarray(triangles, np.int64)
    N = vertex_normals(V, T)
    seen = np.zeros(V.shape[0], bool)
    for d in np.asarray(directions, np.float64).reshape(-1, 3):
        d = d / np.linalg.norm(d)
        u = np.cross([0.0, 1.0, 0.0], d)
        u = u / np.linalg.norm(u) if np.linalg.norm(u) > 1e-9 else np.array([1.0, 0.0, 0.0])
        v = np.cross(d, u)
        x, y, z = V @ u, V @ v, V @ d
        px = (x - x.min()) / pixel_mm + 0.5
        py = (y.max() - y) / pixel_mm + 0.5
        w, h = int(np.ceil(px.max())) + 1, int(np.ceil(py.max())) + 1
        tri, bary = rasterize(np.stack([px, py], axis=1), z, T, w, h)
        ix = np.clip(px.astype(np.int64), 0, w - 1)
        iy = np.clip(py.astype(np.int64), 0, h - 1)
        t = tri[iy, ix]
        zbuf = np.where(t >= 0, np.einsum("kj,kj->k", bary[iy, ix], z[T[np.maximum(t, 0)]]), -np.inf)
        seen |= (np.sum(N * d, axis=1) > 0.0) & (z >= zbuf - tolerance_mm)
    return seen
