"""Coarser meshes of a morphable model, for renders at low resolution (levels of detail).

At the fit's first stages the face spans some 40 pixels; the default model's 18,000
triangles then cover 0.1 px² each, and rebuilding the ray tracer's BVH for them (15 ms)
costs more than rendering the image.  :func:`decimated` keeps a subset of the vertices
(every landmark among them) with a new triangulation over them.  The subset's rows of
every basis are the full model's rows, so the coarse model has the same coefficients,
the same prior and the same landmarks: a fit stage may render it instead of the full
mesh and hand its coefficients on unchanged.

The subset comes from vertex clustering (Rossignac & Borrel 1993) on the mean shape: a
grid whose cell size is chosen so that about the requested number of cells is occupied;
each cell keeps the vertex nearest to its centroid (or its landmark vertices), and every
triangle whose corners fall into three different cells survives with the kept vertices.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .morphable import MorphableModel
from .pca import PcaModel
from .segments import Segmentation

__all__ = ["cluster_vertices", "decimated"]


def _cells(points: np.ndarray, h: float) -> np.ndarray:
    q = np.floor((points - points.min(axis=0)) / h).astype(np.int64)
    key = (q[:, 0] * (q[:, 1].max() + 1) + q[:, 1]) * (q[:, 2].max() + 1) + q[:, 2]
    _, cell = np.unique(key, return_inverse=True)
    return cell.reshape(-1)


def cluster_vertices(points: np.ndarray, triangles: np.ndarray, n_target: int,
                     keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering of a mesh down to about ``n_target`` vertices.

    Args:
        points: (n, 3) vertex positions.
        triangles: (F, 3) vertex indices.
        n_target: vertices wanted (the result has about this many, plus ``keep``).
        keep: vertex ids that must survive (e.g. the landmarks).
    Returns:
        (ids, triangles): the kept vertex ids (sorted, (m,)) and the new (F', 3) triangles
        as indices into ``ids``, in the orientation of the triangles they come from.
    """
    P = np.asarray(points, np.float64)
    n = len(P)
    keep = np.unique(np.asarray([] if keep is None else keep, np.int64))
    if n_target >= n:
        return np.arange(n), np.asarray(triangles, np.int64)
    extent = float(np.max(P.max(axis=0) - P.min(axis=0)))
    lo, hi = extent * 1e-4, extent
    for _ in range(24):  # bisection on the cell size (occupied cells fall as it grows)
        h = np.sqrt(lo * hi)
        if len(np.unique(_cells(P, h))) > n_target:
            lo = h
        else:
            hi = h
    cell = _cells(P, hi)
    n_cells = int(cell.max()) + 1
    count = np.bincount(cell, minlength=n_cells).astype(np.float64)
    centroid = np.stack([np.bincount(cell, P[:, k], n_cells) for k in range(3)], 1) / count[:, None]
    dist = np.linalg.norm(P - centroid[cell], axis=1)
    order = np.lexsort((dist, cell))          # by cell, nearest first
    first = np.ones(n, bool)
    first[1:] = cell[order[1:]] != cell[order[:-1]]
    rep_of_cell = order[first]                # one vertex per cell
    rep = rep_of_cell[cell]
    if len(keep):
        # a kept vertex represents its cell (the members go to the nearest kept vertex of it)
        kept_cells = np.unique(cell[keep])
        members = np.nonzero(np.isin(cell, kept_cells))[0]
        for c in kept_cells:
            ks = keep[cell[keep] == c]
            ms = members[cell[members] == c]
            d = np.linalg.norm(P[ms][:, None] - P[ks][None], axis=2)
            rep[ms] = ks[np.argmin(d, axis=1)]
    # regions grown over the surface from the cells' vertices (multi-source Dijkstra along
    # the mesh's edges): a region never jumps a gap the surface does not bridge (the lips)
    rep = _geodesic_regions(P, np.asarray(triangles, np.int64), np.unique(rep))
    ids = np.unique(rep)
    new_index = np.full(n, -1, np.int64)
    new_index[ids] = np.arange(len(ids))
    T = new_index[rep[np.asarray(triangles, np.int64)]]
    ok = (T[:, 0] != T[:, 1]) & (T[:, 1] != T[:, 2]) & (T[:, 0] != T[:, 2])
    T = T[ok]
    _, first_seen = np.unique(np.sort(T, axis=1), axis=0, return_index=True)
    return ids, T[np.sort(first_seen)]


def _geodesic_regions(P: np.ndarray, T: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """For every vertex, the seed nearest along the mesh's edges (itself where no seed
    reaches it: a separate piece of the mesh)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    n = len(P)
    e = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    w = np.maximum(np.linalg.norm(P[e[:, 0]] - P[e[:, 1]], axis=1), 1e-9)
    graph = coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    _, _, source = dijkstra(graph, directed=False, indices=np.asarray(seeds), min_only=True,
                            return_predecessors=True)
    return np.where(source >= 0, source, np.arange(n))


def _rows(vertex_ids: np.ndarray) -> np.ndarray:
    return (3 * np.asarray(vertex_ids, np.int64)[:, None] + np.arange(3)).reshape(-1)


def decimated(model: MorphableModel, n_vertices: int) -> MorphableModel:
    """The model on about ``n_vertices`` of its vertices (all its landmarks among them).

    The coefficient spaces are the full model's (the bases restricted to the kept rows),
    so coefficients carry over unchanged in both directions.  The result's id is the full
    model's with ``-lod<m>`` appended (m: its vertex count); attributes, texture
    coordinates and segments' names carry over, attribute directions do not.
    """
    ids, tris = cluster_vertices(model.shape.mean.reshape(-1, 3), model.triangles, n_vertices,
                                 keep=model.landmark_vertices)
    if len(ids) == model.n_vertices:
        return model
    rows = _rows(ids)
    new_index = np.full(model.n_vertices, -1, np.int64)
    new_index[ids] = np.arange(len(ids))

    def sub(pca: PcaModel) -> PcaModel:
        return PcaModel(pca.mean[rows], pca.basis[rows], pca.std, pca.total_variance)

    ex = model.expressions
    if ex is not None:
        ex = sub(ex) if isinstance(ex, PcaModel) else dataclasses.replace(ex, deltas=ex.deltas[rows])
    seg = None if model.segments is None else Segmentation(model.segments.names, model.segments.weights[:, ids])
    meta = dict(model.metadata)
    meta["id"] = f"{model.id}-lod{len(ids)}"
    meta["lod_of"] = model.id
    return MorphableModel(shape=sub(model.shape), color=sub(model.color), triangles=tris.astype(np.int32),
                          expressions=ex, landmark_names=model.landmark_names,
                          landmark_vertices=new_index[model.landmark_vertices].astype(np.int32), segments=seg,
                          metadata=meta)
