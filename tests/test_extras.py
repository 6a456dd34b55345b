"""The eyes, mouth cavity and teeth of a reconstruction: their own vertex-coloured mesh in
the relit renders, and their colours taken from the photo (``mitsuface.texture.extras``).

Real parts: path-traced renders of the default model with known extras' colours, the
extraction's Mitsuba ray queries, an EXR written and read back.
"""
from __future__ import annotations

import numpy as np
import pytest

from mitsuface.model.morphable import FaceCoefficients
from mitsuface.params import Camera, Illumination, Pose, RenderParameters

IRIS_BLUE = (0.05, 0.14, 0.40)
TEETH_YELLOW = (0.50, 0.42, 0.20)


@pytest.fixture(scope="module")
def model(variant):
    from mitsuface.data import load_default_model

    return load_default_model()


@pytest.fixture(scope="module")
def case(model):
    """A frontal open-mouthed face path traced with blue irises and yellow teeth (the
    defaults are brown and white), and the extraction from that render."""
    from mitsuface.render.relight import render_textured
    from mitsuface.render.scene_file import EYE_IRIS, TOOTH_ENAMEL, head_extras
    from mitsuface.texture.extract import model_albedo_texture
    from mitsuface.texture.extras import extract_extras

    e = np.zeros(model.n_expressions, np.float32)
    e[list(model.expressions.names).index("jawOpen")] = 0.6
    c = FaceCoefficients(np.zeros(model.shape.n_components, np.float32),
                         np.zeros(model.color.n_components, np.float32), e)
    p = RenderParameters(c, Pose(0.1, 0.0, 0.0, (0.0, 0.0, -500.0)), Camera(256, 256, 900.0),
                         Illumination((0.5, 0.5, 0.5), (2.5, 2.5, 2.5), 0.2, 0.3), model_id=model.id)
    _, _, defaults, part = head_extras(model, model.vertices(c))
    truth = defaults.copy()
    truth[np.isclose(defaults, EYE_IRIS).all(1)] = IRIS_BLUE
    truth[np.isclose(defaults, TOOTH_ENAMEL).all(1)] = TEETH_YELLOW
    tex = model_albedo_texture(model, c, 256)
    img, _ = render_textured(model, p, tex, spp=256, seed=1, extra_colors=truth)
    ex = extract_extras(model, img, p, texture=tex, seed=2)
    ex0 = extract_extras(model, img, p, seed=2)  # without the correction step
    return p, truth, defaults, part, ex, ex0


def test_extras_colours_are_recovered_from_the_photo(case):
    """Where the photo sees the eyes and the teeth well (confidence > 0.5) their colours come
    back within a tolerance set by the render's noise and the shading estimate, much closer
    than the defaults; the correction against a render makes them closer still."""
    p, truth, defaults, part, ex, ex0 = case
    changed = np.abs(truth - defaults).max(1) > 0.05
    hi = (ex.confidence > 0.5) & changed
    assert (hi & (part < 2)).sum() > 20 and (hi & (part == 3)).sum() > 20, (hi & (part < 2)).sum()
    err = np.abs(ex.colors - truth)[hi].mean()
    err0 = np.abs(ex0.colors - truth)[hi].mean()
    default_err = np.abs(defaults - truth)[hi].mean()
    assert err < 0.3 * default_err, (err, default_err)  # measured: 0.027 against 0.114
    assert err < 0.5 * err0, (err, err0)  # measured: 0.079 without the correction
    # blue irises and yellow teeth, as rendered
    eye = hi & (part < 2)
    assert np.median(ex.colors[eye, 2] - ex.colors[eye, 0]) > 0.15
    teeth = hi & (part == 3)
    assert np.median(ex.colors[teeth, 0] - ex.colors[teeth, 2]) > 0.15
    # at partial confidence (the outlines' margins) the photo's albedo is right too: the
    # correction compares the photo with a render of that albedo, not of its blend with the
    # defaults (measured: 0.040; rendering the blend overshot to 0.164)
    part_conf = (ex.confidence > 0.05) & (ex.confidence < 0.5) & changed
    assert part_conf.sum() > 20
    assert np.abs(ex.extracted - truth)[part_conf].mean() < 0.08


def test_unseen_extras_keep_their_default_colours(model, case):
    """The backs of the eyeballs, and whatever the lids and lips hide, have confidence 0 and
    keep the default colour exactly."""
    from mitsuface.render.scene_file import head_extras
    from mitsuface.model.geometry import vertex_normals

    p, truth, defaults, part, ex, ex0 = case
    Vx, Tx, _, _ = head_extras(model, model.vertices(p.coefficients))
    P = p.pose.transform(Vx)
    away = np.einsum("ij,ij->i", vertex_normals(P, Tx, weighting="angle"), -P) < 0
    assert away.sum() > 500
    assert np.all(ex.confidence[away] == 0)
    assert np.allclose(ex.colors[away], defaults[away])
    assert (ex.confidence == 0).mean() > 0.5  # most of the extras are out of sight


