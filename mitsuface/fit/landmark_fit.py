"""Pose and shape from 68 iBUG landmarks (the landmark-only fit; pure numpy).

This is the fast initialisation of the analysis-by-synthesis fit, in the manner of eos
(Huber et al. 2016): a closed-form camera, then rounds of

1. **contour correspondence** (see below; not in the first round);
2. **pose** -- rigid pose (and optionally the focal length) by Levenberg-Marquardt on
   the perspective reprojection error of the landmark vertices;
3. **shape and expression** -- coefficients by regularised linear least squares of the
   perspective projection linearised at the current face, i.e. damped Gauss-Newton on

       sum_l w_l |x_l - proj(R (m_l + B_l c) + t)|^2 / sigma_l^2
         + shape_prior_weight * sum_i c_i^2
         + expression_prior_weight * sum_j (e_j / prior_std)^2

   with shape coefficients c in standard deviations (paper eq. 2: the prior is
   ``sum c**2``), expression weights e with their prior standard deviation
   (:class:`~mitsuface.model.expressions.Blendshapes` ``prior_std``) and bounded to
   :data:`EXPRESSION_BOUNDS` (active-set solve).  sigma_l is the landmark noise,
   :data:`LANDMARK_SIGMA_MM` millimetres on the face converted to pixels at each
   landmark's depth, so the weights mean the same at every image resolution and weight
   1 is the MAP estimate.  The pose's six columns are solved together with the
   coefficients in this step (eos alternates strictly; with a perspective camera the
   coupling of yaw and face width then takes dozens of rounds instead of a few).

**Contour.** The jaw landmarks (iBUG 0-16) of a 2-D annotation lie on the face's
*outline*, which at a non-frontal pose is the occluding silhouette of the cheek, not
fixed mesh vertices.  As in eos, each jaw landmark except the chin (8) is re-assigned in
every round after the first to the candidate vertex whose projection is nearest to it.
The candidates are derived from the model's mesh, with no hand-made contour list:

* a band of vertices inside the jaw line of the mean face (seen from the front, the
  polygon through landmarks 0-16, closed above its ends), less than
  :data:`CONTOUR_BAND_FRACTION` of the face width from it, not behind the jaw line's
  ends (that keeps out the ears), on the landmark's side of the chin and within
  :data:`CONTOUR_SLIDE` landmark spacings of it along the jaw line;
* of those, the ones on the silhouette under the current pose and shape: front-facing
  vertices with a back-facing neighbour;
* plus the landmark's own fixed vertex, which wins unless a silhouette vertex projects
  nearer, so a frontal face keeps its jaw vertices.

The first round uses the fixed jaw vertices (down-weighted by cos^2(yaw)), so that the
search starts from a face of about the right width and pose; searching from the mean
face at once lets wrong silhouette matches lock in a wrong elevation.  The band stays
inside the jaw line on purpose: below it (the underside of the chin) the outline would
trade off against the head's elevation, which landmarks of a near-frontal face barely
constrain.  With ``contour=False`` the jaw landmarks keep their fixed vertices in every
round, down-weighted by cos^2(yaw).

Conventions are those of :mod:`mitsuface.params` (camera frame looking down -z, mm;
image coordinates in continuous pixels from the top-left corner).

Usage::

    camera = default_camera_for_image(w, h)
    fit = fit_landmarks(model, read_pts("photo.pts"), camera)
    fit.pose, fit.coefficients, fit.rms_px
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from ..model.expressions import EXPRESSION_BOUNDS, Blendshapes, ExpressionPrior
from ..model.geometry import inside_polygon, vertex_normals
from ..model.morphable import FaceCoefficients, MorphableModel
from ..model.rigid import rodrigues, skew
from ..params import Camera, Pose, project_points

__all__ = ["LandmarkFit", "estimate_pose", "fit_landmarks", "default_camera_for_image",
           "model_landmarks", "validate_landmarks", "JAW_LANDMARKS", "CHIN_LANDMARK",
           "DEFAULT_FOCAL_FACTOR", "LANDMARK_SIGMA_MM", "EXPRESSION_BOUNDS",
           "CONTOUR_BAND_FRACTION", "BROW_LANDMARKS", "NASION_LANDMARK", "JAW_SIGMA_FACTOR",
           "BROW_SIGMA_FACTOR", "NASION_SIGMA_FACTOR", "definition_weights", "group_weights"]

N_LANDMARKS = 68
JAW_LANDMARKS = tuple(range(17))
"""iBUG jaw-contour landmarks (0-based): 0-7 one side, 8 the chin, 9-16 the other side."""
CHIN_LANDMARK = 8
BROW_LANDMARKS = tuple(range(17, 27))
"""iBUG eyebrow landmarks (0-based)."""
NASION_LANDMARK = 27
"""iBUG 28 (1-based): the top of the nose bridge, between the eyes."""
INNER_LANDMARKS = tuple(range(17, 68))

DEFAULT_FOCAL_FACTOR = 1.4
"""Default focal length in units of the image's longer side: a 50 mm lens on 36 mm film
(the longer side of a full-frame sensor) gives f = 50/36 = 1.39 x the longer side; the
horizontal field of view is then ~40 degrees, typical of portraits."""
DEFAULT_N_SHAPE = 30
"""Shape coefficients fitted by default (fewer if the model has fewer): 68 landmarks
constrain only the coarse shape.  The landmark-only start of ``mitsuface fit``
(:func:`mitsuface.fit.photos.initial_parameters`) uses this too."""
DEFAULT_ITERATIONS = 8
LANDMARK_SIGMA_MM = 4.0
"""Assumed landmark noise, millimetres on the face (~5 px for a 60 mm inter-ocular
distance imaged at 80 px): scales the data term against the priors.  It covers the
detector's or annotator's noise *and* the difference between their landmark definitions
and the model's landmark vertices: on the real scan (``scripts/bench_real.py``) even the
best fit leaves 5-7 px rms (4-6 mm) at 512 px, and with 2.5 mm the fit followed that
mismatch (NoW error 1.32-1.39 mm, worse than the mean face's 1.02 mm)."""
DEFAULT_SHAPE_PRIOR_WEIGHT = 1.0
DEFAULT_EXPRESSION_PRIOR_WEIGHT = 1.0
JAW_SIGMA_FACTOR = 4.0
"""Noise of the 17 jaw-contour landmarks relative to the inner ones.  Annotators and
detectors place the jaw line least consistently (it is an outline, not a feature point),
and a model's jaw landmark vertices follow one annotation convention: measured on the real
scan (``scripts/bench_real.py``), jaw landmarks at full weight made the landmark-only fit
shrink the face and pull it 70-90 mm (11-14 %) towards the camera; at 0.3 of the weight
(factor 1.8) still 34-39 mm; with factor 4 and 4 mm landmark noise (the defaults) 10-25 mm."""
BROW_SIGMA_FACTOR = 2.0
"""Noise of the 10 eyebrow landmarks relative to the inner ones.  They mark the eyebrow
*hair*, which sits at a person's own height on the brow ridge, while the model's brow
landmarks are fixed vertices of the skin.  Measured on the real scan (``scripts/bench_real.py``):
the default model's mean face puts its brow landmarks 4.3 mm above the scan's when the
inner landmarks are aligned, and at full weight they tilted the landmark-only fit's head
by 4-8 degrees of pitch; at factor 2 (with :data:`NASION_SIGMA_FACTOR` 3) the landmark-only
fit's NoW error falls from 1.056 to 1.004 mm on average over the four views (1.025 / 0.992
/ 1.175 / 1.032 -> 0.984 / 0.986 / 1.031 / 1.015)."""
NASION_SIGMA_FACTOR = 3.0
"""Noise of landmark 27 (the top of the nose bridge) relative to the inner ones: a point on a
smooth saddle that annotators place anywhere along a centimetre of the bridge (on the real
scan the mean face's is 9.6 mm below the scan's).  Factor 3: see :data:`BROW_SIGMA_FACTOR`."""


def definition_weights(jaw_sigma_factor: float = JAW_SIGMA_FACTOR,
                       brow_sigma_factor: float = BROW_SIGMA_FACTOR,
                       nasion_sigma_factor: float = NASION_SIGMA_FACTOR) -> np.ndarray:
    """(68,) weights of the landmarks for how consistently they are defined: 1 for the eyes,
    nose and mouth, 1 / factor^2 for the jaw outline, the eyebrows and the nose bridge's top.
    The landmark fit and the photometric fit's landmark term share them."""
    for k, v in (("jaw_sigma_factor", jaw_sigma_factor), ("brow_sigma_factor", brow_sigma_factor),
                 ("nasion_sigma_factor", nasion_sigma_factor)):
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not v > 0:
            raise ValueError(f"{k} must be a number > 0, got {v!r}")
    return group_weights(1.0 / jaw_sigma_factor ** 2, 1.0 / brow_sigma_factor ** 2, 1.0 / nasion_sigma_factor ** 2)


def group_weights(jaw: float, brow: float, nasion: float) -> np.ndarray:
    """(68,) landmark weights: ``jaw`` for the jaw outline, ``brow`` for the eyebrows,
    ``nasion`` for the nose bridge's top, 1 for the others."""
    w = np.ones(N_LANDMARKS)
    w[list(JAW_LANDMARKS)] = jaw
    w[list(BROW_LANDMARKS)] = brow
    w[NASION_LANDMARK] = nasion
    return w


CONTOUR_BAND_FRACTION = 0.35
"""Width of the contour candidate band inside the jaw line, as a fraction of the face
width (distance between iBUG landmarks 0 and 16): ~50 mm on the default model, enough
for the outline of the cheek and chin at 60 degrees of yaw (it passes ~40 mm inside the
jaw line there)."""
CONTOUR_DEPTH_FRACTION = 0.05
"""Candidates lie at most this fraction of the face width behind the rearmost jaw landmark
(keeps the ears, which lie behind the jaw line's ends, out of the band)."""
CONTOUR_SLIDE = 3.0
"""A jaw landmark's candidates lie within this many landmark spacings of it along the jaw
line (its own stretch of the outline)."""
FOCAL_RANGE = (0.2, 10.0)
"""Focal-length refinement is clamped to this range, in units of the image's longer side."""
POSE_LM_ITERATIONS = 30
SHAPE_GN_STEPS = 3
IMAGE_MARGIN = 1.0
"""Landmarks may lie up to this many image sizes outside the image (generous)."""


# ------------------------------------------------------------------ helpers
def default_camera_for_image(width: int, height: int) -> Camera:
    """The camera assumed for a photograph of unknown focal length.

    ``focal_px = DEFAULT_FOCAL_FACTOR * max(width, height)`` (a 50 mm lens on full-frame
    36 mm film, relative to the image's longer side), principal point at the centre.
    """
    return Camera(int(width), int(height), DEFAULT_FOCAL_FACTOR * max(int(width), int(height)))


def model_landmarks(model: MorphableModel, coefficients: FaceCoefficients | None = None) -> np.ndarray:
    """The 68 iBUG landmark positions of a face, (68, 3) float64, model frame, mm."""
    if not model.has_ibug68:
        raise ValueError(f"model {model.metadata.get('name', '?')!r} has no 68 iBUG landmarks")
    c = model.mean_coefficients() if coefficients is None else coefficients
    if c.segmented:
        return model.vertices(c)[model.ibug68].astype(np.float64)
    model._check(c)
    return _vertices_at(model, model.ibug68, c.shape, c.expression)


def _vertices_at(model: MorphableModel, ids: np.ndarray, shape_c, expr_c) -> np.ndarray:
    """Positions of some vertices only (fast: avoids the full shape vector)."""
    shape_c = np.asarray(shape_c, np.float64).reshape(-1)
    expr_c = np.asarray(expr_c, np.float64).reshape(-1)
    rows = (3 * np.asarray(ids)[:, None] + np.arange(3)[None, :]).reshape(-1)
    X = model.shape.mean[rows].astype(np.float64)
    if shape_c.size:
        X = X + model.shape.scaled_basis[rows, : shape_c.size].astype(np.float64) @ shape_c
    if expr_c.size:
        X = X + model.expressions.scaled_basis[rows, : expr_c.size].astype(np.float64) @ expr_c
    return X.reshape(-1, 3)


def validate_landmarks(points, camera: Camera | None = None, *, n: int = N_LANDMARKS,
                       what: str = "landmarks") -> np.ndarray:
    """Check 2-D landmarks and return them as (n, 2) float64.

    Raises ValueError naming the problem: wrong shape, NaN/infinity, points far outside the
    image (more than :data:`IMAGE_MARGIN` image sizes), or a degenerate set (all points
    equal or on one line), which cannot determine a pose.
    """
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected an array of numbers, got {type(points).__name__}") from None
    if p.shape != (n, 2):
        raise ValueError(f"{what}: expected shape ({n}, 2), got {p.shape}")
    bad = ~np.all(np.isfinite(p), axis=1)
    if bad.any():
        raise ValueError(f"{what}: {int(bad.sum())} points are NaN or infinite "
                         f"(first: index {int(np.flatnonzero(bad)[0])})")
    if camera is not None:
        w, h = camera.width_px, camera.height_px
        m = IMAGE_MARGIN
        out = ((p[:, 0] < -m * w) | (p[:, 0] > (1 + m) * w) | (p[:, 1] < -m * h) | (p[:, 1] > (1 + m) * h))
        if out.any():
            i = int(np.flatnonzero(out)[0])
            raise ValueError(f"{what}: {int(out.sum())} points lie far outside the {w}x{h} image "
                             f"(e.g. index {i} at ({p[i, 0]:.1f}, {p[i, 1]:.1f})); are they for "
                             f"another image or in another unit?")
    centred = p - p.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False) / math.sqrt(n)
    if sv[0] < 1.0:
        raise ValueError(f"{what}: degenerate, all points (nearly) equal "
                         f"(spread {sv[0]:.3g} px)")
    if sv[1] < 1e-3 * sv[0] + 1e-6:
        raise ValueError(f"{what}: degenerate, all points lie on one line")
    return p


