"""The model's UV layout as a texture atlas: which model vertex each UV belongs to, and
which triangle and barycentrics each texel of a square texture lies in.

Texture convention (as in :mod:`mitsuface.io.mesh`): UVs are (u, v) with v up, in
[0, 1]; row 0 of a texture image is the top (v = 1); texel (row i, column j) has its
centre at ``u = (j + 0.5) / R``, ``v = 1 - (i + 0.5) / R``.

The default (ICT) model's layout, checked with :func:`layout_report`: two UV islands
(the inner face and a ring of sides, ears and neck) that meet along one closed seam
loop of 131 vertices (x = +-75 mm in the model frame), every vertex with at most two
UVs there; every UV triangle has positive orientation; no two triangles overlap (at
1024^2 no texel is covered twice); 85 % of the square is used.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .morphable import MorphableModel

__all__ = ["UVLayout", "layout_report", "texel_centres", "split_uv_seams"]


@dataclass(frozen=True, eq=False)
class UVLayout:
    """A model's UV layout split into "UV vertices" (one per distinct UV).

    Attributes:
        uv: (T, 2) float32 UVs, v up.
        uv_vertex: (T,) int64 model vertex of each UV (a seam vertex has several UVs).
        triangles: (F, 3) int64 UV-vertex triangles (the model's ``face_texcoords``).
        model_triangles: (F, 3) int64 the model's own triangles (same order).
    """

    uv: np.ndarray
    uv_vertex: np.ndarray
    triangles: np.ndarray
    model_triangles: np.ndarray

    @staticmethod
    def from_model(model: MorphableModel) -> "UVLayout":
        if model.texcoords is None:
            raise ValueError("the model has no UV layout (texcoords); a texture albedo needs one")
        UV = np.asarray(model.texcoords, np.float32)
        FT = np.asarray(model.face_texcoords, np.int64)
        T = np.asarray(model.triangles, np.int64)
        uv_vertex = np.full(UV.shape[0], -1, np.int64)
        uv_vertex[FT.reshape(-1)] = T.reshape(-1)
        clash = np.zeros(UV.shape[0], bool)
        clash[FT.reshape(-1)] = uv_vertex[FT.reshape(-1)] != T.reshape(-1)
        if clash.any():
            raise ValueError(f"{int(clash.sum())} UVs are shared by several vertices; a UV layout "
                             "needs one vertex per UV")
        if (uv_vertex < 0).any():  # UVs no triangle uses: map them to vertex 0, harmless
            uv_vertex[uv_vertex < 0] = 0
        return UVLayout(UV, uv_vertex, FT, T)

    @property
    def n_uv(self) -> int:
        return int(self.uv.shape[0])

    def to_uv_vertices(self, per_vertex: np.ndarray) -> np.ndarray:
        """(n, ...) per model vertex -> (T, ...) per UV vertex."""
        return np.asarray(per_vertex)[self.uv_vertex]


def split_uv_seams(triangles, face_texcoords) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One new vertex per distinct (vertex, UV) corner pair: for formats and renderers that
    hold one UV per vertex (glTF, Mitsuba), the mesh is cut along its UV seams.

    Args:
        triangles: (F, 3) vertex ids; face_texcoords: (F, 3) UV ids of the same corners.
    Returns:
        (n,) int vertex id and (n,) int UV id of each new vertex (sorted by vertex, then UV),
        and (F, 3) int64 triangles of the new vertices (same order and winding).
    """
    T = np.asarray(triangles)
    pairs = np.stack([T.reshape(-1), np.asarray(face_texcoords).reshape(-1)], axis=1)
    uniq, inverse = np.unique(pairs, axis=0, return_inverse=True)
    return uniq[:, 0], uniq[:, 1], inverse.reshape(T.shape)


def texel_centres(resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """(R*R,) u and v of the texel centres, row-major, row 0 at the top (v = 1)."""
    R = int(resolution)
    j, i = np.meshgrid(np.arange(R), np.arange(R))
    u = (j.reshape(-1) + 0.5) / R
    v = 1.0 - (i.reshape(-1) + 0.5) / R
    return u.astype(np.float32), v.astype(np.float32)


def layout_report(model: MorphableModel, resolution: int = 1024) -> dict:
    """Seams, islands, orientation and overlaps of the model's UV layout (numpy only)."""
    lay = UVLayout.from_model(model)
    FT, UV = lay.triangles, lay.uv.astype(np.float64)
    n_uv_per_vertex = np.bincount(lay.uv_vertex, minlength=model.n_vertices)
    a = UV[FT]
    area = 0.5 * ((a[:, 1, 0] - a[:, 0, 0]) * (a[:, 2, 1] - a[:, 0, 1]) -
                  (a[:, 2, 0] - a[:, 0, 0]) * (a[:, 1, 1] - a[:, 0, 1]))
    # islands: connected components of the UV triangles (union-find over UV edges)
    parent = np.arange(lay.n_uv)

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for t in FT:
        r0 = find(t[0])
        for k in (1, 2):
            rk = find(t[k])
            if rk != r0:
                parent[rk] = r0
    roots = np.array([find(i) for i in range(lay.n_uv)])
    cover = _coverage_count(UV[FT] * resolution, resolution)
    return {
        "uv_vertices": lay.n_uv, "model_vertices": int(model.n_vertices),
        "seam_vertices": int((n_uv_per_vertex > 1).sum()), "max_uvs_per_vertex": int(n_uv_per_vertex.max()),
        "islands": int(np.unique(roots[np.unique(FT)]).size),
        "flipped_triangles": int((area < 0).sum()), "degenerate_triangles": int((np.abs(area) < 1e-12).sum()),
        "used_fraction": float(np.abs(area).sum()),
        "texels_covered": int((cover > 0).sum()), "texels_covered_twice": int((cover > 1).sum()),
    }


def _coverage_count(P: np.ndarray, R: int) -> np.ndarray:
    """(R, R) how many triangles cover each texel centre; P (F, 3, 2) in texel units, v up."""
    cnt = np.zeros((R, R), np.int32)
    for p in P:
        x0, y0 = np.floor(p.min(0)).astype(int)
        x1, y1 = np.ceil(p.max(0)).astype(int)
        xs, ys = np.meshgrid(np.arange(x0, x1 + 1) + 0.5, np.arange(y0, y1 + 1) + 0.5)
        d = (p[1, 1] - p[2, 1]) * (p[0, 0] - p[2, 0]) + (p[2, 0] - p[1, 0]) * (p[0, 1] - p[2, 1])
        if abs(d) < 1e-12:
            continue
        l0 = ((p[1, 1] - p[2, 1]) * (xs - p[2, 0]) + (p[2, 0] - p[1, 0]) * (ys - p[2, 1])) / d
        l1 = ((p[2, 1] - p[0, 1]) * (xs - p[2, 0]) + (p[0, 0] - p[2, 0]) * (ys - p[2, 1])) / d
        inside = (l0 >= 0) & (l1 >= 0) & (1 - l0 - l1 >= 0)
        yy, xx = np.nonzero(inside)
        yy, xx = yy + y0, xx + x0
        ok = (yy >= 0) & (yy < R) & (xx >= 0) & (xx < R)
        np.add.at(cnt, (yy[ok], xx[ok]), 1)
    return cnt[::-1]  # row 0 at the top (v = 1)
