"""Levels of detail: the decimated model keeps the coefficients, the landmarks and the look."""
from __future__ import annotations

import numpy as np
import pytest

from mitsuface.model import FaceCoefficients
from mitsuface.model.decimate import cluster_vertices, decimated


@pytest.fixture(scope="module")
def default_model():
    from mitsuface.data import load_default_model

    return load_default_model()


def test_cluster_vertices_keeps_the_requested_vertices_and_orientation(default_model):
    m = default_model
    P = m.shape.mean.reshape(-1, 3)
    ids, T = cluster_vertices(P, m.triangles, 1500, keep=m.landmark_vertices)
    assert 1200 < len(ids) < 1900
    assert set(m.landmark_vertices) <= set(ids.tolist())
    assert T.min() >= 0 and T.max() < len(ids)
    assert len(np.unique(np.sort(T, axis=1), axis=0)) == len(T)
    # the kept triangles face the way the surface does: area-weighted normals agree
    def normal_sum(V, F):
        return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]).sum(axis=0)
    a, b = normal_sum(P, m.triangles), normal_sum(P[ids], T)
    assert np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)) > 0.99


def test_decimated_model_has_the_same_coefficients_and_landmarks(default_model):
    m = default_model
    d = decimated(m, 2000)
    assert d.n_vertices < 0.3 * m.n_vertices and d.id.startswith(m.id)
    assert d.shape.n_components == m.shape.n_components and d.n_expressions == m.n_expressions
    rng = np.random.default_rng(0)
    c = FaceCoefficients(rng.normal(size=m.shape.n_components).astype(np.float32),
                         rng.normal(size=m.color.n_components).astype(np.float32),
                         rng.uniform(0, 0.5, m.n_expressions).astype(np.float32))
    np.testing.assert_allclose(d.vertices(c)[d.ibug68], m.vertices(c)[m.ibug68], atol=1e-3)
    # every kept vertex is a vertex of the full model, moved by the same coefficients
    full, dv = m.vertices(c), d.vertices(c)
    assert np.all(np.min(np.linalg.norm(dv[::10, None] - full[None], axis=2), axis=1) < 1e-3)


def test_decimated_mesh_renders_like_the_full_one_at_low_resolution(default_model, variant):
    from mitsuface.params import Camera, Illumination, Pose, RenderParameters
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    m = default_model
    cam = Camera(64, 64, 280.0)
    p = RenderParameters(camera=cam, pose=Pose(0.35, 0.1, 0.0, (0.0, 20.0, -1000.0)),
                         illumination=Illumination((0.3,) * 3, (2.5,) * 3, 0.6, 0.3))
    a, ma = FaceRenderer(m, cam, RenderSettings(spp=32)).render_numpy(p, seed=1)
    b, mb = FaceRenderer(decimated(m, 2048), cam, RenderSettings(spp=32)).render_numpy(p, seed=1)
    srgb = lambda x: np.clip(x, 0, 1) ** (1 / 2.2)
    diff = np.abs(srgb(a) - srgb(b))
    # measured 0.0075 (mean of the image 0.26); a fold or a hole at the lips is 0.013+
    assert diff.mean() < 0.011, diff.mean()
    assert np.abs(ma - mb).mean() < 0.01
    assert np.percentile(diff.max(axis=2), 99) < 0.2