# ------------------------------------------------------------- rotations
def _angles_from_rotation(R: np.ndarray) -> tuple[float, float, float]:
    """(azimuth, elevation, roll) with ``R = Rz(roll) Rx(elevation) Ry(azimuth)``."""
    el = math.asin(float(np.clip(R[2, 1], -1.0, 1.0)))
    az = math.atan2(-R[2, 0], R[2, 2])
    roll = math.atan2(-R[0, 1], R[1, 1])
    return az, el, roll


def _pose(R: np.ndarray, t: np.ndarray) -> Pose:
    az, el, roll = _angles_from_rotation(R)
    return Pose(az, el, roll, tuple(float(x) for x in t))


# ------------------------------------------------------------ projection
def _project_with_jacobian(P: np.ndarray, f: float, c: tuple[float, float]):
    """Image points (L, 2) of camera-frame points P (L, 3) and d(u, v)/dP (L, 2, 3)."""
    z = -P[:, 2]
    if np.any(z <= 1e-6):
        return None, None
    u = c[0] + f * P[:, 0] / z
    v = c[1] - f * P[:, 1] / z
    J = np.zeros((P.shape[0], 2, 3))
    J[:, 0, 0] = f / z
    J[:, 0, 2] = f * P[:, 0] / z**2
    J[:, 1, 1] = -f / z
    J[:, 1, 2] = -f * P[:, 1] / z**2
    return np.stack([u, v], 1), J


