"""Fitting: a small seeded recovery test, multi-image fitting, schedules, divergence guards."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mitsuface.fit.schedule import Schedule, Stage, default_schedule, load_schedule
from mitsuface.io.errors import InputFileError
from mitsuface.model import FaceCoefficients
from mitsuface.params import Camera, Illumination, Pose, RenderParameters, project_points


CAM = Camera(48, 48, 110.0)
TRUE_LIGHT = Illumination((0.35, 0.35, 0.35), (2.0, 2.0, 2.0), 0.5, 0.3)


def _truth(model, seed, az=0.25):
    rng = np.random.default_rng(seed)
    c = FaceCoefficients(np.clip(model.shape.sample(rng), -2, 2), np.clip(model.color.sample(rng), -2, 2),
                         np.zeros(model.n_expressions, np.float32))
    return RenderParameters(c, Pose(az, 0.05, 0.0, (0.0, 0.0, -600.0)), CAM, TRUE_LIGHT)


def _target(model, p, renderer="phong"):
    from mitsuface.fit.loop import FitTarget
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    r = FaceRenderer(model, p.camera, RenderSettings(renderer=renderer, spp=16))
    img, alpha = r.render_numpy(p, spp=16)
    lm = project_points(p.pose.transform(model.vertices(p.coefficients)[model.ibug68]), p.camera)
    # valid: the face region of the photo (as the landmark polygon is for real photos)
    return FitTarget(img, lm, p.camera, valid=(alpha > 0.99).astype(np.float32))


def _shape_error(model, a, b):
    return float(np.linalg.norm(model.vertices(a.coefficients) - model.vertices(b.coefficients), axis=1).mean())


# few parameters: pose, then shape with the pose; colour and light known
# plain Adam steps (no warm-up or decay): these tests measure recovery and identity
# sharing in 65 iterations, not the default step-size schedule
SCHEDULE = Schedule((Stage("pose", 25, 48, 2, free=("rotation", "translation"), warmup=0, final_lr=1.0),
                     Stage("shape", 40, 48, 2, free=("shape", "rotation", "translation"), landmarks=False,
                           learning_rates={"shape": 0.08}, warmup=0, final_lr=1.0),))


def test_recovery_reduces_shape_and_image_error(variant, tiny_model):
    from mitsuface.fit.loop import fit

    m = tiny_model
    truth = _truth(m, 1)
    tgt = _target(m, truth)
    init = truth.replace(coefficients=truth.coefficients.replace(shape=np.zeros(m.shape.n_components)),
                         pose=Pose(0.1, 0.0, 0.0, (8.0, -5.0, -630.0)))
    res = fit(m, [tgt], [init], SCHEDULE, renderer="phong", seed=0)
    p = res.params[0]
    assert res.params[0].model_id == m.id
    e0, e1 = _shape_error(m, init, truth), _shape_error(m, p, truth)
    assert e1 < 0.75 * e0, (e0, e1)  # measured: 1.50 -> 0.90 mm (0.60)
    assert abs(p.pose.azimuth_rad - truth.pose.azimuth_rad) < abs(init.pose.azimuth_rad - truth.pose.azimuth_rad)
    # the image term (not the total, which also holds the shape prior) falls by half
    first = [h.terms["image0"] for h in res.history if h.stage == "shape"][:3]
    last = [h.terms["image0"] for h in res.history if h.stage == "shape"][-3:]
    assert np.mean(last) < 0.5 * np.mean(first), (first, last)


@pytest.mark.slow
def test_multi_image_shares_identity_better(variant, tiny_model):
    from mitsuface.fit.loop import fit

    m = tiny_model
    truths = [_truth(m, 2, az) for az in (-0.5, 0.5)]
    tgts = [_target(m, t) for t in truths]
    inits = [t.replace(coefficients=t.coefficients.replace(shape=np.zeros(m.shape.n_components)),
                       pose=dataclasses.replace(t.pose, translation_mm=(6.0, -4.0, -620.0))) for t in truths]
    sched = SCHEDULE
    single = [_shape_error(m, fit(m, [t], [i], sched, renderer="phong").params[0], tr)
              for t, i, tr in zip(tgts, inits, truths)]
    both = fit(m, tgts, inits, sched, renderer="phong")
    shared = both.params[0].coefficients.shape
    np.testing.assert_array_equal(shared, both.params[1].coefficients.shape)
    e_both = _shape_error(m, both.params[0], truths[0])
    assert e_both < min(single), (e_both, single)


def test_segmented_stage_gives_per_segment_coefficients(variant, tiny_model):
    from mitsuface.fit.loop import fit

    m = tiny_model
    truth = _truth(m, 3)
    sched = Schedule((Stage("seg", 5, 32, 1, free=("shape", "color"), segmented=True),))
    res = fit(m, [_target(m, truth)], [truth.replace(coefficients=m.mean_coefficients())], sched, renderer="phong")
    c = res.params[0].coefficients
    assert c.shape.shape == (m.segments.n_segments, m.shape.n_components)
    assert np.isfinite(m.vertices(c)).all()


def test_nan_input_raises_divergence(variant, tiny_model):
    from mitsuface.fit.loop import FitDivergedError, FitTarget, fit

    m = tiny_model
    truth = _truth(m, 4)
    img = np.full((48, 48, 3), np.nan, np.float32)
    with pytest.raises(FitDivergedError, match="NaN"):
        fit(m, [FitTarget(img, None, CAM)], [truth], Schedule((Stage("s", 3, 48, 1, free=("shape",)),)),
            renderer="phong")


def test_schedule_toml_roundtrip_and_errors(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[[stage]]\nname = "a"\niterations = 3\nresolution = 32\nfree = ["shape", "rotation"]\n'
                 'n_shape = 4\n[stage.learning_rates]\nshape = 0.1\n[stage.weights]\nsigma_image = 0.1\n')
    s = load_schedule(p)
    assert s.stages[0].free == ("shape", "rotation") and s.stages[0].learning_rate("shape") == 0.1
    assert s.stages[0].weights.sigma_image == 0.1
    bad = tmp_path / "bad.toml"
    bad.write_text('[[stage]]\nname = "a"\niterations = 3\nresolution = 32\nfree = ["wings"]\n')
    with pytest.raises(InputFileError, match="unknown free variables"):
        load_schedule(bad)
    (tmp_path / "broken.toml").write_text("[[stage]\n")
    with pytest.raises(InputFileError, match="invalid TOML"):
        load_schedule(tmp_path / "broken.toml")
    d = default_schedule(256)
    assert d.stages[0].resolution < d.stages[-1].resolution and d.stages[-1].segmented
    # to_dict gives the TOML layout back: write it and read it again
    import tomllib

    dd = d.to_dict()
    assert dd["stage"][0]["name"] == "light" and isinstance(dd["stage"][0]["weights"]["sigma_rho"], dict)
    lines = []
    for st in dd["stage"]:
        lines.append("[[stage]]")
        for k in ("name", "iterations", "resolution", "spp", "segmented"):
            lines.append(f"{k} = {st[k]!r}".replace("True", "true").replace("False", "false").replace("'", '"'))
        lines.append("free = [" + ", ".join(f'"{x}"' for x in st["free"]) + "]")
    (tmp_path / "rt.toml").write_text("\n".join(lines) + "\n")
    back = load_schedule(tmp_path / "rt.toml")
    assert [s.name for s in back.stages] == [s.name for s in d.stages]
    assert [s.free for s in back.stages] == [s.free for s in d.stages]
    assert tomllib.loads((tmp_path / "rt.toml").read_text())["stage"][-1]["segmented"] is True
