"""The one optimisation loop: analysis by synthesis over a schedule of stages.

Fits one morphable face to one or several images of the same person.  Shape and colour
coefficients are shared by all images; pose, focal length, illumination, colour transform
and expression belong to each image (paper section 4, "multiple images").  Each
iteration renders every image once (one primal render), evaluates

    E = n_eff/σ_I² · E_I + Σ α² + Σ β² + Σ γ²/σ_γ² + Σ (ρ − ρ̄)²/σ_ρ² + E_F/σ_F²

and takes one Adam step on the free variables of the stage.  Nothing is printed or
written here: ``callback(event)`` receives every iteration's energies.

Guards: every energy is checked for NaN/infinity (the step is undone, the learning rates
halved, and after three failures in a stage :class:`FitDivergedError` is raised); every
variable is clamped to :data:`BOUNDS` after each step; the lowest-energy state of each
stage is kept.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import drjit as dr
import numpy as np

from ..model.morphable import MorphableModel
from ..params import Camera, RenderParameters
from .energy import image_error, landmark_error, rho_prior, sum_of_squares
from .schedule import Schedule, Stage

__all__ = ["FitTarget", "FitEvent", "FitResult", "FitDivergedError", "fit", "BOUNDS",
           "resize_image", "stage_camera"]

BOUNDS = {
    "shape": (-4.0, 4.0), "color": (-4.0, 4.0), "expression": (-0.3, 1.3),
    "rotation": (-1.4, 1.4), "translation": (-5000.0, 5000.0), "ambient": (0.0, 20.0),
    "directed": (0.0, 50.0), "light": (-1.5, 1.5), "gains": (0.05, 10.0),
    "offsets": (-0.5, 0.5), "contrast": (0.0, 2.0),
}
"""Box constraints applied after every step (focal: 0.2x..5x its starting value)."""

RHO_KEYS = ("ambient", "directed", "gains", "offsets", "contrast")
SHARED_KEYS = ("shape", "color")


class FitDivergedError(RuntimeError):
    """The energy became NaN or infinite repeatedly."""


@dataclass(frozen=True, eq=False)
class FitTarget:
    """One input image.

    Attributes:
        image: (H, W, 3) float32 linear RGB.
        landmarks: (68, 2) iBUG landmarks in image coordinates, or None.
        camera: the camera of the image at full resolution (focal is a starting value).
        valid: optional (H, W) mask of pixels that may count in E_I (e.g. not hair).
        name: for reports.
    """

    image: np.ndarray
    landmarks: np.ndarray | None
    camera: Camera
    valid: np.ndarray | None = None
    name: str = "image"


@dataclass(frozen=True)
class FitEvent:
    """Progress of one iteration, passed to the callback."""

    stage: str
    stage_index: int
    iteration: int
    iterations: int
    energy: float
    terms: dict[str, float]
    elapsed_s: float


@dataclass(frozen=True)
class FitResult:
    """Fitted parameters (one per image) and the energy history."""

    params: tuple[RenderParameters, ...]
    history: tuple[FitEvent, ...]
    stage_times_s: dict[str, float]
    total_time_s: float
    schedule: Schedule
    renderer: str


def stage_camera(camera: Camera, resolution: int) -> Camera:
    """The image camera at a stage's resolution (longer side = resolution px)."""
    s = resolution / max(camera.width_px, camera.height_px)
    w = max(8, int(round(camera.width_px * s)))
    h = max(8, int(round(camera.height_px * s)))
    pp = camera.principal_point
    sx, sy = w / camera.width_px, h / camera.height_px
    return Camera(w, h, camera.focal_px * sx, (pp[0] * sx, pp[1] * sy))


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Area-average resize of a linear (H, W[, C]) float image."""
    from PIL import Image

    img = np.asarray(image, np.float32)
    chans = img[..., None] if img.ndim == 2 else img
    out = np.stack([np.asarray(Image.fromarray(np.ascontiguousarray(chans[..., c]), mode="F")
                               .resize((width, height), Image.BOX)) for c in range(chans.shape[-1])], -1)
    return out[..., 0] if img.ndim == 2 else out


def _active_mask(k_total: int, k_active: int | None, n_segments: int):
    m = np.zeros(k_total, np.float32)
    m[: (k_total if k_active is None else min(k_active, k_total))] = 1.0
    return np.tile(m, max(n_segments, 1))


@dataclass
class _View:
    """Per-image state of one stage (internal)."""

    renderer: object
    target: object
    valid: object
    lm_u: object
    lm_v: object
    lm_w: object
    base: RenderParameters
    start: dict
    variables: dict


def fit(model: MorphableModel, targets: Sequence[FitTarget], initial: Sequence[RenderParameters],
        schedule: Schedule, *, renderer: str = "pbr", seed: int = 0,
        callback: Callable[[FitEvent], None] | None = None) -> FitResult:
    """Fit the model to the images.

    Args:
        model: the morphable model.
        targets: one or more images of the same person.
        initial: starting parameters per image (e.g. from the landmark fit).
        schedule: the stages.
        renderer: ``"pbr"`` or ``"phong"``.
        seed: base seed of the Monte Carlo renders.
        callback: receives a :class:`FitEvent` per iteration.
    Returns:
        A :class:`FitResult`.
    Raises:
        FitDivergedError: the energy stayed NaN/inf after retries.
    """
    from ..render.face_renderer import FaceRenderer, RenderSettings

    if len(targets) != len(initial) or not targets:
        raise ValueError(f"{len(targets)} images but {len(initial)} initial parameter sets")
    seen_segmented = False
    for st in schedule.stages:
        if seen_segmented and not st.segmented:
            raise ValueError(f"stage {st.name!r}: unsegmented stages cannot follow a segmented one")
        seen_segmented |= st.segmented
    if seen_segmented and model.segments is None:
        raise ValueError("the schedule has a segmented stage but the model has no segments")

    state = [p.replace(model_id=model.id) for p in initial]
    history: list[FitEvent] = []
    stage_times: dict[str, float] = {}
    t_start = time.perf_counter()
    renderers: dict[tuple, FaceRenderer] = {}
    iteration_seed = seed * 100003

    for si, stage in enumerate(schedule.stages):
        t_stage = time.perf_counter()
        views: list[_View] = []
        for ti, (tgt, p) in enumerate(zip(targets, state)):
            cam = stage_camera(tgt.camera, stage.resolution)
            key = (ti, cam.width_px, cam.height_px, stage.spp, stage.segmented)
            if key not in renderers:
                renderers[key] = FaceRenderer(model, cam, RenderSettings(
                    renderer=renderer, integrator="direct", spp=stage.spp, segmented=stage.segmented))
            r = renderers[key]
            r.set_material(p)
            # the renderer's camera has the image's starting focal; p carries the current one
            img = resize_image(tgt.image, cam.width_px, cam.height_px)
            valid = (np.ones(img.shape[:2], np.float32) if tgt.valid is None
                     else resize_image(tgt.valid.astype(np.float32), cam.width_px, cam.height_px))
            s = cam.width_px / tgt.camera.width_px
            v = r.variables(p)
            Float = type(v["shape"])
            if tgt.landmarks is not None and stage.landmarks and model.has_ibug68:
                lm = np.asarray(tgt.landmarks, np.float64) * s
                w = np.ones(68, np.float32)
                w[:17] = stage.weights.jaw_landmark_weight
                lm_u, lm_v, lm_w = Float(lm[:, 0]), Float(lm[:, 1]), Float(w)
            else:
                lm_u = lm_v = lm_w = None
            start = {k: Float(v[k].numpy()) for k in v}
            views.append(_View(r, r.image_to_pixels(img), r.mask_to_pixels(valid), lm_u, lm_v, lm_w,
                               p, start, v))
        Float = type(views[0].variables["shape"])
        n_seg = views[0].renderer.n_segments
        sizes = views[0].renderer.dm.sizes
        masks = {"shape": Float(_active_mask(sizes["shape"], stage.n_shape, n_seg)),
                 "color": Float(_active_mask(sizes["color"], stage.n_color, n_seg)),
                 "expression": Float(_active_mask(sizes["expression"], stage.n_expression, 0))}
        focal_bounds = [(0.2 * float(vw.start["focal"].numpy()[0]), 5.0 * float(vw.start["focal"].numpy()[0]))
                        for vw in views]

        opt = dr.opt.Adam(lr=1.0)
        for key in stage.free:
            if key in SHARED_KEYS:
                opt[key] = views[0].variables[key]
                opt.set_learning_rate({key: stage.learning_rate(key)})
            else:
                for ti, vw in enumerate(views):
                    opt[f"{ti}/{key}"] = vw.variables[key]
                    opt.set_learning_rate({f"{ti}/{key}": stage.learning_rate(key)})
        lr0 = {k: stage.learning_rate(k.split("/")[-1]) for k in opt.keys()}

        def current(ti: int) -> dict:
            vw = views[ti]
            out = {}
            for key, val in vw.variables.items():
                name = key if key in SHARED_KEYS else f"{ti}/{key}"
                out[key] = opt[name] if name in opt else val
            for key in ("shape", "color", "expression"):
                # inactive components keep their values and receive no gradient
                x = out[key]
                out[key] = dr.detach(x) + (x - dr.detach(x)) * masks[key]
            return out

        best = (math.inf, None)
        failures = 0
        w = stage.weights
        w_image = w.image_pixels / (w.sigma_image ** 2)
        for it in range(stage.iterations):
            total = Float(0.0)
            terms: dict[str, object] = {}
            for ti, vw in enumerate(views):
                v = current(ti)
                img = vw.renderer.render(v, seed=iteration_seed + it * len(views) + ti, spp_grad=stage.spp_grad)
                weight = img.interior * vw.valid
                e_img = image_error(img.rgb, vw.target, weight) * w_image
                terms[f"image{ti}"] = e_img
                total += e_img
                if vw.lm_u is not None:
                    s_lm = vw.renderer.camera.width_px / targets[ti].camera.width_px
                    w_lm = 1.0 / ((w.sigma_landmark_px * s_lm) ** 2)
                    u, vv = vw.renderer.projected_vertices(v, model.ibug68)
                    e_lm = landmark_error(u, vv, vw.lm_u, vw.lm_v, vw.lm_w) * w_lm
                    terms[f"landmarks{ti}"] = e_lm
                    total += e_lm
                if "expression" in stage.free:
                    e_ex = sum_of_squares(v["expression"]) * (w.expression_prior / _expr_var(model))
                    terms[f"expression_prior{ti}"] = e_ex
                    total += e_ex
                for key in RHO_KEYS:
                    if key in stage.free and key in w.sigma_rho:
                        e_r = rho_prior(v[key], vw.start[key], w.sigma_rho[key])
                        terms[f"rho_{key}{ti}"] = e_r
                        total += e_r
            v0 = current(0)
            # per-segment coefficients: the prior is averaged over the segments, so that
            # equal coefficients in every segment cost what the global face costs
            seg_norm = 1.0 / max(n_seg, 1)
            e_s = sum_of_squares(v0["shape"]) * (w.shape_prior * seg_norm)
            e_c = sum_of_squares(v0["color"]) * (w.color_prior * seg_norm)
            terms["shape_prior"], terms["color_prior"] = e_s, e_c
            total += e_s + e_c
            dr.backward(total)
            grads = [dr.grad(opt[k]) for k in opt.keys()]
            dr.eval(total, *terms.values(), *grads)  # one launch, then cheap reads
            energy = float(total.numpy()[0])
            if not math.isfinite(energy) or not all(np.all(np.isfinite(g.numpy())) for g in grads):
                failures += 1
                if failures >= 3 or best[1] is None:
                    raise FitDivergedError(f"stage {stage.name!r}, iteration {it}: the energy is {energy} "
                                           "(NaN/inf) after retries; try smaller learning rates")
                for k, val in best[1].items():
                    opt[k] = Float(val)
                opt.reset()
                for k in opt.keys():
                    lr0[k] *= 0.5
                    opt.set_learning_rate({k: lr0[k]})
                continue
            if energy < best[0]:
                best = (energy, {k: np.array(opt[k].numpy()) for k in opt.keys()})
            opt.step()
            for k in list(opt.keys()):
                ti_key = k.split("/")
                base_key = ti_key[-1]
                if base_key == "focal":
                    lo, hi = focal_bounds[int(ti_key[0])]
                else:
                    lo, hi = BOUNDS[base_key]
                opt[k] = dr.clip(opt[k], lo, hi)
            event = FitEvent(stage.name, si, it, stage.iterations, energy,
                             {k: float(t.numpy()[0]) for k, t in terms.items()}, time.perf_counter() - t_start)
            history.append(event)
            if callback is not None:
                callback(event)
        # keep the best state of the stage
        if best[1] is not None:
            for k, val in best[1].items():
                opt[k] = Float(val)
        new_state = []
        for ti, vw in enumerate(views):
            v = current(ti)
            new_state.append(vw.renderer.parameters({k: dr.detach(x) for k, x in v.items()}, vw.base))
        state = new_state
        stage_times[stage.name] = time.perf_counter() - t_stage
    return FitResult(tuple(state), tuple(history), stage_times, time.perf_counter() - t_start, schedule, renderer)


def _expr_var(model: MorphableModel) -> float:
    from ..model.expressions import Blendshapes

    ex = model.expressions
    return ex.prior_std ** 2 if isinstance(ex, Blendshapes) else 1.0
