"""The frozen fitting iteration (``dr.freeze``) against the same iteration run eagerly.

* energy, terms and gradients of every free variable agree (float rounding) at the same
  states and seeds, for the PBR and the Phong renderer, and calls after the first two
  replay the recording;
* a stage at another resolution, or with other free variables on the same scene,
  records anew (and its values are right), while a stage of the same configuration on the
  same scene replays;
* two fits in one process give the same results (each records on its own scenes).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mitsuface.fit.schedule import Schedule, Stage
from mitsuface.params import Camera, Illumination, Pose, RenderParameters, project_points

GEO = ("shape", "expression", "rotation", "translation", "color", "ambient", "directed", "light", "offsets")


def _setup(model, renderer="pbr", res=40):
    from mitsuface.fit.loop import FitTarget
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    cam = Camera(res, res, 200.0 * res / 40)
    p = RenderParameters(camera=cam, pose=Pose(0.1, 0.05, 0.0, (0.0, 0.0, -500.0)),
                         illumination=Illumination((0.3,) * 3, (2.0,) * 3, 0.5, 0.3), model_id=model.id)
    truth = p.replace(coefficients=p.coefficients.replace(shape=np.array([0.4, -0.2, 0, 0, 0, 0], np.float32)),
                      pose=Pose(0.15, 0.0, 0.02, (2.0, 0.0, -505.0)))
    img, _ = FaceRenderer(model, cam, RenderSettings(renderer=renderer, spp=8)).render_numpy(truth, spp=32)
    lm = project_points(truth.pose.transform(model.vertices(truth.coefficients)[model.ibug68]), cam)
    return FitTarget(img, lm, cam), p


def _states(x0, n):
    """Deterministic perturbations of the starting point."""
    rng = np.random.default_rng(4)
    return [{k: v + (0.05 * i) * rng.normal(size=v.shape).astype(np.float32) * (np.abs(v) + 0.1)
             for k, v in x0.items()} for i in range(n)]


def _compare(a, b, rel=1e-4):
    (ea, ta, ga), (eb, tb, gb) = a, b
    assert ea == pytest.approx(eb, rel=rel), (ea, eb)
    assert ta.keys() == tb.keys()
    for k in ta:
        assert ta[k] == pytest.approx(tb[k], rel=rel, abs=1e-6), (k, ta[k], tb[k])
    for k in ga:
        scale = max(float(np.abs(gb[k]).max()), 1e-8)
        assert float(np.abs(ga[k] - gb[k]).max()) <= rel * 10 * scale, (k, ga[k], gb[k])


@pytest.mark.parametrize("renderer", ["pbr", "phong"])
def test_frozen_iteration_equals_the_eager_one(variant, tiny_model, renderer):
    from mitsuface.fit.inspect import stage_gradient
    from mitsuface.fit.loop import frozen_recordings

    tgt, p = _setup(tiny_model, renderer)
    st = Stage("s", iterations=5, resolution=40, spp=2, free=GEO)
    x0, frozen = stage_gradient(tiny_model, [tgt], [p], st, renderer=renderer, seed=2, freeze=True)
    _, eager = stage_gradient(tiny_model, [tgt], [p], st, renderer=renderer, seed=2, freeze=False)
    states = _states(x0, 6)
    for i, x in enumerate(states):
        if i == 2:
            n_rec = frozen_recordings()
        _compare(frozen(x, i), eager(x, i))
    assert frozen_recordings() == n_rec, "calls after the first two must replay the recording"
    # the energy does depend on the state (a replay of stale inputs would not)
    assert len({round(frozen(x, 0)[0], 6) for x in states[:3]}) == 3


@pytest.mark.slow
def test_a_new_resolution_or_free_set_records_anew(variant, tiny_model):
    from mitsuface.fit.inspect import stage_gradient
    from mitsuface.fit.loop import frozen_recordings

    tgt, p = _setup(tiny_model, "pbr")
    cache = {}
    a = Stage("a", iterations=5, resolution=32, spp=2, free=GEO)
    x0, fa = stage_gradient(tiny_model, [tgt], [p], a, seed=1, renderers=cache)
    states = _states(x0, 4)
    for i in range(3):
        fa(states[i], i)
    n = frozen_recordings()
    # the same configuration on the same scene (a later stage like it): at most two new
    # recordings (the stage's set-up renders the scene eagerly, which makes Mitsuba
    # allocate the film anew, and the first recording after that is discarded), then replays
    _, fa2 = stage_gradient(tiny_model, [tgt], [p], dataclasses.replace(a, name="a2"), seed=1, renderers=cache)
    fa2(states[3], 3)
    fa2(states[2], 4)
    assert frozen_recordings() <= n + 2
    n = frozen_recordings()
    fa2(states[1], 5)
    fa2(states[0], 6)
    assert frozen_recordings() == n

    # another resolution: another scene, recorded anew, and right
    b = dataclasses.replace(a, resolution=40)
    xb, fb = stage_gradient(tiny_model, [tgt], [p], b, seed=1, renderers=cache)
    _, eb = stage_gradient(tiny_model, [tgt], [p], b, seed=1, freeze=False)
    for i, x in enumerate(_states(xb, 3)):
        _compare(fb(x, i), eb(x, i))
    assert frozen_recordings() > n
    n = frozen_recordings()

    # other free variables on the first scene: recorded anew, and right
    c = dataclasses.replace(a, free=("color", "ambient", "directed", "light"))
    xc, fc = stage_gradient(tiny_model, [tgt], [p], c, seed=1, renderers=cache)
    _, ec = stage_gradient(tiny_model, [tgt], [p], c, seed=1, freeze=False)
    for i, x in enumerate(_states(xc, 3)):
        _compare(fc(x, i), ec(x, i))
    assert frozen_recordings() > n


def test_two_fits_in_one_process_agree(variant, tiny_model):
    from mitsuface.fit.loop import fit

    tgt, p = _setup(tiny_model, "pbr")
    sched = Schedule((Stage("light", iterations=6, resolution=32, spp=1, free=("color", "ambient", "directed")),
                      Stage("geo", iterations=8, resolution=40, spp=1, free=GEO)))
    r1 = fit(tiny_model, [tgt], [p], sched, seed=3)
    r2 = fit(tiny_model, [tgt], [p], sched, seed=3)
    # equal up to the float rounding of parallel reductions (their order varies between runs)
    c1, c2 = r1.params[0].coefficients, r2.params[0].coefficients
    np.testing.assert_allclose(c1.shape, c2.shape, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(c1.color, c2.color, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(r1.params[0].pose.translation_mm, r2.params[0].pose.translation_mm, rtol=1e-5)
    np.testing.assert_allclose([e.energy for e in r1.history], [e.energy for e in r2.history], rtol=1e-4)
    # two energy recordings (Mitsuba discards the first) and at most one step recording per stage
    assert 0 < r2.traces <= 3 * len(sched.stages), r2.traces
    assert len(r1.history) == sched.total_iterations
