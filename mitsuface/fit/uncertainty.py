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

The image's information enters as the photometric fit's estimate of the shape taken as one
more measurement of the coefficients with variance ``g`` each (prior units; the stage's
``shape_gate``): :func:`gate_shape` combines it with the landmark posterior (the image moves
the shape only where the landmarks leave it free) and :func:`combined_covariance` is the
posterior of both.  The uncertainty of the pose is left out (the fitted pose is taken as
known).
"""
from __future__ import annotations

import numpy as np

from ..model.morphable import MorphableModel
from ..params import RenderParameters
from .landmark_fit import LANDMARK_SIGMA_MM, _project_with_jacobian, definition_weights

__all__ = ["shape_covariance", "gate_shape", "combined_covariance", "vertex_std_mm", "MODEL_FLOOR_MM",
           "IMAGE_SHAPE_VARIANCE"]

MODEL_FLOOR_MM = 0.0
"""The model's own per-vertex error floor added in quadrature (0: only the coefficients' spread)."""


IMAGE_SHAPE_VARIANCE = 1.0
"""``g``: the variance (in prior units, per coefficient) given to the photometric fit's own
estimate of the shape coefficients when it is combined with the landmark posterior (the
default schedule's ``shape_gate``).  1: the image is trusted as far as the prior's spread.
Chosen on ``scripts/bench_conditions.py``'s choosing half (james, even seeds) among 0.05,
0.2, 0.5, 1 and 3; see ``docs/bench_conditions.md``."""


def gate_shape(start: np.ndarray, shape: np.ndarray, covariance: np.ndarray, image_variance: float) -> np.ndarray:
    """The shape the image may move, given the landmarks: ``a_L + S (S + g I)^-1 (a - a_L)``.

    The posterior mean of two Gaussian measurements of the coefficients: the landmark fit's
    ``start`` (a_L) with covariance ``covariance`` (S, :func:`shape_covariance`) and the
    photometric fit's ``shape`` (a) with variance ``image_variance`` (g) in every direction.
    Along directions the landmarks pin down (S small against g) the landmark fit's shape is
    kept; along those they leave to the prior (S near 1) the image's is.  Coefficients past
    S's size keep ``shape``'s values.

    Args:
        start: (k0,) the landmark fit's coefficients (shorter ones are padded with zeros).
        shape: (n,) or (segments, n) the photometric fit's.
        covariance: (k, k).
        image_variance: g > 0.
    Returns:
        An array shaped like ``shape``.
    """
    if not image_variance > 0:
        raise ValueError(f"image_variance must be > 0, got {image_variance!r}")
    a = np.asarray(shape, np.float64)
    rows = a.reshape(-1, a.shape[-1]).copy()
    k = min(covariance.shape[0], rows.shape[1])
    a0 = np.zeros(k)
    s0 = np.ravel(start)[:k]
    a0[:len(s0)] = s0
    S = covariance[:k, :k]
    gain = S @ np.linalg.inv(S + image_variance * np.eye(k))
    rows[:, :k] = a0 + (rows[:, :k] - a0) @ gain.T
    return rows.reshape(a.shape).astype(np.asarray(shape).dtype)


def combined_covariance(covariance: np.ndarray, image_variance: float) -> np.ndarray:
    """The posterior covariance of the landmarks' (``covariance``) and the image's (``g I``)
    estimates together: ``(S^-1 + I / g)^-1``."""
    k = covariance.shape[0]
    return np.linalg.inv(np.linalg.inv(covariance) + np.eye(k) / float(image_variance))


def shape_covariance(model: MorphableModel, params, landmark_vertices=None, *, n_shape: int | None = None,
                     sigma_mm: float = LANDMARK_SIGMA_MM, weights: np.ndarray | None = None) -> np.ndarray:
    """(k, k) posterior covariance of the first ``k`` shape coefficients (std units) given
    the 68 landmarks of each photo at its fitted parameters (its camera at the photo's size).

    Args:
        params: one :class:`~mitsuface.params.RenderParameters`, or one per photo of a fit
            (their landmarks' information adds up: one identity).
        landmark_vertices: (68,) the model vertex of each landmark (the landmark fit's,
            after contour correspondence), or one such (or None) per photo; default the
            model's iBUG-68 vertices.
        n_shape: components (default: all).
        sigma_mm: the landmarks' noise on the face (the landmark fit's).
        weights: (68,) landmark weights (default the landmark definitions').
    """
    k = model.shape.n_components if n_shape is None else min(int(n_shape), model.shape.n_components)
    ps = [params] if isinstance(params, RenderParameters) else list(params)
    if landmark_vertices is None or (landmark_vertices[0] is not None and np.ndim(landmark_vertices[0]) == 0):
        landmark_vertices = [landmark_vertices] * len(ps)  # none, or one (68,) array for every photo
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
