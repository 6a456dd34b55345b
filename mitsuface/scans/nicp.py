"""Optimal-step non-rigid ICP (Amberg, Romdhani & Vetter, CVPR 2007).

Every template vertex i gets its own affine transform X_i (4 x 3); the energy

    E(X) = alpha^2 |(M ⊗ G) X|^2  +  |W (D X - U)|^2  +  beta^2 |D_L X - U_L|^2

(paper eqs. 2-6: stiffness over the template's edges, data term to the closest scan points
U with per-vertex weights W, landmark term) is quadratic in X; for fixed correspondences
its minimiser solves the sparse normal equations A^T A X = A^T B (paper eq. 12), here by
a sparse LU factorisation (scipy.sparse; conjugate gradients preconditioned by the previous
factor were tried and were far slower).  The stiffness alpha is annealed from stiff to
soft; at each alpha, correspondences and solution alternate until X stops changing.
Matches are rejected (weight 0) where the closest scan point lies on the scan's open
border, where the normals disagree, or where the distance is large.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..model.geometry import vertex_normals
from .surface import SurfaceQuery

__all__ = ["NicpSettings", "nicp", "edges_of"]


@dataclass(frozen=True)
class NicpSettings:
    """Settings of :func:`nicp` (lengths in mm).

    Attributes:
        stiffness: the alpha schedule, stiff to soft (paper: 100 ... 1 on unit-scale meshes).
        landmark_weight: beta at each stiffness step (same length as ``stiffness``; it
            decreases so that landmarks guide the start and the surface decides the end).
        gamma: weight of the translation part in the stiffness term (G = diag(1, 1, 1, gamma)).
        max_iterations: iterations per stiffness step at most.
        tolerance_mm: stop a step when no vertex moved more than this.
        max_distance_mm: matches farther than this are rejected.
        max_normal_angle_deg: matches whose normals differ more are rejected.
        template_to_scan_weight: weight of the paper's data term (each template vertex to
            its closest scan point).
        scan_to_template_weight: weight of the symmetric term (scan samples to their
            closest points on the deformed template, a barycentric combination of three
            vertices' transforms).  Template -> scan alone pulls template parts the scan
            cannot see (under the chin and nose) onto wrong scan points and lets the
            template slide; the symmetric term anchors it where the scan has data.
        scan_samples: scan vertices (random, fixed seed) used by the symmetric term.
    """

    stiffness: tuple[float, ...] = (50.0, 20.0, 10.0, 5.0, 2.0, 1.0)
    landmark_weight: tuple[float, ...] = (5.0, 2.0, 1.0, 0.5, 0.2, 0.0)
    gamma: float = 1.0
    max_iterations: int = 3
    tolerance_mm: float = 0.05
    max_distance_mm: float = 10.0
    max_normal_angle_deg: float = 60.0
    template_to_scan_weight: float = 1.0
    scan_to_template_weight: float = 1.0
    scan_samples: int = 8000

    def __post_init__(self) -> None:
        if len(self.stiffness) != len(self.landmark_weight) or not self.stiffness:
            raise ValueError("NicpSettings: stiffness and landmark_weight need the same (non-zero) length")
        if any(a <= 0 for a in self.stiffness):
            raise ValueError("NicpSettings: stiffness values must be > 0")


def edges_of(triangles) -> np.ndarray:
    """Unique undirected edges (E, 2) int64 of a triangle mesh."""
    T = np.asarray(triangles, np.int64)
    e = np.sort(np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def nicp(template, triangles, target: SurfaceQuery, *, settings: NicpSettings = NicpSettings(),
         landmark_vertices=None, landmark_targets=None, active=None,
         progress: Callable[[str, float], None] | None = None) -> np.ndarray:
    """Deform a template mesh onto a target surface.

    Args:
        template: (n, 3) template vertices, same frame and units as the target.
        triangles: (F, 3) template triangles (their edges define the stiffness term).
        target: the scan surface, :class:`~mitsuface.scans.surface.SurfaceQuery`.
        landmark_vertices: optional (L,) template vertex ids; landmark_targets (L, 3).
        active: optional (n,) bool: only these vertices look for matches (the others
            follow through the stiffness term).
        progress: optional ``progress("nicp", fraction_done)``.
    Returns:
        (n, 3) float64 deformed vertices.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    V0 = np.asarray(template, np.float64)
    n = V0.shape[0]
    s = settings
    MtM = _stiffness(edges_of(triangles), n, s.gamma)
    Vh = np.hstack([V0, np.ones((n, 1))])
    D = sp.csr_matrix((Vh.reshape(-1), (np.repeat(np.arange(n), 4), np.arange(4 * n))), shape=(n, 4 * n))
    X = np.tile(np.vstack([np.eye(3), np.zeros((1, 3))]), (n, 1))  # identity transforms
    act = np.ones(n, bool) if active is None else np.asarray(active, bool)
    use_lm = landmark_vertices is not None and len(landmark_vertices) > 0
    if use_lm:
        DL = D[np.asarray(landmark_vertices, np.int64)]
        DLtDL, DLtUL = (DL.T @ DL).tocsc(), DL.T @ np.asarray(landmark_targets, np.float64)
    tri = np.asarray(triangles, np.int64)
    cos_max = np.cos(np.deg2rad(s.max_normal_angle_deg))
    pick = np.random.default_rng(0).choice(target.vertices.shape[0], min(s.scan_samples, target.vertices.shape[0]),
                                           replace=False)
    samples, sample_normals = target.vertices[pick], target.normals[pick]
    steps = len(s.stiffness)
    for si, (alpha, beta) in enumerate(zip(s.stiffness, s.landmark_weight)):
        for it in range(s.max_iterations):
            V = D @ X
            A, B = _template_to_scan(V, D, act, target, tri, s, cos_max)
            A = alpha ** 2 * MtM / n + A
            extra = (_scan_to_template(V, Vh, tri, samples, sample_normals, s, cos_max, n)
                     if s.scan_to_template_weight > 0 else None)
            if extra is not None:
                A, B = A + extra[0], B + extra[1]
            if use_lm and beta > 0:
                A = A + beta ** 2 * DLtDL / n
                B = B + beta ** 2 * DLtUL / n
            Xn = splu(A.tocsc()).solve(np.asarray(B))
            moved = float(np.max(np.linalg.norm(D @ Xn - V, axis=1)))
            X = Xn
            if progress:
                progress("nicp", (si + (it + 1) / s.max_iterations) / steps)
            if moved < s.tolerance_mm:
                break
    return D @ X


def _stiffness(E: np.ndarray, n: int, gamma: float):
    """(M ⊗ G)ᵀ(M ⊗ G): one row block per edge, +G at vertex a, -G at vertex b (Amberg et al. 2007)."""
    import scipy.sparse as sp

    m = E.shape[0]
    g = np.array([1.0, 1.0, 1.0, gamma])
    rows = np.repeat(np.arange(m * 4), 2)
    cols = np.stack([E[:, 0:1] * 4 + np.arange(4), E[:, 1:2] * 4 + np.arange(4)], axis=2).reshape(-1)
    vals = np.stack([np.tile(g, (m, 1)), -np.tile(g, (m, 1))], axis=2).reshape(-1)
    MG = sp.csr_matrix((vals, (rows, cols)), shape=(4 * m, 4 * n))
    return (MG.T @ MG).tocsc()


def _template_to_scan(V, D, act, target: SurfaceQuery, tri, s: NicpSettings, cos_max: float):
    """The closest-point data term (A, B) of the active template vertices: their matches on
    the scan, away from its border, nearer than ``max_distance_mm``, normals agreeing."""
    import scipy.sparse as sp

    n = V.shape[0]
    c = target.query(V[act])
    N = vertex_normals(V, tri)[act]
    ok = (~c.on_border) & (c.distance < s.max_distance_mm) & (np.sum(N * c.normal, axis=1) > cos_max)
    w = np.zeros(n)
    w[np.nonzero(act)[0][ok]] = s.template_to_scan_weight / max(int(ok.sum()), 1)
    U = np.zeros((n, 3))
    U[act] = c.points
    return D.T @ sp.diags(w) @ D, D.T @ (w[:, None] * U)


def _scan_to_template(V, Vh, tri, samples, sample_normals, s: NicpSettings, cos_max: float, n: int):
    """The data term (A, B) of scan samples matched to the template's surface (barycentric rows)."""
    import scipy.sparse as sp

    cs = SurfaceQuery(V, tri).query(samples)
    oks = (~cs.on_border) & (cs.distance < s.max_distance_mm) & (np.sum(cs.normal * sample_normals, axis=1) > cos_max)
    k = int(oks.sum())
    if not k:
        return None
    tv = tri[cs.triangle[oks]]  # (k, 3)
    bw = cs.bary[oks]
    rr = np.repeat(np.arange(k), 12)
    cc = (tv[:, :, None] * 4 + np.arange(4)).reshape(-1)
    vv = (bw[:, :, None] * Vh[tv]).reshape(-1)
    Ds = sp.csr_matrix((vv, (rr, cc)), shape=(k, 4 * n))
    ws = s.scan_to_template_weight / k
    return ws * (Ds.T @ Ds), ws * (Ds.T @ samples[oks])
