"""The fit's energy and its behaviour on faces the model cannot explain exactly.

* finite-difference checks of the landmark term and of the whole energy with its priors
  (shape, colour, the expression prior with its symmetry and sparsity terms, rho);
* the expression prior keeps a neutral face neutral, in the landmark fit and in the
  photometric fit of a render with texture detail the colour model cannot hold;
* an occluder over the face (a bar the model cannot explain) leaves the fitted shape
  close to the unoccluded fit's (the robust image term);
* the guarded optimiser: no stage ends above its start, and ``on_stage_end`` reports
  every stage.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mitsuface.fit.schedule import EnergyWeights, Stage
from mitsuface.model import FaceCoefficients
from mitsuface.params import Camera, ColorTransform, Illumination, Pose, RenderParameters, project_points


# ------------------------------------------------------------ FD of the energy
RES = 40
CAM = Camera(RES, RES, 200.0)  # the view lies inside the tiny face: no silhouette (see test_render_gradients)


def _params(model) -> RenderParameters:
    k = model.n_expressions
    e = np.zeros(k, np.float32)
    e[0], e[1] = 0.3, 0.1
    return RenderParameters(
        FaceCoefficients(np.array([0.5, -0.3, 0, 0, 0, 0], np.float32), np.array([0.4, 0, 0, 0], np.float32), e),
        Pose(0.1, 0.05, 0.0, (0.0, 0.0, -500.0)), CAM,
        Illumination((0.3,) * 3, (2.0, 2.0, 2.0), 0.5, 0.3), color_transform=ColorTransform(contrast=1.0),
        model_id=model.id)


def _paired_model(model):
    """The tiny model with its blendshapes named as a left/right pair (so the symmetry
    term of the expression prior is exercised)."""
    from mitsuface.model.expressions import Blendshapes

    ex = model.expressions
    names = ("smile_L", "smile_R") + tuple(ex.names[2:])
    return dataclasses.replace(model, expressions=Blendshapes(names, ex.deltas, ex.prior_std))


def _energy_setup(model, stage):
    from mitsuface.fit.inspect import stage_energy
    from mitsuface.fit.loop import FitTarget
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    p = _params(model)
    truth = p.replace(coefficients=p.coefficients.replace(shape=np.array([0.2, 0.1, 0, 0, 0, 0], np.float32)))
    r = FaceRenderer(model, CAM, RenderSettings(renderer="phong", spp=16))
    img, _ = r.render_numpy(truth, spp=64)
    lm = project_points(truth.pose.transform(model.vertices(truth.coefficients)[model.ibug68]), CAM) + 1.5
    x0, energy = stage_energy(model, [FitTarget(img, lm, CAM)], [p], stage, renderer="phong", seed=3)
    return x0, energy


def _fd_check(x0, energy, entries, rel_tol, only_terms=None):
    import drjit as dr
    import mitsuba as mi

    flat = x0.flat(sorted({k.split(".")[-1] for k, _, _ in entries}))

    def value(x):
        with dr.suspend_grad():
            total, terms = energy(x)
            if only_terms is not None:
                total = sum(terms[t] for t in terms if any(t.startswith(o) for o in only_terms))
            return float(total.numpy()[0])

    # AD
    grads = {}
    for name, idx, h in entries:
        val = mi.Float(np.array(flat[name].numpy()))
        dr.enable_grad(val)
        total, terms = energy(x0.with_flat({name: val}))
        if only_terms is not None:
            total = sum(terms[t] for t in terms if any(t.startswith(o) for o in only_terms))
        dr.backward(total)
        grads[(name, idx)] = float(dr.grad(val).numpy()[idx])
    out = []
    for name, idx, h in entries:
        base = np.array(flat[name].numpy())
        ep, em = base.copy(), base.copy()
        ep[idx] += h
        em[idx] -= h
        fd = (value(x0.with_flat({name: mi.Float(ep)})) - value(x0.with_flat({name: mi.Float(em)}))) / (2 * h)
        ad = grads[(name, idx)]
        out.append((name, idx, ad, fd))
        assert abs(ad - fd) <= rel_tol * max(abs(fd), 1e-3), (name, idx, ad, fd)
    return out


LANDMARK_ENTRIES = [("shape", 0, 0.01), ("shape", 1, 0.01), ("0.expression", 0, 0.01), ("0.rotation", 0, 1e-3),
                    ("0.rotation", 2, 1e-3), ("0.translation", 0, 0.2), ("0.translation", 2, 0.3),
                    ("0.focal", 0, 1.0)]


def test_landmark_term_matches_finite_differences(variant, tiny_model):
    stage = Stage("s", 1, RES, 4, free=("shape", "expression", "rotation", "translation", "focal"))
    x0, energy = _energy_setup(tiny_model, stage)
    res = _fd_check(x0, energy, LANDMARK_ENTRIES, 2e-3, only_terms=("landmarks",))
    assert all(abs(fd) > 1e-3 for *_, fd in res)  # every entry really moves the landmarks


def test_full_energy_with_priors_matches_finite_differences(variant, tiny_model):
    """Image term + landmarks + shape/colour priors + the expression prior (Gaussian,
    left/right symmetry and L1) + rho priors, exactly as a stage evaluates them.  Colour,
    light and expression entries: no silhouette in view, Phong nearly noise-free."""
    model = _paired_model(tiny_model)
    w = EnergyWeights(sigma_rho={"ambient": 0.2, "directed": 0.5}, robust_scale=2.5)
    stage = Stage("s", 1, RES, 32, free=("shape", "color", "expression", "ambient", "directed"), weights=w)
    x0, energy = _energy_setup(model, stage)
    # move the rendering variables off the stage's start so the rho priors have a gradient
    import mitsuba as mi

    x0 = x0.with_flat({"0.ambient": mi.Float([0.4, 0.35, 0.3]), "0.directed": mi.Float([2.3, 2.0, 1.8])})
    total, terms = energy(x0)
    assert {"image0", "landmarks0", "expression_prior0", "rho_ambient0", "rho_directed0", "light_chroma0",
            "shape_prior", "color_prior"} <= set(terms)
    entries = [("color", 0, 0.02), ("0.expression", 0, 0.01), ("0.expression", 1, 0.01), ("0.ambient", 0, 0.005),
               ("0.directed", 1, 0.01), ("shape", 0, 0.01)]
    _fd_check(x0, energy, entries, 0.02)
    # the priors alone, exactly (smaller steps: the light chroma prior is a ratio, curved)
    _fd_check(x0, energy, [(k, i, h / 5) for k, i, h in entries], 1e-3,
              only_terms=("expression_prior", "rho_", "light_chroma", "shape_prior", "color_prior"))


def test_expression_prior_symmetry_and_sparsity():
    from mitsuface.model.expressions import ExpressionPrior, symmetric_pairs

    names = ("a_L", "a_R", "b", "cLeft", "cRight")
    assert symmetric_pairs(names).tolist() == [[0, 1], [3, 4]]
    ep = ExpressionPrior(std=0.2, symmetry=2.0, sparsity=1.0)
    sym = np.array([0.3, 0.3, 0, 0, 0])
    one_sided = np.array([0.6, 0.0, 0, 0, 0])  # the same total expression, on one side
    assert ep.energy(one_sided, names) > ep.energy(sym, names)
    Q, q = ep.quadratic(names)
    e = np.array([0.1, 0.2, 0.3, 0.0, 0.4])
    assert math.isclose(e @ Q @ e + q @ e, ep.energy(e, names))
    with pytest.raises(ValueError):
        ExpressionPrior(std=0.0)


# ------------------------------------------------------------ real-model behaviour
SIZE = 96


@pytest.fixture(scope="module")
def default_model():
    from mitsuface.data import load_default_model

    return load_default_model()


def _truth(model, seed=5):
    from mitsuface.fit.landmark_fit import default_camera_for_image
    from mitsuface.model.synthesis import random_face

    c = random_face(model, np.random.default_rng(seed), scale=0.8)  # neutral expression
    cam = default_camera_for_image(SIZE, SIZE)
    return RenderParameters(c, Pose(0.3, 0.05, 0.0, (0.0, 0.0, -420.0)), cam,
                            Illumination((0.35,) * 3, (2.2, 2.1, 2.0), 0.6, 0.4), model_id=model.id)


def _render(model, p, spp=32):
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    r = FaceRenderer(model, p.camera, RenderSettings(renderer="pbr", integrator="path", spp=spp))
    rgb, alpha = r.render_numpy(p, seed=17)
    return np.clip(rgb + (1 - alpha[..., None]) * 0.2, 0, 1).astype(np.float32), alpha


def _detail(image, alpha, lm, seed=0):
    """Out-of-model texture: dark speckle (stubble, pores) and dark bands at the brows."""
    rng = np.random.default_rng(seed)
    h, w = alpha.shape
    speckle = 1.0 - 0.45 * (rng.random((h, w)) < 0.25)
    out = image * np.where(alpha[..., None] > 0.5, speckle[..., None], 1.0)
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    for a, b in ((17, 21), (22, 26)):
        for (x0, y0), (x1, y1) in zip(lm[a:b], lm[a + 1:b + 1]):
            t = np.clip(((xx - x0) * (x1 - x0) + (yy - y0) * (y1 - y0)) / max((x1 - x0) ** 2 + (y1 - y0) ** 2, 1e-6), 0, 1)
            d = np.hypot(xx - (x0 + t * (x1 - x0)), yy - (y0 + t * (y1 - y0)))
            out[d < 1.5] *= 0.35
    return out.astype(np.float32)


def _quick_schedule():
    from mitsuface.fit.schedule import quick_schedule

    return quick_schedule(SIZE)


def _landmarks(model, p):
    return project_points(p.pose.transform(model.vertices(p.coefficients)[model.ibug68]), p.camera)


@pytest.mark.slow
def test_neutral_face_with_texture_detail_stays_neutral(variant, default_model):
    from mitsuface.fit.photos import Photo, fit_photos

    m = default_model
    truth = _truth(m)
    img, alpha = _render(m, truth)
    lm = _landmarks(m, truth)
    ends = []
    pf = fit_photos(m, [Photo(_detail(img, alpha, lm), lm, "detail")], schedule=_quick_schedule(),
                    on_stage_end=ends.append)
    e_init = np.abs(pf.initial[0].coefficients.expression)
    e_fit = np.abs(pf.result.params[0].coefficients.expression)
    # measured: largest weight 0.04 (landmark-only) and 0.14 (fit); with the former prior
    # (std 0.5 alone, no symmetry or sparsity, 2.5 mm landmarks) 0.12 and 0.30
    assert e_init.max() < 0.08, e_init.max()
    assert e_fit.max() < 0.2, e_fit.max()
    assert [e.stage.name for e in ends] == [s.name for s in _quick_schedule().stages]
    for e in ends:
        assert e.best_energy <= e.start_energy


@pytest.mark.slow
def test_occluder_leaves_the_shape_close_to_the_unoccluded_fit(variant, default_model):
    from mitsuface.fit.photos import Photo, fit_photos

    m = default_model
    truth = _truth(m, seed=9)
    img, alpha = _render(m, truth)
    lm = _landmarks(m, truth)
    occluded = img.copy()
    # a bar across the mouth (a finger, a microphone): a flat, bright, untextured patch
    # over a fifth of the face, the mouth's landmarks still given
    face_h = lm[8, 1] - lm[27, 1]
    cy, cx, half_w = lm[62, 1], 0.5 * (lm[48, 0] + lm[54, 0]), 0.9 * (lm[54, 0] - lm[48, 0])
    y0, y1 = int(round(cy - 0.12 * face_h)), int(round(cy + 0.12 * face_h))
    x0, x1 = int(round(cx - half_w)), int(round(cx + half_w))
    occluded[y0:y1, x0:x1] = np.array([0.85, 0.75, 0.6], np.float32)
    sched = _quick_schedule()
    V_true = m.vertices(truth.coefficients)

    def error(image):
        pf = fit_photos(m, [Photo(image, lm, "x")], schedule=sched, seed=1)
        return float(np.linalg.norm(m.vertices(pf.result.params[0].coefficients) - V_true, axis=1).mean())

    e_clean, e_occ = error(img), error(occluded)
    # measured: 3.2 mm clean, 3.0 mm occluded (the occluder's pixels leave E_I by the
    # occlusion mask); without the mask and with plain least squares 3.5 and 5.2 mm
    assert e_occ < e_clean * 1.3 + 0.3, (e_clean, e_occ)


def test_light_chroma_prior_draws_the_ambient_colour_to_the_lights(variant):
    """A grey ambient under a white light costs nothing, whatever the intensities; the
    green ambient the bundled photo's fit found without the prior costs ~(1.4 / 0.1)^2;
    a prior of 0 in the weights removes the term from the stage."""
    import mitsuba as mi

    from mitsuface.fit.energy import light_chroma_prior
    from mitsuface.fit.energy import _EnergyConfig

    def e(a, d):
        return float(light_chroma_prior(mi.Float(a), mi.Float(d), 0.1).numpy()[0])

    assert e([0.3, 0.3, 0.3], [2.0, 2.0, 2.0]) == pytest.approx(0.0, abs=1e-6)
    assert e([0.1, 0.1, 0.1], [5.0, 5.0, 5.0]) == pytest.approx(0.0, abs=1e-6)
    assert e([0.2, 0.18, 0.16], [4.0, 3.6, 3.2]) == pytest.approx(0.0, abs=1e-4)  # the same warm colour
    assert e([0.015, 0.093, 0.024], [4.87, 5.50, 6.46]) > 150.0  # 193
    assert e([0.0, 0.0, 0.0], [4.0, 4.0, 4.0]) == pytest.approx(0.0, abs=1e-6)  # no ambient: finite, 0
    assert e([1e-4, 0.0, 0.0], [4.0, 4.0, 4.0]) < 1.0  # a trace of ambient (0.001 %) costs little
    on = Stage("s", 1, RES, 1, free=("ambient", "directed"))
    off = Stage("s", 1, RES, 1, free=("ambient", "directed"), weights=EnergyWeights(sigma_light_chroma=0.0))
    assert _EnergyConfig.of(on).light_chroma == 0.1 and _EnergyConfig.of(off).light_chroma == 0.0
    assert _EnergyConfig.of(Stage("s", 1, RES, 1, free=("directed",))).light_chroma == 0.0


def test_face_region_covers_nose_and_mouth_of_a_turned_face(default_model):
    """Landmarks projected from a mesh (MediaPipe's map, a scan) put the far jaw inside the
    outline of a turned face: the region must still hold the nose and the mouth."""
    from mitsuface.fit.landmark_fit import default_camera_for_image
    from mitsuface.imaging import face_region_mask
    from mitsuface.model.geometry import inside_polygon

    m = default_model
    cam = default_camera_for_image(SIZE, SIZE)
    c = m.mean_coefficients()
    landmarks = {}
    for yaw in (-0.8, 0.0, 0.55):
        p = RenderParameters(c, Pose(yaw, 0.0, 0.0, (0.0, 0.0, -420.0)), cam,
                             Illumination((0.35,) * 3, (2.2,) * 3, 0.6, 0.4), model_id=m.id)
        lm = landmarks[yaw] = _landmarks(m, p)
        region = face_region_mask(lm, SIZE, SIZE)
        for i in (30, 31, 33, 35, 48, 51, 54, 57, 36, 45):  # nose, mouth, outer eye corners
            x, y = lm[i]
            assert region[int(y), int(x)] == 1.0, (yaw, i)
        # nothing far from the face: every pixel of the region is within the landmarks' box,
        # raised at the top by the forehead
        ys, xs = np.nonzero(region)
        assert xs.min() >= lm[:, 0].min() - 1 and xs.max() <= lm[:, 0].max() + 1
        assert ys.max() <= lm[:, 1].max() + 1
    # the frontal face's region is the jaw line closed over the raised brows, as before
    lm = landmarks[0.0]
    region = face_region_mask(lm, SIZE, SIZE) > 0.5
    face_h = np.linalg.norm(lm[8] - 0.5 * (lm[19] + lm[24]))
    up = (lm[27] - lm[8]) / np.linalg.norm(lm[27] - lm[8])
    old = np.vstack([lm[0:17], lm[17:27][::-1] + up * 0.25 * face_h])
    yy, xx = np.mgrid[0:SIZE, 0:SIZE] + 0.5
    old_mask = inside_polygon(np.stack([xx.ravel(), yy.ravel()], 1), old).reshape(SIZE, SIZE)
    assert np.mean(region != old_mask) < 0.01


def test_convex_hull_2d():
    from mitsuface.model.geometry import convex_hull_2d, inside_polygon

    rng = np.random.default_rng(3)
    pts = rng.normal(size=(200, 2))
    hull = convex_hull_2d(pts)
    assert inside_polygon(pts * 0.999, hull).all()          # every point inside (shrunk a hair)
    corners = {tuple(p) for p in hull}
    assert corners <= {tuple(p) for p in pts}               # the hull's vertices are input points
    assert {tuple(p) for p in convex_hull_2d(np.vstack([hull, hull.mean(0)]))} == corners
    assert convex_hull_2d(np.array([[0.0, 0.0], [1.0, 1.0]])).shape == (2, 2)


def test_face_region_of_degenerate_landmarks_is_empty():
    from mitsuface.imaging import face_region_mask

    assert face_region_mask(np.full((68, 2), 5.0), 10, 10).sum() == 0.0


def test_smooth_albedo_ratio_takes_the_smooth_albedo_and_leaves_the_fine_shading():
    from scipy import ndimage

    from mitsuface.fit.albedo_ratio import smooth_log_albedo_ratio

    rng = np.random.default_rng(3)
    h = w = 96
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    mask = (yy - 48) ** 2 / 40 ** 2 + (xx - 48) ** 2 / 32 ** 2 < 1
    render = np.repeat((0.3 + 0.2 * np.cos(xx / 9.0))[..., None], 3, axis=2) * np.array([1.0, 0.8, 0.6])
    # the photo: a dark "beard" over the lower third (a slow albedo change, 0.6x), a
    # fine shading ripple the fit should still see, and pixel-scale texture
    beard = np.where(yy > 64, np.log(0.6), 0.0)
    beard = ndimage.gaussian_filter(beard, 4.0)
    ripple = 0.08 * np.sin(xx / 1.5)
    speckle = 0.1 * rng.standard_normal((h, w))
    target = render * np.exp(beard + ripple + speckle)[..., None]
    log_a = smooth_log_albedo_ratio(target.astype(np.float32), render.astype(np.float32), mask, 8.0)
    assert log_a.shape == (h, w, 3) and log_a.dtype == np.float32
    assert np.all(log_a[~mask] == 0)
    assert abs(float(np.median(log_a[mask]))) < 1e-6
    inner = mask & (np.abs(yy - 64) > 20)                          # away from the beard's edge
    err = np.abs(log_a[..., 0] - beard)[inner]
    assert np.median(err) < 0.05, np.median(err)                    # the beard is taken for albedo...
    # ...and the ripple and the speckle stay in the photo: the corrected log ratio keeps them
    rest = (np.log(target[..., 0]) - np.log(render[..., 0]) - log_a[..., 0])[inner]
    assert 0.8 < np.std(rest) / np.std((ripple + speckle)[inner]) < 1.2
    # a uniform photo/render ratio is the colour model's and the light's to fit: nothing is divided
    flat = smooth_log_albedo_ratio((render * 0.7).astype(np.float32), render.astype(np.float32), mask, 8.0)
    assert np.abs(flat).max() < 1e-5