def test_extras_file_round_trip_and_bad_files(tmp_path, model, case):
    from mitsuface.io.errors import InputFileError
    from mitsuface.io.image import write_exr
    from mitsuface.results.folder import read_extras

    p, truth, defaults, part, ex, ex0 = case
    write_exr(tmp_path / "extras.exr", ex.colors[None], {"confidence": ex.confidence[None]})
    assert np.allclose(read_extras(tmp_path / "extras.exr", model), ex.colors, atol=1e-6)
    write_exr(tmp_path / "short.exr", ex.colors[None, :100])
    with pytest.raises(InputFileError, match="100 colours"):
        read_extras(tmp_path / "short.exr", model)
    write_exr(tmp_path / "hot.exr", ex.colors[None] * 3.0)
    with pytest.raises(InputFileError, match=r"\[0, 1\]"):
        read_extras(tmp_path / "hot.exr", model)
    (tmp_path / "junk.exr").write_bytes(b"not an exr")
    with pytest.raises(InputFileError, match="junk.exr"):
        read_extras(tmp_path / "junk.exr", model)


def test_relit_render_carries_the_extras_colours(model, case):
    """The relit render's extras are their own vertex-coloured mesh: other colours for them
    change the pixels of the eyes and nothing else much."""
    from mitsuface.model.geometry import inside_polygon
    from mitsuface.params import project_points
    from mitsuface.render.relight import render_textured
    from mitsuface.texture.extract import model_albedo_texture

    p, truth, defaults, part, ex, ex0 = case
    c = p.coefficients
    tex = model_albedo_texture(model, c, 128)
    a, _ = render_textured(model, p, tex, spp=16, seed=4, extra_colors=defaults)
    green = defaults.copy()
    green[part < 2] = (0.0, 0.5, 0.0)
    b, _ = render_textured(model, p, tex, spp=16, seed=4, extra_colors=green)
    L = project_points(p.pose.transform(model.vertices(c)[model.ibug68]), p.camera)
    yy, xx = np.mgrid[0:256, 0:256] + 0.5
    pts = np.stack([xx.ravel(), yy.ravel()], 1)
    eyes = (inside_polygon(pts, L[36:42]) | inside_polygon(pts, L[42:48])).reshape(256, 256)
    d = np.abs(b - a).max(2)
    assert eyes.sum() > 40
    assert np.median(b[eyes][:, 1] - b[eyes][:, 0]) > 0.02  # the eyes turned green
    assert np.mean(d[~eyes] > 0.05) < 0.02
    with pytest.raises(ValueError, match="extra_colors"):
        render_textured(model, p, tex, spp=1, extra_colors=defaults[:10])


def test_denoised_render_matches_many_samples(model, case):
    """The novel views' denoised render (4 low-discrepancy samples, OIDN with albedo and
    normals) is closer to 1024 samples than 128 independent ones are, and keeps the coverage."""
    from mitsuface.imaging import denoiser_available
    from mitsuface.render.relight import render_textured
    from mitsuface.texture.extract import model_albedo_texture

    if not denoiser_available():
        pytest.skip("pyoidn is not installed")
    p, truth, defaults, part, ex, ex0 = case
    tex = model_albedo_texture(model, p.coefficients, 128)
    ref, ref_a = render_textured(model, p, tex, spp=1024, seed=9, extra_colors=defaults)
    den, den_a = render_textured(model, p, tex, spp=4, seed=1, extra_colors=defaults, denoised=True)
    noisy, _ = render_textured(model, p, tex, spp=128, seed=1, extra_colors=defaults)
    assert den.shape == ref.shape and den_a.shape == ref_a.shape and den.dtype == np.float32
    face = ref_a > 0.99
    err_den, err_noisy = (np.abs(x - ref)[face].mean() for x in (den, noisy))
    assert err_den < err_noisy, (err_den, err_noisy)
    assert np.abs(den_a - ref_a).mean() < 0.01


def test_view_sampling_follows_the_outputs_spp():
    """The novel views: --spp / 8 samples rounded up to a power of 4 and denoised, or, without
    the denoiser, 4 x --spp path traced as before."""
    from mitsuface.render.relight import _power_of_4
    from mitsuface.results.report import view_sampling

    assert view_sampling(32, denoiser=True) == (4, True)
    assert view_sampling(32, denoiser=False) == (128, False)
    assert [_power_of_4(view_sampling(s, denoiser=True)[0]) for s in (1, 8, 33, 128, 129)] == [1, 1, 16, 16, 64]
