"""Left-right mirror map of texels (for the optional symmetric fill)."""
from __future__ import annotations

import numpy as np

from .maps import TexelMap

__all__ = ["mirror_vertices", "mirror_texels"]

_CACHE: dict = {}


def mirror_vertices(V: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """(n,) index of the vertex nearest to each vertex mirrored at x = 0 (model frame)."""
    V = np.asarray(V, np.float64)
    M = V * np.array([-1.0, 1.0, 1.0])
    out = np.empty(V.shape[0], np.int64)
    sq = (V ** 2).sum(1)
    for i in range(0, V.shape[0], chunk):
        m = M[i:i + chunk]
        d = (m ** 2).sum(1)[:, None] - 2.0 * m @ V.T + sq[None, :]
        out[i:i + chunk] = np.argmin(d, axis=1)
    return out


def mirror_texels(tm: TexelMap, mean_vertices: np.ndarray | None = None) -> np.ndarray:
    """(R*R,) flat index of each texel's mirror texel, -1 outside the layout."""
    key = (id(tm.layout), tm.resolution)
    if key in _CACHE:
        return _CACHE[key]
    lay = tm.layout
    n = int(lay.uv_vertex.max()) + 1
    if mean_vertices is None:
        raise ValueError("mirror_texels needs the model's mean vertices the first time")
    mv = mirror_vertices(mean_vertices)
    uv_of_vertex = np.zeros((n, 2))
    uv_of_vertex[lay.uv_vertex] = lay.uv
    ids = tm.ids
    tri = lay.model_triangles[tm.triangle[ids]]
    b = tm.bary[ids].astype(np.float64)
    uv = sum(uv_of_vertex[mv[tri[:, k]]] * b[:, k:k + 1] for k in range(3))
    R = tm.resolution
    j = np.clip(np.floor(uv[:, 0] * R), 0, R - 1).astype(np.int64)
    i = np.clip(np.floor((1.0 - uv[:, 1]) * R), 0, R - 1).astype(np.int64)
    out = np.full(R * R, -1, np.int64)
    flat = i * R + j
    out[ids] = np.where(tm.triangle[flat] >= 0, flat, -1)
    _CACHE[key] = out
    return out
