"""Geometry helpers shared by the model, fitting, registration and texture code (numpy).

One home for what several modules need: vertex normals of a triangle mesh, the
point-in-polygon test, the 2-D convex hull and the distance to a polyline.  The
perspective projection lives with the camera convention in
:func:`mitsuface.params.project_points`; similarity transforms in :mod:`.rigid`.
"""
from __future__ import annotations

import numpy as np

__all__ = ["vertex_normals", "inside_polygon", "convex_hull_2d", "distance_to_polyline"]


def vertex_normals(vertices, triangles, *, weighting: str = "area") -> np.ndarray:
    """Unit vertex normals, (n, 3) float64, outward for counter-clockwise triangles.

    Args:
        vertices: (n, 3) positions; triangles: (F, 3) vertex ids.
        weighting: ``"area"`` (face normals weighted by area) or ``"angle"`` (unit face
            normals weighted by the corner angle, as Mitsuba computes vertex normals).
    """
    V = np.asarray(vertices, np.float64)
    T = np.asarray(triangles, np.int64)
    p = [V[T[:, k]] for k in range(3)]
    fn = np.cross(p[1] - p[0], p[2] - p[0])
    N = np.zeros_like(V)
    if weighting == "area":
        for k in range(3):
            np.add.at(N, T[:, k], fn)
    elif weighting == "angle":
        fn = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-20)
        for k in range(3):
            e1, e2 = p[(k + 1) % 3] - p[k], p[(k + 2) % 3] - p[k]
            cos = np.einsum("ij,ij->i", e1, e2) / np.maximum(
                np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-20)
            np.add.at(N, T[:, k], fn * np.arccos(np.clip(cos, -1.0, 1.0))[:, None])
    else:
        raise ValueError(f"weighting must be 'area' or 'angle', got {weighting!r}")
    return N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-20)


def inside_polygon(points, polygon) -> np.ndarray:
    """Even-odd rule: (N,) bool, whether each point's (x, y) lies in the closed polygon's (x, y).

    Args:
        points: (N, >=2); polygon: (M, >=2) vertices in order (closed implicitly).
    """
    P = np.asarray(points, np.float64)
    Q = np.asarray(polygon, np.float64)
    x, y = P[:, 0], P[:, 1]
    inside = np.zeros(P.shape[0], bool)
    for i in range(Q.shape[0]):
        (x1, y1), (x2, y2) = Q[i, :2], Q[(i + 1) % Q.shape[0], :2]
        crosses = (y1 > y) != (y2 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xi = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= crosses & (x < xi)
    return inside


def convex_hull_2d(points) -> np.ndarray:
    """(M, 2) float64 vertices of the convex hull of the points' (x, y), counter-clockwise
    in a y-up frame (Andrew's monotone chain), collinear points dropped.

    Args:
        points: (N, >=2), N >= 1.
    """
    P = np.unique(np.asarray(points, np.float64)[:, :2], axis=0)  # sorted by x, then y
    if P.shape[0] < 3:
        return P

    def chain(pts):
        out: list = []
        for p in pts:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = chain(P), chain(P[::-1])
    return np.asarray(lower[:-1] + upper[:-1], np.float64)


def distance_to_polyline(points: np.ndarray, polyline: np.ndarray, closed: bool = False) -> np.ndarray:
    """Euclidean distance of each point (n, d) to a polyline (p, d), in any dimension;
    ``closed`` joins the last vertex to the first."""
    P = np.asarray(points, np.float64)
    L = np.asarray(polyline, np.float64)
    if closed:
        L = np.vstack([L, L[:1]])
    a, b = L[:-1], L[1:]
    ab = b - a
    t = np.einsum("nsk,sk->ns", P[:, None, :] - a[None], ab) / np.maximum(np.sum(ab * ab, axis=1), 1e-12)
    t = np.clip(t, 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(P[:, None, :] - closest, axis=2), axis=1)