def _affine_pose(X: np.ndarray, x: np.ndarray, camera: Camera, w: np.ndarray):
    """Closed-form pose from a scaled-orthographic camera: (R, t).

    Fits the affine camera ``[u - cx, cy - v] = A X + b`` by weighted linear least
    squares, takes the nearest rotation to A's rows (SVD), the scale s as the mean
    singular value and the centroid's depth as ``focal / s``.
    """
    cx, cy = camera.principal_point
    f = camera.focal_px
    q = np.stack([x[:, 0] - cx, cy - x[:, 1]], 1)
    sw = np.sqrt(w)[:, None]
    Xc = (w[:, None] * X).sum(0) / w.sum()
    D = np.hstack([X - Xc, np.ones((X.shape[0], 1))])
    sol, *_ = np.linalg.lstsq(D * sw, q * sw, rcond=None)
    A = sol[:3].T  # (2, 3)
    qc = sol[3]    # image position of the centroid (centred, y up)
    U, S, Vt = np.linalg.svd(A, full_matrices=False)
    if S[1] <= 1e-9 * max(S[0], 1e-300):
        raise ValueError("landmarks do not determine a pose (affine camera of rank < 2)")
    R12 = U @ Vt
    R = np.vstack([R12, np.cross(R12[0], R12[1])])
    s = float(S.mean())
    depth = f / s
    Pc = np.array([qc[0] * depth / f, qc[1] * depth / f, -depth])
    return R, Pc - R @ Xc


