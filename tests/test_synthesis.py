"""Synthesis functions (random faces, morphs, caricatures, attributes) and the numpy preview,
on the tiny seeded model."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mitsuface.model import FaceCoefficients, attribute_from_labels
from mitsuface.model.preview import contact_sheet, rasterize, render_preview
from mitsuface.model.synthesis import (anti_face, apply_attribute, at_distance, average_face, caricature, fit_length,
                                       morph, random_face)


def test_random_face_is_seeded_full_length_and_distinct(tiny_model):
    m = tiny_model
    a = random_face(m, np.random.default_rng(1))
    b = random_face(m, np.random.default_rng(1))
    c = random_face(m, np.random.default_rng(2))
    assert a.shape.shape == (m.shape.n_components,) and a.color.shape == (m.color.n_components,)
    assert a.expression.shape == (m.n_expressions,) and not np.any(a.expression)
    np.testing.assert_array_equal(a.shape, b.shape)
    assert np.abs(m.vertices(a) - m.vertices(c)).max() > 1.0
    # truncation: only the leading components are drawn
    t = random_face(m, np.random.default_rng(3), n_shape=2, n_color=1)
    assert np.all(t.shape[2:] == 0) and np.all(t.shape[:2] != 0)
    assert np.all(t.color[1:] == 0) and t.color[0] != 0
    # scale 0 is the average face
    np.testing.assert_allclose(m.vertices(random_face(m, np.random.default_rng(4), scale=0.0)),
                               m.shape.mean.reshape(-1, 3))
    with pytest.raises(ValueError):
        random_face(m, np.random.default_rng(0), scale=-1)


def test_random_face_scale_matches_prior(tiny_model):
    m = tiny_model
    rng = np.random.default_rng(5)
    S = np.array([random_face(m, rng, scale=2.0).shape for _ in range(2000)])
    np.testing.assert_allclose(S.std(axis=0), 2.0, rtol=0.08)


def test_random_expressions_are_sparse_blendshape_weights(tiny_model):
    m = tiny_model
    rng = np.random.default_rng(6)
    E = np.array([random_face(m, rng, expression_scale=1.0).expression for _ in range(500)])
    assert E.min() >= 0 and E.max() <= 1
    active = (E > 0).mean()
    assert 0.1 < active < 0.3  # each weight active with probability 0.2


def test_at_distance_sets_mahalanobis_and_keeps_direction(tiny_model):
    m = tiny_model
    c = random_face(m, np.random.default_rng(7))
    for r in (0.5, 3.0, 10.0):
        d = at_distance(c, r)
        assert m.mahalanobis(d) == pytest.approx(r, rel=1e-5)
        cos = np.dot(np.concatenate([d.shape, d.color]), np.concatenate([c.shape, c.color]))
        assert cos > 0
    np.testing.assert_allclose(at_distance(c, 0.0).shape, 0.0)
    with pytest.raises(ValueError):
        at_distance(average_face(m), 1.0)
    with pytest.raises(ValueError):
        at_distance(c, -1.0)


def test_average_face_is_the_mean(tiny_model):
    m = tiny_model
    a = average_face(m)
    np.testing.assert_allclose(m.vertices(a), m.shape.mean.reshape(-1, 3))
    np.testing.assert_allclose(m.color_vector(a), m.color.mean)


def test_morph_endpoints_midpoint_and_extrapolation(tiny_model):
    m = tiny_model
    a = random_face(m, np.random.default_rng(8), expression_scale=1.0)
    b = random_face(m, np.random.default_rng(9))
    np.testing.assert_allclose(m.vertices(morph(a, b, 0.0)), m.vertices(a), atol=1e-4)
    np.testing.assert_allclose(m.vertices(morph(a, b, 1.0)), m.vertices(b), atol=1e-4)
    # the model is linear: the morph's mesh is the blend of the meshes (paper eq. 1)
    np.testing.assert_allclose(m.vertices(morph(a, b, 0.5)), 0.5 * (m.vertices(a) + m.vertices(b)), atol=1e-3)
    np.testing.assert_allclose(m.vertices(morph(a, b, 2.0)), 2 * m.vertices(b) - m.vertices(a), atol=1e-3)
    # different lengths are zero-padded
    short = FaceCoefficients(b.shape[:2])
    mid = morph(a, short, 0.5)
    assert mid.shape.shape == a.shape.shape
    np.testing.assert_allclose(mid.shape[2:], 0.5 * a.shape[2:])


def test_morph_global_with_segmented(tiny_model):
    m = tiny_model
    a = random_face(m, np.random.default_rng(10))
    b = m.per_segment(random_face(m, np.random.default_rng(11)))
    mid = morph(a, b, 0.25)
    assert mid.shape.shape == b.shape.shape
    np.testing.assert_allclose(m.vertices(mid), 0.75 * m.vertices(a) + 0.25 * m.vertices(b), atol=1e-3)


def test_caricature_and_anti_face(tiny_model):
    m = tiny_model
    c = random_face(m, np.random.default_rng(12), expression_scale=1.0)
    neutral = c.replace(expression=np.zeros_like(c.expression))
    mean = m.shape.mean.reshape(-1, 3)
    dev = m.vertices(neutral) - mean
    np.testing.assert_allclose(m.vertices(caricature(neutral, 1.7)) - mean, 1.7 * dev, atol=1e-3)
    np.testing.assert_allclose(m.vertices(caricature(neutral, 0.0)), mean, atol=1e-4)
    af = anti_face(c)
    np.testing.assert_allclose(m.vertices(af.replace(expression=np.zeros_like(af.expression))) - mean,
                               -dev, atol=1e-3)
    np.testing.assert_array_equal(af.expression, c.expression)  # the expression is kept
    back = anti_face(af)
    np.testing.assert_array_equal(back.shape, c.shape)
    np.testing.assert_array_equal(back.color, c.color)
    assert m.mahalanobis(af) == pytest.approx(m.mahalanobis(c))
    np.testing.assert_allclose(caricature(c, 2.0, include_expression=True).expression, 2 * c.expression)


def _with_two_attributes(m, rng):
    """Attributes from labels that are linear in the coefficients and correlated."""
    C = rng.standard_normal((3000, m.shape.n_components))
    g1 = np.array([1.0, 0.5, 0, 0, 0, 0])[: m.shape.n_components]
    g2 = np.array([0.5, 1.0, 0, 0.3, 0, 0])[: m.shape.n_components]
    a1 = attribute_from_labels("first", C @ g1, C)
    a2 = attribute_from_labels("second", C @ g2, C)
    return m.with_attributes(a1, a2), g1, g2


def test_apply_attribute_moves_its_label_and_keeps_others(tiny_model):
    m, g1, g2 = _with_two_attributes(tiny_model, np.random.default_rng(13))
    c = random_face(m, np.random.default_rng(14))
    up = apply_attribute(m, c, "first", 2.0)
    assert (up.shape - c.shape) @ g1 > 0.5
    # orthogonalised: the other (linear) label hardly moves ...
    assert abs((up.shape - c.shape) @ g2) < 0.05 * abs((up.shape - c.shape) @ g1)
    # ... while the raw direction moves it a lot (the labels are correlated)
    raw = apply_attribute(m, c, "first", 2.0, keep_others=False)
    assert (raw.shape - c.shape) @ g2 > 0.5
    # strength 1 of the raw direction moves the label by about one of its standard deviations
    one = apply_attribute(m, c, "first", 1.0, keep_others=False)
    assert (one.shape - c.shape) @ g1 == pytest.approx(np.linalg.norm(g1), rel=0.08)
    down = apply_attribute(m, c, "first", -2.0)
    assert (down.shape - c.shape) @ g1 < -0.5
    np.testing.assert_array_equal(up.color, c.color)


def test_apply_attribute_pads_truncates_and_handles_segments(tiny_model):
    m, g1, _ = _with_two_attributes(tiny_model, np.random.default_rng(15))
    short = FaceCoefficients(np.zeros(2, np.float32))
    out = apply_attribute(m, short, "first", 1.0)
    assert out.shape.shape == (m.shape.n_components,)
    seg = m.per_segment(random_face(m, np.random.default_rng(16)))
    out = apply_attribute(m, seg, "first", 1.0)
    d = out.shape - seg.shape
    assert d.shape == seg.shape.shape
    np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape))
    with pytest.raises(KeyError):
        apply_attribute(m, seg, "no-such-attribute", 1.0)
    # an attribute longer than the model is truncated to it
    long = dataclasses.replace(m.attribute("first"), shape=np.ones(m.shape.n_components + 3, np.float32))
    m2 = m.with_attributes(long)
    assert apply_attribute(m2, short, "first", 1.0, keep_others=False).shape.shape == (m.shape.n_components,)


def test_fit_length():
    np.testing.assert_array_equal(fit_length(np.array([1, 2, 3]), 2), [1, 2])
    np.testing.assert_array_equal(fit_length(np.array([1, 2]), 4), [1, 2, 0, 0])
    assert fit_length(np.ones((3, 2)), 5).shape == (3, 5)


# ------------------------------------------------------------------------ preview
def test_rasterize_covers_a_triangle_with_its_area():
    xy = np.array([[10.0, 10.0], [90.0, 10.0], [10.0, 70.0]])
    tri_id, bary = rasterize(xy, np.zeros(3), np.array([[0, 1, 2]]), 100, 100)
    covered = (tri_id == 0).sum()
    assert covered == pytest.approx(0.5 * 80 * 60, rel=0.03)
    inside = tri_id == 0
    np.testing.assert_allclose(bary[inside].sum(axis=1), 1.0, atol=1e-5)
    assert bary[inside].min() >= -1e-6


def test_rasterize_keeps_the_nearest_triangle():
    xy = np.array([[0, 0], [50, 0], [0, 50], [0, 0], [50, 0], [0, 50]], float)
    depth = np.array([1, 1, 1, 5, 5, 5], float)  # the second triangle is nearer
    tri_id, _ = rasterize(xy, depth, np.array([[0, 1, 2], [3, 4, 5]]), 50, 50)
    assert set(np.unique(tri_id)) == {-1, 1}


def test_render_preview_and_contact_sheet(tiny_model):
    m = tiny_model
    img = render_preview(m.vertices(average_face(m)), m.triangles, m.colors(average_face(m)), size=64)
    assert img.shape == (64, 64, 3) and img.dtype == np.float32
    assert 0 <= img.min() and img.max() <= 1
    centre = img[24:40, 24:40].mean(axis=(0, 1))
    corner = img[0, 0]
    assert centre.sum() > 2 * corner.sum()  # a lit face in front of a dark background
    faces = [random_face(m, np.random.default_rng(i)) for i in range(5)]
    sheet = contact_sheet(m, faces, size=48, columns=3, gap=2)
    assert sheet.shape == (2 * 48 + 3 * 2, 3 * 48 + 4 * 2, 3) and sheet.dtype == np.float32
    with pytest.raises(ValueError):
        contact_sheet(m, [], size=32)
