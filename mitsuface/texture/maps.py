"""Texel maps of a model's UV layout: texel -> triangle and barycentrics, per-vertex data
baked into textures, surface points and normals per texel.

The rasterisation is a Mitsuba ray query (:func:`mitsuface.render.texture_queries.rasterise_uv`),
cached per (model id, resolution) in this process.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.morphable import MorphableModel
from ..model.uv import UVLayout
from .fill import push_pull

__all__ = ["TexelMap", "texel_map", "bake_vertex_data", "fill_empty_texels"]

_CACHE: dict[tuple[str, int], "TexelMap"] = {}


@dataclass(frozen=True, eq=False)
class TexelMap:
    """Which surface point every texel of an R x R texture shows.

    Attributes:
        resolution: R.
        layout: the model's UV layout.
        triangle: (R*R,) int64 triangle (model order) per texel, -1 outside the layout.
        bary: (R*R, 3) float32 barycentrics.
        covered: (R, R) bool texels inside the layout.
    """

    resolution: int
    layout: UVLayout
    triangle: np.ndarray
    bary: np.ndarray

    @property
    def covered(self) -> np.ndarray:
        R = self.resolution
        return (self.triangle >= 0).reshape(R, R)

    @property
    def ids(self) -> np.ndarray:
        """Flat ids of the covered texels."""
        return np.nonzero(self.triangle >= 0)[0]

    def interpolate(self, per_vertex: np.ndarray, ids: np.ndarray | None = None) -> np.ndarray:
        """Per model vertex (n, C) -> per texel (len(ids), C) by barycentrics."""
        ids = self.ids if ids is None else ids
        tri = self.layout.model_triangles[self.triangle[ids]]
        b = self.bary[ids].astype(np.float64)
        X = np.asarray(per_vertex, np.float64)
        return (X[tri[:, 0]] * b[:, 0:1] + X[tri[:, 1]] * b[:, 1:2] + X[tri[:, 2]] * b[:, 2:3])


def texel_map(model: MorphableModel, resolution: int = 1024) -> TexelMap:
    """The (cached) texel map of ``model``'s UV layout at ``resolution``^2."""
    key = (model.id, int(resolution))
    if key not in _CACHE:
        from ..render.texture_queries import rasterise_uv

        lay = UVLayout.from_model(model)
        tri, bary = rasterise_uv(lay.uv, lay.triangles, int(resolution))
        _CACHE[key] = TexelMap(int(resolution), lay, tri, bary)
    return _CACHE[key]


def fill_empty_texels(tex: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """Push-pull the texels outside the layout from those inside (no dark bleeding at
    UV borders under bilinear filtering or mip-mapping)."""
    return push_pull(tex, covered.astype(np.float64)).astype(np.float32)


def bake_vertex_data(model: MorphableModel, per_vertex: np.ndarray, resolution: int = 1024) -> np.ndarray:
    """(n, C) per-vertex data -> (R, R, C) float32 texture (filled outside the layout)."""
    tm = texel_map(model, resolution)
    R = tm.resolution
    X = np.asarray(per_vertex, np.float64)
    out = np.zeros((R * R, X.shape[1]), np.float64)
    out[tm.ids] = tm.interpolate(X)
    return fill_empty_texels(out.reshape(R, R, -1), tm.covered)