def _refine_pose(X, x, camera: Camera, w, R, t, *, fit_focal=False, iterations=POSE_LM_ITERATIONS):
    """Levenberg-Marquardt on the weighted perspective reprojection error.

    Parameters: a left rotation increment (R <- exp([dw]x) R), the translation and,
    with ``fit_focal``, log(focal).  Returns (R, t, focal_px).
    """
    c = camera.principal_point
    f = camera.focal_px
    side = max(camera.width_px, camera.height_px)
    fmin, fmax = FOCAL_RANGE[0] * side, FOCAL_RANGE[1] * side
    sw = np.sqrt(w)

    def residual(R, t, f):
        P = X @ R.T + t
        proj, J = _project_with_jacobian(P, f, c)
        if proj is None:
            return None, None, None, None
        e = (x - proj) * sw[:, None]
        return P, proj, J, e

    P, proj, J, e = residual(R, t, f)
    if P is None:
        return R, t, f
    cost = float(np.sum(e * e))
    lam = 1e-3
    n_par = 7 if fit_focal else 6
    for _ in range(iterations):
        q = P - t  # R X
        Jw = -np.einsum("lij,ljk->lik", J, skew(q))       # d proj / d omega, (L, 2, 3)
        cols = [Jw, J]                                    # d proj / d t = J
        if fit_focal:
            cols.append((proj - np.asarray(c))[:, :, None])  # d proj / d log f
        G = np.concatenate(cols, axis=2) * sw[:, None, None]
        G = G.reshape(-1, n_par)
        r = e.reshape(-1)
        H = G.T @ G
        g = G.T @ r
        improved = False
        for _try in range(8):
            step = np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), g)
            R2 = rodrigues(step[:3]) @ R
            t2 = t + step[3:6]
            f2 = float(np.clip(f * math.exp(step[6]), fmin, fmax)) if fit_focal else f
            P2, proj2, J2, e2 = residual(R2, t2, f2)
            if P2 is not None:
                cost2 = float(np.sum(e2 * e2))
                if cost2 <= cost:
                    R, t, f, P, proj, J, e = R2, t2, f2, P2, proj2, J2, e2
                    rel = (cost - cost2) / max(cost, 1e-12)
                    cost = cost2
                    lam = max(lam / 3.0, 1e-9)
                    improved = True
                    break
            lam *= 4.0
        if not improved or rel < 1e-10 or np.linalg.norm(step) < 1e-10:
            break
    U, _, Vt = np.linalg.svd(R)   # keep R exactly orthonormal
    return U @ Vt, t, f


def _check_pose_inputs(model_points_mm, image_points, weights):
    X = np.asarray(model_points_mm, np.float64)
    x = np.asarray(image_points, np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"model points must be (L, 3), got {X.shape}")
    if x.shape != (X.shape[0], 2):
        raise ValueError(f"image points must be ({X.shape[0]}, 2) to match the model points, got {x.shape}")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(x))):
        raise ValueError("model or image points contain NaN or infinity")
    w = np.ones(X.shape[0]) if weights is None else np.asarray(weights, np.float64).reshape(-1)
    if w.shape[0] != X.shape[0] or np.any(~np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"weights must be {X.shape[0]} finite numbers >= 0")
    if np.count_nonzero(w) < 4:
        raise ValueError(f"a pose needs at least 4 weighted points, got {np.count_nonzero(w)}")
    return X, x, w


