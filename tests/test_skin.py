"""Where the skin is skin (mitsuface.fit.skin) and the fit's fallback to the landmark fit's
shape for a photo without it."""
import json
import math

import numpy as np
import pytest

from conftest import QUICK_COARSE_STAGE, run_cli
from mitsuface.fit.skin import SKIN_MIN_FRACTION, feature_mask, skin_fraction, skin_mask
from mitsuface.imaging import face_region_mask
from mitsuface.params import Illumination, Pose, RenderParameters, project_points

SIZE = 128


@pytest.fixture(scope="module")
def default_model():
    from mitsuface.data import load_default_model

    return load_default_model()


def _face(model, il: Illumination):
    """The mean face rendered over a bright grey background, and its 68 landmarks."""
    from mitsuface.fit.landmark_fit import default_camera_for_image
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    cam = default_camera_for_image(SIZE, SIZE)
    p = RenderParameters(model.mean_coefficients(), Pose(0.25, 0.05, 0.0, (0.0, 0.0, -420.0)), cam, il,
                         model_id=model.id)
    rgb, alpha = FaceRenderer(model, cam, RenderSettings(renderer="pbr", spp=8)).render_numpy(p, seed=3)
    img = np.clip(rgb + (1 - alpha[..., None]) * 0.6, 0, 1).astype(np.float32)
    lm = project_points(p.pose.transform(model.vertices(p.coefficients)[model.ibug68]), cam)
    return img, lm


def test_features_are_masked_and_cheeks_are_not():
    from mitsuface.data import data_path
    from mitsuface.io.landmarks import read_pts

    lm = read_pts(data_path("astronaut.pts"))
    m = feature_mask(lm, 512, 512)
    for i in (37, 44, 62, 20):  # an eye, the other eye, the lips, a brow
        x, y = np.round(lm[i]).astype(int)
        assert m[y, x] == 1.0, i
    cheek = np.round(0.5 * (lm[2] + lm[31])).astype(int)
    assert m[cheek[1], cheek[0]] == 0.0


def test_skin_of_a_lit_face_and_none_in_shadow_or_under_paint(variant, default_model):
    lit, lm = _face(default_model, Illumination((0.3,) * 3, (2.0,) * 3, 0.5, 0.3))
    region = face_region_mask(lm, SIZE, SIZE)
    f_lit = skin_fraction(lit, lm, region)
    # measured: 0.80 lit from the front-side; 0 in shadow and under the paint
    assert f_lit > 0.5, f_lit
    # the light behind the head, a faint ambient: the face in shadow against a bright background
    dark, _ = _face(default_model, Illumination((0.004,) * 3, (2.0,) * 3, math.pi, 0.0))
    assert skin_fraction(dark, lm, region) < SKIN_MIN_FRACTION
    painted = lit.copy()
    painted[region > 0.5] = lit[region > 0.5] @ np.diag([0.3, 0.6, 1.4]).astype(np.float32)  # blue paint
    assert skin_fraction(painted, lm, region) < SKIN_MIN_FRACTION
    # a grey photo (einstein.jpg, --allow-grey) has no colour to judge: lit skin stays skin, shadow does not
    grey_lit = np.repeat(lit @ np.array([0.2126, 0.7152, 0.0722], np.float32), 3).reshape(lit.shape)
    assert skin_fraction(grey_lit, lm, region) < SKIN_MIN_FRACTION  # grey is not skin's colour ...
    assert abs(skin_fraction(grey_lit, lm, region, grey=True) - f_lit) < 0.1  # ... but shows its shading
    grey_dark = np.repeat(dark @ np.array([0.2126, 0.7152, 0.0722], np.float32), 3).reshape(dark.shape)
    assert skin_fraction(grey_dark, lm, region, grey=True) < SKIN_MIN_FRACTION
    # the mask lies inside the region and leaves out the features
    m = skin_mask(lit, lm, region)
    assert m.max() <= 1.0 and not np.any((m > 0) & (region == 0))
    assert not np.any((m > 0) & (feature_mask(lm, SIZE, SIZE) > 0.5))


@pytest.mark.slow
def test_fit_of_a_face_in_shadow_keeps_the_landmark_shape_and_writes_every_output(tmp_path, variant):
    """A photo without lit skin: the shape and expression stay the landmark fit's, the
    summary and stderr say so, and every output is still written."""
    from mitsuface.data import data_path, load_default_model
    from mitsuface.fit.landmark_fit import DEFAULT_N_SHAPE, default_camera_for_image, fit_landmarks
    from mitsuface.io.image import read_image, write_png
    from mitsuface.io.landmarks import read_pts

    img = read_image(data_path("astronaut.png"))
    lm = read_pts(data_path("astronaut.pts"))
    h, w = img.shape[:2]
    shadow = img * np.where(face_region_mask(lm, w, h)[..., None] > 0.5, 0.01, 1.0).astype(np.float32)
    photo = tmp_path / "shadow.png"
    write_png(photo, shadow)
    sched = tmp_path / "s.toml"
    sched.write_text(QUICK_COARSE_STAGE)
    out = tmp_path / "fit"
    r = run_cli("fit", photo, "--landmarks", data_path("astronaut.pts"), "--schedule", sched, "--spp", 2,
                "--renderer", "phong", "--quiet", "--out", out)
    assert "too little lit skin" in r.stderr and "shadow" in r.stderr, r.stderr
    for name in ("params.json", "landmarks.pts", "fit.png", "fit.exr", "residual.png", "novel_views.png",
                 "report.png", "face.ply", "shape_std.ply", "summary.json"):
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["shape_from"] == "landmarks"
    assert summary["images"][0]["skin_fraction"] < SKIN_MIN_FRACTION
    from mitsuface.params import RenderParameters as RP

    p = RP.load(out / "params.json")
    model = load_default_model()
    lf = fit_landmarks(model, lm, default_camera_for_image(w, h), n_shape=DEFAULT_N_SHAPE)
    np.testing.assert_allclose(np.ravel(p.coefficients.shape)[:len(np.ravel(lf.coefficients.shape))],
                               np.ravel(lf.coefficients.shape), atol=1e-4)
    np.testing.assert_allclose(p.coefficients.expression, lf.coefficients.expression, atol=1e-4)
