"""How sure the fit is of the shape: the posterior of the shape coefficients, per vertex in mm.

A Laplace (Gauss-Newton) approximation at the fitted face: with the landmarks' residuals
``r(c)`` (pixels, weight ``w_l / sigma_l^2`` as in :func:`mitsuface.fit.landmark_fit.fit_landmarks`)
and the Gaussian prior ``|c|^2`` of the shape coefficients (standard deviations), the
posterior precision of c is ``H = J' W J + I`` with J the landmarks' image Jacobian, and its
covariance ``H^-1``.  What the landmarks do not constrain keeps the prior's spread; what
they pin down shrinks.  Per vertex, the covariance of its position is ``B_v H^-1 B_v'``
(B_v its 3 rows of the scaled basis, rotated into the camera frame); :func:`vertex_std_mm`
reports its standard deviation along the surface normal -- the direction a scan point's
distance to the reconstruction measures -- plus, in quadrature, the model's own floor
``model_floor_mm`` (what no coefficient can reach: the shape model's span; the benchmark
chooses it, see its docs page).

The image term also constrains the shape; it is left out here (conservative: the spread
it would remove is kept), and so is the uncertainty of the pose (the fitted pose is taken
as known).
"""
from __future__ import annotations

import numpy as np

from ..model.morphable import MorphableModel
from ..params import RenderParameters
from .landmark_fit import LANDMARK_SIGMA_MM, _project_with_jacobian, definition_weights

__all__ = ["shape_covariance", "vertex_std_mm", "MODEL_FLOOR_MM"]

MODEL_FLOOR_MM = 0.0
"""The model's own per-vertex error floor added in quadrature (0: only the coefficients' spread)."""


def shape_covariance(model: MorphableModel, params, landmark_vertices=None, *, n_shape: int | None = None,
                     sigma_mm: float = LANDMARK_SIGMA_MM, weights: np.ndarray | None = None) -> np.ndarray:
    """(k, k) posterior covariance of the first ``k`` shape coefficients (std units) given
    the 68 landmarks of each photo at its fitted parameters (its camera at the photo's size).

    Args:
        params: one :class:`~mitsuface.params.RenderParameters`, or one per photo of a fit
            (their landmarks' information adds up: one identity).
        landmark_vertices: (68,) the model vertex of each landmark (the landmark fit's,
            after contour correspondence), or one such per photo; default the model's
            iBUG-68 vertices.
        n_shape: components (default: all).
        sigma_mm: the landmarks' noise on the face (the landmark fit's).
        weights: (68,) landmark weights (default the landmark definitions').
    """
    k = model.shape.n_components if n_shape is None else min(int(n_shape), model.shape.n_components)
    ps = [params] if isinstance(params, RenderParameters) else list(params)
    if landmark_vertices is None or np.ndim(landmark_vertices[0]) == 0:
        landmark_vertices = [landmark_vertices] * len(ps)
    H = np.eye(k)
    for p, lv in zip(ps, landmark_vertices):
        H += _landmark_information(model, p, lv, k, sigma_mm, weights)
    return np.linalg.inv(H)


def _landmark_information(model: MorphableModel, p: RenderParameters, landmark_vertices, k: int, sigma_mm: float,
                          weights) -> np.ndarray:
    """(k, k) ``J' W J`` of one photo's landmarks in the first k shape coefficients."""
    ids = np.asarray(model.ibug68 if landmark_vertices is None else landmark_vertices, np.int64)
    w = definition_weights() if weights is None else np.asarray(weights, np.float64)
    R = p.pose.rotation
    X = model.vertices(p.coefficients)[ids].astype(np.float64)
    P = X @ R.T + np.asarray(p.pose.translation_mm)
    _, Jp = _project_with_jacobian(P, p.camera.focal_px, p.camera.principal_point)
    if Jp is None:
        raise ValueError("a landmark vertex lies behind the camera")
    B = model.shape.scaled_basis[:, :k].astype(np.float64).reshape(-1, 3, k)[ids]  # (68, 3, k) model frame
    J = np.einsum("lij,jm,lmk->lik", Jp, R, B)  # (68, 2, k): d(u, v)/dc
    sigma_px = sigma_mm * p.camera.focal_px / np.maximum(-P[:, 2], 1e-6)
    return np.einsum("l,lia,lib->ab", w / sigma_px ** 2, J, J)


def vertex_std_mm(model: MorphableModel, p: RenderParameters, covariance: np.ndarray, *,
                  model_floor_mm: float = MODEL_FLOOR_MM) -> np.ndarray:
    """(n,) float64: each vertex's posterior standard deviation along its normal (mm), with
    the model's floor added in quadrature."""
    from ..model.geometry import vertex_normals

    k = covariance.shape[0]
    V = model.vertices(p.coefficients)
    N = vertex_normals(V, model.triangles)  # model frame: the rotation leaves n' C n unchanged
    B = model.shape.scaled_basis[:, :k].astype(np.float64).reshape(-1, 3, k)
    Bn = np.einsum("vi,vik->vk", N, B)  # (n, k): the normal component of each basis vector
    L = np.linalg.cholesky(covariance + 1e-12 * np.eye(k))
    var = np.sum((Bn @ L) ** 2, axis=1)
    return np.sqrt(var + model_floor_mm ** 2)
