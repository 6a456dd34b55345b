"""The shape's posterior (mitsuface.fit.uncertainty): the landmark posterior, the image's move
gated by it, per-vertex standard deviations, and the schedule's shape_gate in a real fit."""
import numpy as np
import pytest

from mitsuface.fit.landmark_fit import default_camera_for_image
from mitsuface.fit.uncertainty import (IMAGE_SHAPE_VARIANCE, combined_covariance, gate_shape, shape_covariance,
                                       vertex_std_mm)
from mitsuface.params import Illumination, Pose, RenderParameters


def _params(model, yaw=0.2, distance=450.0, size=256):
    return RenderParameters(model.mean_coefficients(), Pose(yaw, 0.0, 0.0, (0.0, 0.0, -distance)),
                            default_camera_for_image(size, size), Illumination(), model_id=model.id)


def test_landmarks_shrink_the_prior_and_two_photos_more_than_one(tiny_model):
    m = tiny_model
    k = m.shape.n_components
    one = shape_covariance(m, _params(m))
    two = shape_covariance(m, [_params(m, 0.3), _params(m, -0.3)])
    ev1, ev2 = np.linalg.eigvalsh(one), np.linalg.eigvalsh(two)
    assert one.shape == (k, k) and np.allclose(one, one.T)
    assert ev1.max() <= 1.0 + 1e-9 and ev1.min() < 0.9  # never above the prior; something learned
    assert ev2.max() <= 1.0 + 1e-9
    assert np.trace(two) < np.trace(one)
    # a face twice as far away: its landmarks' pixels say less about the shape
    far = shape_covariance(m, _params(m, distance=900.0))
    assert np.trace(far) > np.trace(one)


def test_vertex_std_is_the_prior_without_landmarks_and_in_mm(tiny_model):
    from mitsuface.model.geometry import vertex_normals

    m = tiny_model
    k = m.shape.n_components
    p = _params(m)
    prior = vertex_std_mm(m, p, np.eye(k))
    V = m.vertices(p.coefficients)
    N = vertex_normals(V, m.triangles)
    B = m.shape.scaled_basis.reshape(-1, 3, k)
    expected = np.sqrt(np.sum(np.einsum("vi,vik->vk", N, B) ** 2, axis=1))
    np.testing.assert_allclose(prior, expected, rtol=1e-6)
    post = vertex_std_mm(m, p, shape_covariance(m, p))
    assert np.all(post <= prior + 1e-9) and np.median(post) < np.median(prior)
    floor = vertex_std_mm(m, p, np.zeros((k, k)), model_floor_mm=0.7)
    np.testing.assert_allclose(floor, 0.7, rtol=1e-5)


def test_gate_keeps_the_landmarks_where_they_pin_the_shape_down():
    start = np.array([0.5, -0.2, 0.0])
    shape = np.array([1.5, 0.8, 1.0, 2.0])  # one coefficient past the covariance: kept
    S = np.diag([1e-6, 1.0, 3.0])
    g = 1.0
    out = gate_shape(start, shape, S, g)
    np.testing.assert_allclose(out, [0.5, -0.2 + 1.0 * 0.5, 1.0 * 0.75, 2.0], atol=1e-5)
    # isotropic: a scalar shrink s / (s + g); segments gated row by row; a short start padded
    iso = gate_shape(start[:2], np.stack([shape, 2 * shape]), 0.5 * np.eye(3), g)
    a0 = np.array([0.5, -0.2, 0.0])
    np.testing.assert_allclose(iso[:, :3], a0 + (np.stack([shape, 2 * shape])[:, :3] - a0) / 3, atol=1e-6)
    # a rotated covariance: the same as in its eigenbasis
    Q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))
    Sr = Q @ S @ Q.T
    got = gate_shape(Q @ start, Q @ shape[:3], Sr, g)
    np.testing.assert_allclose(Q.T @ got, out[:3], atol=1e-5)
    with pytest.raises(ValueError, match="image_variance"):
        gate_shape(start, shape, S, 0.0)


def test_combined_covariance_adds_the_informations():
    S = np.array([[2.0, 0.3], [0.3, 0.5]])
    C = combined_covariance(S, 0.8)
    np.testing.assert_allclose(np.linalg.inv(C), np.linalg.inv(S) + np.eye(2) / 0.8)


def test_schedule_carries_the_gate(tmp_path):
    from test_schedule import _to_toml

    from mitsuface.fit.schedule import Stage, default_schedule, load_schedule

    s = default_schedule(128)
    gated = [st for st in s.stages if st.shape_gate is not None]
    assert [st.name for st in gated] == ["align"] and gated[0].shape_gate == IMAGE_SHAPE_VARIANCE
    # after the gate nothing moves the shape or the expression: the pose follows the gated shape
    after = s.stages[[st.name for st in s.stages].index("align"):]
    assert all("shape" not in st.free and "expression" not in st.free for st in after)
    assert {"rotation", "translation"} <= set(gated[0].free)
    path = tmp_path / "s.toml"
    path.write_text(_to_toml(s.to_dict()))
    assert load_schedule(path) == s
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(ValueError, match="shape_gate"):
            Stage("x", 1, 32, shape_gate=bad)
    edited = s.with_overrides(["align.shape_gate=none"])
    assert all(st.shape_gate is None for st in edited.stages)


def test_a_fit_gates_its_shape_at_the_stage_start(variant, tiny_model):
    """A stage with shape_gate starts from the gated shape: with the shape fixed in it, the
    fit ends on exactly the gate of the previous stage's shape."""
    from mitsuface.fit.loop import FitTarget, fit, gated_shape_state
    from mitsuface.fit.schedule import Schedule, Stage
    from mitsuface.params import project_points
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    m = tiny_model
    truth = _params(m, size=48).replace(coefficients=m.mean_coefficients().replace(
        shape=np.linspace(-1.5, 1.5, m.shape.n_components).astype(np.float32)))
    rgb, alpha = FaceRenderer(m, truth.camera, RenderSettings(renderer="phong", spp=4)).render_numpy(truth)
    lm = project_points(truth.pose.transform(m.vertices(truth.coefficients)[m.ibug68]), truth.camera)
    start = truth.replace(coefficients=m.mean_coefficients())
    target = FitTarget(rgb.astype(np.float32), lm, truth.camera)
    sched = Schedule((Stage("shape", 8, 48, spp=1, free=("shape", "color", "ambient", "directed")),
                      Stage("colour", 3, 48, spp=1, free=("color",), shape_gate=0.5)))
    ends = []
    res = fit(m, [target], [start], sched, renderer="phong", on_stage_end=ends.append)
    before = ends[0].params[0].coefficients.shape
    expected = gated_shape_state(m, [target], [start], ends[0].params, 0.5)[0].coefficients.shape
    np.testing.assert_allclose(res.params[0].coefficients.shape, expected, atol=1e-6)
    assert np.abs(before).max() > 0.05  # the first stage moved it ...
    assert not np.allclose(expected, before, atol=1e-4)  # ... and the gate drew it back
    cov = shape_covariance(m, start)
    np.testing.assert_allclose(expected, gate_shape(start.coefficients.shape, before, cov, 0.5), atol=1e-6)