def estimate_pose(model_points_mm, image_points, camera: Camera, weights=None) -> Pose:
    """Rigid pose mapping model points onto their images.

    Closed form first (scaled-orthographic camera by linear least squares, nearest
    rotation by SVD, depth ``focal / scale``), then Levenberg-Marquardt on the
    perspective reprojection error over the rotation and translation.

    Args:
        model_points_mm: (L, 3) model-frame points, mm (L >= 4, not coplanar for the
            closed form to be unique).
        image_points: (L, 2) their image positions, internal pixel coordinates.
        camera: the pinhole camera (focal length and principal point are used).
        weights: optional (L,) non-negative weights of the squared errors.
    Returns:
        The :class:`~mitsuface.params.Pose`.
    """
    X, x, w = _check_pose_inputs(model_points_mm, image_points, weights)
    R, t = _affine_pose(X, x, camera, w)
    R, t, _ = _refine_pose(X, x, camera, w, R, t)
    return _pose(R, t)


# --------------------------------------------------------------- contour
@dataclass(frozen=True, eq=False)
class _ContourBand:
    """Candidate vertices for the jaw landmarks, and the mesh edges for the silhouette."""

    candidates: tuple[np.ndarray, ...]  # per jaw landmark 0..16, vertex ids (chin: empty)
    edges: np.ndarray                   # (E, 2) unique mesh edges


