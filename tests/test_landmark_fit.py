"""Landmark-only fitting: pose, shape, expression, contour correspondence, input checks."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mitsuface.fit.landmark_fit import (BROW_LANDMARKS, BROW_SIGMA_FACTOR, DEFAULT_FOCAL_FACTOR, EXPRESSION_BOUNDS,
                                        JAW_LANDMARKS, JAW_SIGMA_FACTOR, NASION_LANDMARK, NASION_SIGMA_FACTOR,
                                        LandmarkFit, default_camera_for_image, definition_weights, estimate_pose,
                                        fit_landmarks, model_landmarks, validate_landmarks)
from mitsuface.model import IBUG68_NAMES, Blendshapes, MorphableModel, PcaModel
from mitsuface.model.expressions import ExpressionPrior
from mitsuface.params import Camera, Pose, project_points

CAM = Camera(640, 480, DEFAULT_FOCAL_FACTOR * 640)


def _angles_deg(pose: Pose) -> np.ndarray:
    return np.degrees([pose.azimuth_rad, pose.elevation_rad, pose.roll_rad])


def _image_points(model, coeffs, pose, camera, rng, noise_px=2.0):
    x = project_points(pose.transform(model_landmarks(model, coeffs)), camera)
    return x + rng.normal(0.0, noise_px, x.shape)


def _rms_mm(a, b) -> float:
    return float(np.sqrt(np.mean(np.sum((np.asarray(a, float) - b) ** 2, axis=1))))


# ------------------------------------------------------- an ellipsoid "head"
def make_ellipsoid_face(seed: int = 0, k_shape: int = 5) -> tuple[MorphableModel, dict]:
    """A half-ellipsoid head (150 mm wide, 200 mm tall, 120 mm deep) on a lat-long grid,
    with the jaw landmarks on a U-shaped line of grid vertices (so that they become
    hidden behind the cheek when the head turns, as on a real face) and the inner
    landmarks on the front.  Returns the model and grid info."""
    rng = np.random.default_rng(seed)
    thetas = np.radians(np.arange(-100, 101, 4.0))   # longitude, 0 = front
    phis = np.radians(np.arange(-72, 73, 4.0))       # latitude
    T, Ph = np.meshgrid(thetas, phis)                # rows: latitude
    a, b, c = 75.0, 100.0, 60.0
    V = np.stack([a * np.sin(T) * np.cos(Ph), b * np.sin(Ph), c * np.cos(T) * np.cos(Ph)], -1)
    ny, nx = T.shape
    V = V.reshape(-1, 3)
    tris = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            q = j * nx + i
            tris += [[q, q + 1, q + nx + 1], [q, q + nx + 1, q + nx]]
    tris = np.array(tris, np.int32)
    # orient counter-clockwise seen from outside
    n = np.cross(V[tris[:, 1]] - V[tris[:, 0]], V[tris[:, 2]] - V[tris[:, 0]])
    if np.mean(np.einsum("ij,ij->i", n, V[tris].mean(1))) < 0:
        tris = tris[:, ::-1].copy()

    def vid(theta_deg, phi_deg):
        i = int(np.argmin(np.abs(np.degrees(thetas) - theta_deg)))
        j = int(np.argmin(np.abs(np.degrees(phis) - phi_deg)))
        return j * nx + i

    s = np.abs(np.arange(17) - 8) / 8.0                 # 1 at the ears, 0 at the chin
    jaw_theta = np.sign(np.arange(17) - 8) * 84 * np.cos(np.pi / 2 * (1 - s) ** 2)
    jaw_phi = 20 - 80 * (1 - s)                          # 20 deg at the ears, -60 at the chin
    jaw = [vid(t, p) for t, p in zip(jaw_theta, jaw_phi)]
    # the face: inside the jaw line (below it the head would continue into the neck)
    jt, jp = np.degrees(T.reshape(-1)[jaw]), np.degrees(Ph.reshape(-1)[jaw])
    face = (np.abs(np.degrees(T)) <= jt.max()) & (np.degrees(Ph) >= np.interp(np.degrees(T), jt, jp) - 1e-6)
    inner = []
    grid_t = np.linspace(-40, 40, 9)
    grid_p = np.linspace(-44, 36, 6)
    cand = [(t, p) for p in grid_p for t in grid_t]
    rng.shuffle(cand)
    for t, p in cand:
        v = vid(t, p)
        if v not in inner and v not in jaw:
            inner.append(v)
        if len(inner) == 51:
            break
    lm = np.array(jaw + inner, np.int32)

    # smooth shape modes (low-order polynomials in the model coordinates), orthonormalised
    X, Y, Z = V[:, 0] / a, V[:, 1] / b, V[:, 2] / c
    fields = [np.stack([X, 0 * X, 0 * X], 1), np.stack([0 * X, Y, 0 * X], 1),
              np.stack([0 * X, 0 * X, Z], 1), np.stack([X * Y, X * X, 0 * X], 1),
              np.stack([0 * X, Y * Y, X * X], 1), np.stack([Y, X * Z, Y * Z], 1)][:k_shape]
    B, _ = np.linalg.qr(np.stack([f.reshape(-1) for f in fields], 1))
    std = np.linspace(6.0, 3.0, k_shape) * math.sqrt(V.shape[0])   # ~6..3 mm per vertex
    shape = PcaModel(V.reshape(-1), B.astype(np.float32), std.astype(np.float32))
    color = PcaModel(np.full(V.size, 0.5, np.float32), np.zeros((V.size, 1), np.float32),
                     np.zeros(1, np.float32))
    mouth = np.zeros_like(V)
    mouth[:, 1] = -8.0 * np.exp(-((V[:, 0] / 25) ** 2 + ((V[:, 1] + 45) / 15) ** 2))
    expr = Blendshapes(("jawOpen",), mouth.reshape(-1, 1))
    model = MorphableModel(shape=shape, color=color, triangles=tris, expressions=expr,
                           landmark_names=IBUG68_NAMES, landmark_vertices=lm,
                           metadata={"name": "test-ellipsoid", "units": "mm"})
    return model, {"nx": nx, "ny": ny, "face": face.reshape(-1)}


@pytest.fixture(scope="module")
def ellipsoid():
    return make_ellipsoid_face()


def _silhouette_jaw(model, grid, coeffs, pose, camera, x):
    """Image landmarks as an annotator would place them: jaw points on the side turned away
    from the camera moved onto the outline of the face (the extremal projection of the
    face's surface in the landmark's latitude row)."""
    V = model.vertices(coeffs).astype(np.float64)
    uv = project_points(pose.transform(V), camera)
    nx = grid["nx"]
    ids = model.ibug68
    away = -1 if pose.azimuth_rad > 0 else 1    # image direction of the turned-away side
    x = x.copy()
    for j in range(17):
        if j == 8:
            continue
        row = ids[j] // nx
        side = np.sign(model.shape.mean.reshape(-1, 3)[ids[j], 0])
        r = np.arange(row * nx, (row + 1) * nx)
        r = r[(np.sign(model.shape.mean.reshape(-1, 3)[r, 0]) == side) & grid["face"][r]]
        u_dir = -1 if side < 0 else 1          # x < 0 (subject's right) is image left
        if u_dir != -away:
            continue
        k = r[np.argmax(u_dir * uv[r, 0])]
        x[j] = uv[k]
    return x


# ------------------------------------------------------------------ tests
def test_default_camera_is_a_50mm_lens_on_full_frame():
    cam = default_camera_for_image(1200, 800)
    assert cam.focal_px == pytest.approx(1.4 * 1200)
    assert cam.principal_point == (600.0, 400.0)
    assert 36 < cam.x_fov_deg < 42
    assert default_camera_for_image(800, 1200).focal_px == pytest.approx(1.4 * 1200)


def test_model_landmarks_are_the_ibug_vertices(tiny_model):
    rng = np.random.default_rng(0)
    c = tiny_model.mean_coefficients().replace(
        shape=rng.standard_normal(tiny_model.shape.n_components).astype(np.float32),
        expression=np.array([0.3, 0.0, 0.5], np.float32))
    L = model_landmarks(tiny_model, c)
    assert L.shape == (68, 3)
    np.testing.assert_allclose(L, tiny_model.vertices(c)[tiny_model.ibug68], atol=1e-3)


@pytest.mark.parametrize("yaw_deg", [-60, -45, -20, 0, 30, 45, 60])
def test_estimate_pose_recovers_pose_with_2px_noise(tiny_model, yaw_deg):
    rng = np.random.default_rng(yaw_deg + 100)
    true = Pose(math.radians(yaw_deg), math.radians(8), math.radians(-6), (25.0, -15.0, -900.0))
    X = model_landmarks(tiny_model)
    x = _image_points(tiny_model, tiny_model.mean_coefficients(), true, CAM, rng)
    pose = estimate_pose(X, x, CAM)
    assert np.max(np.abs(_angles_deg(pose) - _angles_deg(true))) < 2.0
    t, t0 = np.array(pose.translation_mm), np.array(true.translation_mm)
    assert np.linalg.norm(t - t0) < 0.03 * np.linalg.norm(t0)


def test_estimate_pose_weights_ignore_outliers(tiny_model):
    rng = np.random.default_rng(1)
    true = Pose(math.radians(30), 0.0, 0.0, (0.0, 0.0, -800.0))
    X = model_landmarks(tiny_model)
    x = _image_points(tiny_model, tiny_model.mean_coefficients(), true, CAM, rng, 0.5)
    x[:5] += 80.0                                  # five wildly wrong points ...
    w = np.ones(68)
    w[:5] = 0.0                                    # ... given zero weight
    pose = estimate_pose(X, x, CAM, weights=w)
    assert np.max(np.abs(_angles_deg(pose) - _angles_deg(true))) < 0.5


@pytest.mark.parametrize("yaw_deg", [-45, -15, 25, 45])
def test_fit_landmarks_recovers_pose_and_shape(tiny_model, yaw_deg):
    rng = np.random.default_rng(yaw_deg + 107)
    m = tiny_model
    true_c = m.mean_coefficients().replace(
        shape=rng.standard_normal(m.shape.n_components).astype(np.float32),
        expression=np.array([0.4, 0.0, 0.2], np.float32))
    true = Pose(math.radians(yaw_deg), math.radians(-5), math.radians(4), (-20.0, 10.0, -850.0))
    x = _image_points(m, true_c, true, CAM, rng)
    # the truth has a 0.4 expression: fit with a prior that admits it (the default prior,
    # tuned on real photos, keeps faces near neutral) and the 2 px noise of the points
    fit = fit_landmarks(m, x, CAM, contour=False, landmark_sigma_mm=2.5, jaw_sigma_factor=1.0,
                        expression_prior=ExpressionPrior(std=0.5, symmetry=0.0, sparsity=0.0))
    assert isinstance(fit, LandmarkFit)
    assert np.max(np.abs(_angles_deg(fit.pose) - _angles_deg(true))) < 2.0
    t, t0 = np.array(fit.pose.translation_mm), np.array(true.translation_mm)
    assert np.linalg.norm(t - t0) < 0.03 * np.linalg.norm(t0)
    # the fitted face is closer to the true one than the mean face is
    V_true = m.vertices(true_c)
    assert _rms_mm(m.vertices(fit.coefficients), V_true) < 0.6 * _rms_mm(m.vertices(m.mean_coefficients()), V_true)
    # residuals: about the noise (2 px per axis -> 2.8 px rms distance), and consistent
    assert fit.residual_px.shape == (68,)
    assert 1.0 < fit.rms_px < 3.5
    assert fit.rms_px == pytest.approx(float(np.sqrt(np.mean(fit.residual_px ** 2))))
    e = fit.coefficients.expression
    assert np.all(e >= EXPRESSION_BOUNDS[0]) and np.all(e <= EXPRESSION_BOUNDS[1])
    assert fit.coefficients.color.shape == (m.color.n_components,)


def test_fit_without_noise_is_near_exact(tiny_model):
    m = tiny_model
    rng = np.random.default_rng(3)
    true_c = m.mean_coefficients().replace(shape=rng.standard_normal(6).astype(np.float32))
    true = Pose(math.radians(20), math.radians(5), 0.0, (0.0, 0.0, -900.0))
    x = _image_points(m, true_c, true, CAM, rng, noise_px=0.0)
    fit = fit_landmarks(m, x, CAM, contour=False, n_expression=0, shape_prior_weight=1e-4,
                        iterations=15)
    assert fit.rms_px < 0.05
    np.testing.assert_allclose(fit.coefficients.shape, true_c.shape, atol=0.05)


def test_expression_weights_are_bounded(tiny_model):
    """A strong negative expression cannot be explained by negative blendshape weights."""
    m = tiny_model
    true_c = m.mean_coefficients().replace(expression=np.array([-1.0, 0.0, 0.0], np.float32))
    x = project_points(Pose().transform(model_landmarks(m, true_c)), CAM)
    fit = fit_landmarks(m, x, CAM, contour=False, n_shape=0, expression_prior_weight=1e-3)
    assert np.all(fit.coefficients.expression >= 0.0)
    assert np.all(fit.coefficients.expression <= 1.0)


def test_number_of_fitted_coefficients(tiny_model):
    rng = np.random.default_rng(4)
    x = _image_points(tiny_model, tiny_model.mean_coefficients(), Pose(), CAM, rng)
    fit = fit_landmarks(tiny_model, x, CAM, n_shape=2, n_expression=0, iterations=2)
    assert np.all(fit.coefficients.shape[2:] == 0) and np.any(fit.coefficients.shape[:2] != 0)
    assert np.all(fit.coefficients.expression == 0)


def test_focal_refinement_only_when_asked(tiny_model):
    m = tiny_model
    rng = np.random.default_rng(5)
    true_cam = Camera(640, 480, 600.0)              # a wide-angle close-up
    true = Pose(math.radians(35), math.radians(-10), 0.0, (0.0, 0.0, -380.0))
    x = _image_points(m, m.mean_coefficients(), true, true_cam, rng, noise_px=0.5)
    guess = default_camera_for_image(640, 480)      # 896 px
    fixed = fit_landmarks(m, x, guess, n_shape=0, n_expression=0, contour=False)
    assert fixed.camera.focal_px == guess.focal_px
    refined = fit_landmarks(m, x, guess, n_shape=0, n_expression=0, contour=False, fit_focal=True)
    assert refined.camera.focal_px == pytest.approx(600.0, rel=0.1)
    assert refined.rms_px < fixed.rms_px
    assert refined.pose.translation_mm[2] == pytest.approx(-380.0, rel=0.1)


@pytest.mark.parametrize("yaw_deg", [-50, 40])
def test_contour_correspondence_follows_the_occluding_outline(ellipsoid, yaw_deg):
    """With the jaw landmarks on the silhouette (as annotators place them), contour search
    recovers the yaw; fixed jaw vertices would pull the pose off."""
    model, grid = ellipsoid
    rng = np.random.default_rng(11)
    cam = Camera(800, 800, 1120.0)
    true_c = model.mean_coefficients().replace(shape=np.array([1.0, -0.8, 0.5, 0.6, -0.5], np.float32))
    true = Pose(math.radians(yaw_deg), math.radians(4), math.radians(2), (5.0, -10.0, -700.0))
    x0 = project_points(true.transform(model_landmarks(model, true_c)), cam)
    x = _silhouette_jaw(model, grid, true_c, true, cam, x0)
    moved = np.linalg.norm(x - x0, axis=1)
    assert moved[:17].max() > 10.0                   # the outline is far from the fixed vertices
    x = x + rng.normal(0.0, 1.0, x.shape)
    # a weak shape prior: the comparison is about correspondence, not about prior bias
    # the jaw landmarks at full weight: what is tested is where their correspondences go
    with_c = fit_landmarks(model, x, cam, contour=True, shape_prior_weight=0.1, jaw_sigma_factor=1.0)
    without = fit_landmarks(model, x, cam, contour=False, shape_prior_weight=0.1, jaw_sigma_factor=1.0)
    err_with = abs(math.degrees(with_c.pose.azimuth_rad) - yaw_deg)
    err_without = abs(math.degrees(without.pose.azimuth_rad) - yaw_deg)
    V_true = model.vertices(true_c)
    shape_with = _rms_mm(model.vertices(with_c.coefficients), V_true)
    shape_without = _rms_mm(model.vertices(without.coefficients), V_true)
    print(f"yaw error {err_with:.2f} / {err_without:.2f} deg, shape {shape_with:.2f} / "
          f"{shape_without:.2f} mm, jaw residual {with_c.residual_px[:17].mean():.2f} / "
          f"{without.residual_px[:17].mean():.2f} px (contour / fixed jaw vertices)")
    assert err_with < 2.0
    assert err_with < 0.5 * err_without
    assert shape_with < 0.5 * shape_without
    assert with_c.residual_px[:17].mean() < 0.5 * without.residual_px[:17].mean()
    # the far-side jaw landmarks were re-assigned to other vertices, the chin was not
    far = slice(9, 17) if yaw_deg > 0 else slice(0, 8)
    assert np.count_nonzero(with_c.landmark_vertices[far] != model.ibug68[far]) >= 5
    assert with_c.landmark_vertices[8] == model.ibug68[8]
    np.testing.assert_array_equal(with_c.landmark_vertices[17:], model.ibug68[17:])
    np.testing.assert_array_equal(without.landmark_vertices, model.ibug68)


def test_contour_keeps_fixed_vertices_when_they_fit(ellipsoid):
    """A frontal face whose jaw landmarks are exactly its jaw vertices keeps them."""
    model, _ = ellipsoid
    cam = Camera(800, 800, 1120.0)
    x = project_points(Pose(0.0, 0.0, 0.0, (0.0, 0.0, -700.0)).transform(model_landmarks(model)), cam)
    fit = fit_landmarks(model, x, cam, contour=True, n_shape=0, n_expression=0, iterations=2)
    np.testing.assert_array_equal(fit.landmark_vertices, model.ibug68)
    assert fit.rms_px < 0.05


def test_default_model_fit_if_present():
    """On the shipped model: a random face at 45 degrees, jaw on the silhouette."""
    from mitsuface import data

    if not data.default_model_path().exists():
        pytest.skip("default model not built (scripts/build_default_model.py)")
    m = data.load_default_model()
    rng = np.random.default_rng(2)
    cam = Camera(800, 800, 1120.0)
    k = min(20, m.shape.n_components)
    shape = np.zeros(m.shape.n_components, np.float32)
    shape[:k] = rng.standard_normal(k)
    true_c = m.mean_coefficients().replace(shape=shape)
    true = Pose(math.radians(45), math.radians(5), math.radians(3), (10.0, -20.0, -700.0))
    x = project_points(true.transform(model_landmarks(m, true_c)), cam) + rng.normal(0, 1.5, (68, 2))
    fit = fit_landmarks(m, x, cam)
    assert np.max(np.abs(_angles_deg(fit.pose) - _angles_deg(true))) < 3.0
    V_true = m.vertices(true_c)
    assert _rms_mm(m.vertices(fit.coefficients.replace(expression=np.zeros_like(fit.coefficients.expression))),
                   V_true) < _rms_mm(m.vertices(m.mean_coefficients()), V_true)


# ------------------------------------------------------------ input checks
@pytest.mark.parametrize("points, message", [
    (np.zeros((67, 2)), r"shape \(68, 2\)"),
    (np.zeros((68, 3)), r"shape \(68, 2\)"),
    (np.full((68, 2), np.nan), "NaN"),
    (np.full((68, 2), 100.0), "all points"),
    (np.stack([np.linspace(10, 200, 68), np.linspace(30, 150, 68)], 1), "one line"),
    (np.full((68, 2), 100.0) + np.arange(136).reshape(68, 2) + [5000.0, 0.0], "outside"),
    ("not numbers", "array of numbers"),
])
def test_invalid_landmarks_are_rejected(tiny_model, points, message):
    with pytest.raises(ValueError, match=message):
        fit_landmarks(tiny_model, points, CAM)


def test_validate_landmarks_accepts_points_near_the_border():
    rng = np.random.default_rng(0)
    p = rng.uniform(-50, 700, (68, 2))             # some outside the 640x480 image: fine
    np.testing.assert_array_equal(validate_landmarks(p, CAM), p)


def test_estimate_pose_input_errors():
    X = np.random.default_rng(0).normal(size=(10, 3)) * 50
    with pytest.raises(ValueError, match="must be"):
        estimate_pose(X, np.zeros((9, 2)), CAM)
    with pytest.raises(ValueError, match="at least 4"):
        estimate_pose(X, np.zeros((10, 2)), CAM, weights=[1, 1, 1] + [0] * 7)
    with pytest.raises(ValueError, match="weights"):
        estimate_pose(X, np.zeros((10, 2)), CAM, weights=[-1] * 10)


def test_model_without_ibug_landmarks_is_refused(tiny_model):
    import dataclasses

    bare = dataclasses.replace(tiny_model, landmark_names=(), landmark_vertices=np.zeros(0, np.int32))
    with pytest.raises(ValueError, match="68 iBUG"):
        fit_landmarks(bare, np.zeros((68, 2)), CAM)


def test_definition_weights():
    w = definition_weights()
    assert w.shape == (68,)
    assert np.allclose(w[list(JAW_LANDMARKS)], 1 / JAW_SIGMA_FACTOR ** 2)
    assert np.allclose(w[list(BROW_LANDMARKS)], 1 / BROW_SIGMA_FACTOR ** 2)
    assert w[NASION_LANDMARK] == pytest.approx(1 / NASION_SIGMA_FACTOR ** 2)
    assert np.all(w[36:68] == 1.0) and np.all(w[28:36] == 1.0)
    assert np.all(definition_weights(1.0, 1.0, 1.0) == 1.0)
    assert definition_weights(np.float32(4.0), 2, np.int64(3))[0] == pytest.approx(1 / 16)
    # the photometric stages' landmark term weighs the landmarks as the landmark fit does
    from mitsuface.fit.schedule import EnergyWeights

    assert np.allclose(EnergyWeights().landmark_weights(), w)
    with pytest.raises(ValueError, match="brow_sigma_factor"):
        definition_weights(brow_sigma_factor=0.0)


def test_high_eyebrows_do_not_tilt_the_head():
    """A person whose eyebrow hair sits 6 mm above the model's brow vertices: at full
    weight the brow landmarks pitch the fitted head; at their default (definition) weight
    the pitch error is at most half as large."""
    from mitsuface.data import load_default_model

    m = load_default_model()
    c = m.mean_coefficients()
    X = model_landmarks(m, c).copy()
    X[list(BROW_LANDMARKS), 1] += 6.0
    true = Pose(math.radians(10), 0.0, 0.0, (0.0, 0.0, -650.0))
    x = project_points(true.transform(X), CAM)
    pitch = {}
    for label, factor in (("full", 1.0), ("default", BROW_SIGMA_FACTOR)):
        fit = fit_landmarks(m, x, CAM, brow_sigma_factor=factor)
        pitch[label] = abs(math.degrees(fit.pose.elevation_rad))
    assert pitch["full"] > 1.0
    assert pitch["default"] < 0.5 * pitch["full"]