def _contour_band(model: MorphableModel) -> _ContourBand:
    """The candidate band along the jaw, from the mean mesh (see the module docstring)."""
    V = model.shape.mean.reshape(-1, 3).astype(np.float64)
    ids = model.ibug68
    J = V[ids[list(JAW_LANDMARKS)]]
    xy = V[:, :2]
    poly = J[:, :2]
    width = float(np.linalg.norm(J[0, :2] - J[16, :2]))
    # distance to the jaw polyline and the position along it (0..16, in landmarks)
    d = np.full(V.shape[0], np.inf)
    along = np.zeros(V.shape[0])
    for i in range(16):
        a, b = poly[i], poly[i + 1]
        ab = b - a
        s = np.clip(((xy - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        di = np.linalg.norm(xy - (a + s[:, None] * ab), axis=1)
        nearer = di < d
        d[nearer] = di[nearer]
        along[nearer] = i + s[nearer]
    # close the jaw line above its ends (landmarks 0 and 16 are at the temples; the
    # outline there may lie a little higher) and take the band inside that polygon:
    # turning the head moves the outline *inwards*, over the cheek.  (Not outside it:
    # under the jaw the outline would trade off against the head's elevation.)
    up = np.array([0.0, CONTOUR_BAND_FRACTION * width])
    inside = inside_polygon(xy, np.vstack([poly, poly[16] + up, poly[0] + up]))
    in_band = inside & (d <= CONTOUR_BAND_FRACTION * width)
    # only the front of the face: not behind the jaw landmarks (that is where the ears
    # and their folds are)
    in_band &= V[:, 2] >= J[:, 2].min() - CONTOUR_DEPTH_FRACTION * width
    chin_x = J[CHIN_LANDMARK, 0]
    cands = []
    for j in JAW_LANDMARKS:
        if j == CHIN_LANDMARK:
            cands.append(np.zeros(0, np.int64))
            continue
        same_side = np.sign(V[:, 0] - chin_x) == np.sign(J[j, 0] - chin_x)
        level = np.abs(along - j) <= CONTOUR_SLIDE
        cands.append(np.flatnonzero(in_band & same_side & level))
    tri = model.triangles.astype(np.int64)
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    return _ContourBand(tuple(cands), e)


def _contour_correspondences(model, band: _ContourBand, V_model, R, t, camera, f, x, ids):
    """Re-assign jaw landmarks to the nearest-projecting silhouette candidates."""
    P = V_model @ R.T + t
    N = vertex_normals(V_model, model.triangles) @ R.T
    front = np.einsum("ij,ij->i", N, -P) > 0
    e = band.edges
    flip = front[e[:, 0]] != front[e[:, 1]]
    sil = np.zeros(V_model.shape[0], bool)
    fe = e[flip]
    sil[np.where(front[fe[:, 0]], fe[:, 0], fe[:, 1])] = True
    new = ids.copy()
    c = camera.principal_point
    for j in JAW_LANDMARKS:
        cand = band.candidates[j]
        if cand.size == 0:
            continue
        cand = cand[sil[cand] & (P[cand, 2] < -1e-6)]
        cand = np.concatenate([[ids[j]], cand])
        Pc = P[cand]
        z = -Pc[:, 2]
        uv = np.stack([c[0] + f * Pc[:, 0] / z, c[1] - f * Pc[:, 1] / z], 1)
        new[j] = cand[int(np.argmin(np.sum((uv - x[j]) ** 2, axis=1)))]
    return new


# ------------------------------------------------------------ shape step
def _bounded_quadratic(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                       max_rounds: int = 30) -> np.ndarray:
    """argmin 1/2 x'Hx - g'x subject to lo <= x <= hi (H positive definite), active set."""
    k = g.shape[0]
    fixed = np.zeros(k, bool)
    x = np.zeros(k)
    for _ in range(max_rounds):
        free = ~fixed
        x_f = x.copy()
        if free.any():
            rhs = g[free] - H[np.ix_(free, fixed)] @ x[fixed]
            x_f[free] = np.linalg.solve(H[np.ix_(free, free)], rhs)
        viol = free & ((x_f < lo - 1e-12) | (x_f > hi + 1e-12))
        if viol.any():
            x = x_f
            x[viol] = np.clip(x_f[viol], lo[viol], hi[viol])
            fixed |= viol
            continue
        x = x_f
        # release bound variables whose gradient points inside the box
        grad = H @ x - g
        release = fixed & (((x <= lo) & (grad < -1e-12)) | ((x >= hi) & (grad > 1e-12)))
        if not release.any():
            break
        fixed &= ~release
    return np.clip(x, lo, hi)


def _joint_refine(x, w, M, B, coef, R, t, camera: Camera, prior, lo, hi, sigma_mm, *,
                  fit_focal=False, steps=SHAPE_GN_STEPS):
    """Damped Gauss-Newton steps on pose and coefficients together.

    Minimises ``sum_l w_l |x_l - proj(R (M_l + B_l c) + t)|^2 / sigma_l^2 + c'Qc + q'c``
    with sigma_l = ``sigma_mm`` at landmark l's depth, in pixels, and lo <= c <= hi;
    ``prior`` is the pair (Q, q) (the shape prior on the diagonal, the expression prior
    of :class:`~mitsuface.model.expressions.ExpressionPrior`).
    Each step solves the regularised linear least squares of the projection linearised
    at the current face (the shape step of eos) with the pose's columns added, so that
    couplings such as yaw against face width are resolved in a few steps.

    Args:
        M: (L, 3) mean positions of the landmark vertices; B: (L, 3, k) their scaled
            basis rows (shape then expression).
    Returns:
        (R, t, focal_px, coef).
    """
    c = camera.principal_point
    side = max(camera.width_px, camera.height_px)
    fmin, fmax = FOCAL_RANGE[0] * side, FOCAL_RANGE[1] * side
    k = coef.shape[0]
    n_pose = 7 if fit_focal else 6
    f = camera.focal_px
    Q, q = prior

    def evaluate(R, t, f, coef):
        Xm = M + B @ coef
        P = Xm @ R.T + t
        proj, J = _project_with_jacobian(P, f, c)
        if proj is None:
            return None
        wl = w / (sigma_mm * f / (-P[:, 2])) ** 2
        e = x - proj
        cost = float(np.sum(wl * np.sum(e * e, axis=1)) + coef @ Q @ coef + q @ coef)
        return P, proj, J, wl, e, cost

    state = evaluate(R, t, f, coef)
    if state is None:
        return R, t, f, coef
    lam = 1e-4
    lo_all = np.concatenate([np.full(n_pose, -np.inf), lo])
    hi_all = np.concatenate([np.full(n_pose, np.inf), hi])
    reg = np.zeros((n_pose + k, n_pose + k))
    reg[n_pose:, n_pose:] = Q
    for _ in range(steps):
        P, proj, J, wl, e, cost = state
        cols = [-np.einsum("lij,ljk->lik", J, skew(P - t)), J]
        if fit_focal:
            cols.append((proj - np.asarray(c))[:, :, None])
        cols.append(np.einsum("lij,jm,lmk->lik", J, R, B))
        G = np.concatenate(cols, axis=2)                                   # (L, 2, n_pose + k)
        H = np.einsum("l,lia,lib->ab", wl, G, G)
        g = np.einsum("l,lia,li->a", wl, G, e)
        g[n_pose:] -= Q @ coef + 0.5 * q
        H = H + reg
        for _try in range(8):
            Hd = H + lam * np.diag(np.diag(H) + 1e-9)
            cur = np.concatenate([np.zeros(n_pose), coef])
            # solve for the new values (pose increments from 0, coefficients absolute)
            new = _bounded_quadratic(Hd, g + Hd @ cur, lo_all, hi_all)
            step = new - cur
            R2 = rodrigues(step[:3]) @ R
            t2 = t + step[3:6]
            f2 = float(np.clip(f * math.exp(step[6]), fmin, fmax)) if fit_focal else f
            coef2 = new[n_pose:]
            s2 = evaluate(R2, t2, f2, coef2)
            if s2 is not None and s2[-1] <= cost:
                R, t, f, coef, state = R2, t2, f2, coef2, s2
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
        else:
            break
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt, t, f, coef


@dataclass(frozen=True)
class LandmarkFit:
    """Result of :func:`fit_landmarks`.

    Attributes:
        pose: the rigid pose, model frame -> camera frame.
        coefficients: shape (std units) and expression weights; colour left at the mean.
        camera: the camera (its focal length refined when ``fit_focal``).
        residual_px: (68,) float64 distance of each landmark from the projection of its
            (final) model vertex, pixels.
        rms_px: root mean square of ``residual_px``.
        landmark_vertices: (68,) int32 vertex of each landmark at the end, the jaw ones
            after contour correspondence.
    """

    pose: Pose
    coefficients: FaceCoefficients
    camera: Camera
    residual_px: np.ndarray
    rms_px: float
    landmark_vertices: np.ndarray


def fit_landmarks(model: MorphableModel, image_points, camera: Camera, *,
                  n_shape: int | None = DEFAULT_N_SHAPE,
                  n_expression: int | None = None,
                  shape_prior_weight: float = DEFAULT_SHAPE_PRIOR_WEIGHT,
                  expression_prior_weight: float = DEFAULT_EXPRESSION_PRIOR_WEIGHT,
                  iterations: int = DEFAULT_ITERATIONS,
                  contour: bool = True,
                  fit_focal: bool = False,
                  landmark_weights=None,
                  landmark_sigma_mm: float = LANDMARK_SIGMA_MM,
                  jaw_sigma_factor: float = JAW_SIGMA_FACTOR,
                  brow_sigma_factor: float = BROW_SIGMA_FACTOR,
                  nasion_sigma_factor: float = NASION_SIGMA_FACTOR,
                  expression_prior: ExpressionPrior | None = None) -> LandmarkFit:
    """Fit pose, shape and expression to 68 iBUG landmarks (see the module docstring).

    Args:
        model: a morphable model with the 68 iBUG landmarks.
        image_points: (68, 2) internal image coordinates (``read_pts`` gives them).
        camera: the camera of the photograph (``default_camera_for_image`` if unknown).
        n_shape: number of shape coefficients to fit (clamped to the model's; 0 = none).
        n_expression: number of expression weights to fit (``None`` = all, 0 = none).
        shape_prior_weight, expression_prior_weight: multipliers of the Gaussian priors
            (1 = the MAP estimate for landmark noise ``landmark_sigma_mm``).
        iterations: rounds of the pose / contour / shape alternation.
        contour: re-assign the jaw landmarks to the occluding contour (else down-weight
            them with yaw).
        fit_focal: also refine the focal length with the pose (weakly determined by
            landmarks; clamped to :data:`FOCAL_RANGE`).
        landmark_weights: optional (68,) non-negative weights (e.g. 0 for a landmark
            known to be wrong).
        landmark_sigma_mm: assumed landmark noise on the face, mm.
        jaw_sigma_factor, brow_sigma_factor, nasion_sigma_factor: the jaw-contour, eyebrow
            and nose-bridge-top landmarks' noise in units of ``landmark_sigma_mm`` (their
            weight is its inverse square; :func:`definition_weights`).
        expression_prior: the prior of blendshape weights (default
            :class:`~mitsuface.model.expressions.ExpressionPrior()`), times
            ``expression_prior_weight``.
    Returns:
        A :class:`LandmarkFit`.
    """
    if not model.has_ibug68:
        raise ValueError(f"model {model.metadata.get('name', '?')!r} has no 68 iBUG landmarks")
    x = validate_landmarks(image_points, camera)
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if not (shape_prior_weight >= 0 and expression_prior_weight >= 0 and landmark_sigma_mm > 0):
        raise ValueError("prior weights must be >= 0 and landmark_sigma_mm > 0")
    w_user = np.ones(N_LANDMARKS) if landmark_weights is None else np.asarray(landmark_weights, np.float64)
    if w_user.shape != (N_LANDMARKS,) or np.any(~np.isfinite(w_user)) or np.any(w_user < 0):
        raise ValueError("landmark_weights must be 68 finite numbers >= 0")
    w_user = w_user * definition_weights(jaw_sigma_factor, brow_sigma_factor, nasion_sigma_factor)
    face = _LinearFace.of(model, n_shape, n_expression)
    prior, lo, hi = _coefficient_prior(model, face.ns, face.ne, shape_prior_weight, expression_prior_weight,
                                       expression_prior or ExpressionPrior())
    band = _contour_band(model) if contour else None
    fitter = _Alternation(model, face, x, w_user, band, prior, lo, hi, landmark_sigma_mm, fit_focal)
    R, t, cam, coef, ids = fitter.run(camera, iterations)
    pose = _pose(R, t)
    res = np.linalg.norm(project_points(pose.transform(face.points(ids, coef)), cam) - x, axis=1)
    shape_c = np.zeros(model.shape.n_components, np.float32)
    shape_c[:face.ns] = coef[:face.ns]
    expr_c = np.zeros(model.n_expressions, np.float32)
    expr_c[:face.ne] = coef[face.ns:]
    coeffs = FaceCoefficients(shape_c, np.zeros(model.color.n_components, np.float32), expr_c)
    return LandmarkFit(pose=pose, coefficients=coeffs, camera=cam, residual_px=res,
                       rms_px=float(np.sqrt(np.mean(res**2))), landmark_vertices=ids.astype(np.int32))


@dataclass(frozen=True, eq=False)
class _LinearFace:
    """The model's vertices as a linear function of the fitted coefficients (shape then
    expression): ``mean + Bs c_s + Be c_e``, (n, 3) float64 mm."""

    mean: np.ndarray
    Bs: np.ndarray  # (n, 3, ns)
    Be: np.ndarray  # (n, 3, ne)

    @property
    def ns(self) -> int:
        return self.Bs.shape[2]

    @property
    def ne(self) -> int:
        return self.Be.shape[2]

    @staticmethod
    def of(model: MorphableModel, n_shape: int | None, n_expression: int | None) -> "_LinearFace":
        ns = model.shape.n_components if n_shape is None else max(0, min(int(n_shape), model.shape.n_components))
        ne = model.n_expressions if n_expression is None else max(0, min(int(n_expression), model.n_expressions))
        n = model.n_vertices
        Bs = model.shape.scaled_basis[:, :ns].astype(np.float64).reshape(n, 3, ns)
        Be = (model.expressions.scaled_basis[:, :ne].astype(np.float64).reshape(n, 3, ne)
              if ne else np.zeros((n, 3, 0)))
        return _LinearFace(model.shape.mean.astype(np.float64).reshape(n, 3), Bs, Be)

    def points(self, ids, coef) -> np.ndarray:
        return self.mean[ids] + self.Bs[ids] @ coef[:self.ns] + self.Be[ids] @ coef[self.ns:]

    def mesh(self, coef) -> np.ndarray:
        return self.mean + self.Bs @ coef[:self.ns] + self.Be @ coef[self.ns:]

    def basis_rows(self, ids) -> np.ndarray:
        return np.concatenate([self.Bs[ids], self.Be[ids]], axis=2)


def _coefficient_prior(model: MorphableModel, ns: int, ne: int, shape_weight: float, expression_weight: float,
                       ep: ExpressionPrior):
    """((Q, q), lo, hi): the Gaussian shape prior and the expression prior as the quadratic
    ``c'Qc + q'c``, and the coefficients' bounds (blendshape weights within the prior's)."""
    blend = isinstance(model.expressions, Blendshapes)
    Q = np.zeros((ns + ne, ns + ne))
    q = np.zeros(ns + ne)
    Q[:ns, :ns] = np.eye(ns) * float(shape_weight)
    if blend:
        Qe, qe = ep.quadratic(model.expressions.names[:ne])
        Q[ns:, ns:], q[ns:] = Qe * float(expression_weight), qe * float(expression_weight)
    else:
        Q[ns:, ns:] = np.eye(ne) * float(expression_weight)
    lo = np.concatenate([np.full(ns, -np.inf), np.full(ne, ep.bounds[0] if blend else -np.inf)])
    hi = np.concatenate([np.full(ns, np.inf), np.full(ne, ep.bounds[1] if blend else np.inf)])
    return (Q, q), lo, hi


@dataclass(eq=False)
class _Alternation:
    """The pose / contour / shape alternation of :func:`fit_landmarks`."""

    model: MorphableModel
    face: _LinearFace
    x: np.ndarray
    w_user: np.ndarray
    band: object
    prior: tuple
    lo: np.ndarray
    hi: np.ndarray
    sigma_mm: float
    fit_focal: bool

    def _weights(self, R, fixed_jaw: bool) -> np.ndarray:
        w = self.w_user.copy()
        if fixed_jaw:
            jaw = np.array(JAW_LANDMARKS)
            w[jaw[jaw != CHIN_LANDMARK]] *= math.cos(_angles_from_rotation(R)[0]) ** 2
        return w

    def _contour(self, coef, R, t, cam, ids0):
        return _contour_correspondences(self.model, self.band, self.face.mesh(coef), R, t, cam, cam.focal_px,
                                        self.x, ids0)

    def _pose_step(self, ids, coef, w, R, t, cam):
        R, t, f = _refine_pose(self.face.points(ids, coef), self.x, cam, w, R, t, fit_focal=self.fit_focal)
        return R, t, cam if f == cam.focal_px else Camera(cam.width_px, cam.height_px, f, cam.principal_point_px)

    def run(self, cam: Camera, iterations: int):
        """(R, t, camera, coefficients, landmark vertex ids) after ``iterations`` rounds."""
        face, contour = self.face, self.band is not None
        coef = np.zeros(face.ns + face.ne)
        ids0 = self.model.ibug68.astype(np.int64)
        ids = ids0.copy()
        # initial pose from the inner landmarks (the jaw ones are not fixed points)
        X = face.points(ids, coef)
        w_init = self.w_user.copy()
        w_init[np.array(JAW_LANDMARKS)] = 0.0
        if np.count_nonzero(w_init) < 4:
            w_init = self.w_user.copy()
        R, t = _affine_pose(X, self.x, cam, w_init)
        R, t, _ = _refine_pose(X, self.x, cam, w_init, R, t)
        for it in range(iterations):
            # the first round keeps the fixed jaw vertices (down-weighted with yaw), so that the
            # contour search starts from a face of about the right width and pose
            search = contour and it > 0
            if search:
                ids = self._contour(coef, R, t, cam, ids0)
            w = self._weights(R, not search)
            R, t, cam = self._pose_step(ids, coef, w, R, t, cam)
            if face.ns + face.ne == 0:
                continue
            R, t, f, coef = _joint_refine(self.x, w, face.mean[ids], face.basis_rows(ids), coef, R, t, cam,
                                          self.prior, self.lo, self.hi, self.sigma_mm, fit_focal=self.fit_focal)
            if f != cam.focal_px:
                cam = Camera(cam.width_px, cam.height_px, f, cam.principal_point_px)
        # final correspondences and pose
        if contour:
            ids = self._contour(coef, R, t, cam, ids0)
        R, t, cam = self._pose_step(ids, coef, self._weights(R, not contour), R, t, cam)
        return R, t, cam, coef, ids
