"""Per-stage views of the images: what one stage of the fit renders and compares each image with.

:func:`prepare_views` makes, at each stage's start and per image, a :class:`StageView`:

1. the stage's camera and the photo and its valid mask resized to it (:func:`_stage_images`);
2. the window of pixels that can count (:func:`counting_window`): only it is rendered;
3. the mesh to render (:func:`level_of_detail`: below about 100 px a decimated one);
4. the renderer, from a cache shared by the stages of a fit (:func:`_renderer`);
5. the material (the scene's albedo source) set from the image's parameters;
6. the landmarks and their noise level σ_F in pixels (:func:`_landmark_arrays`,
   :func:`_landmark_sigma_px`);
7. the noise level σ_I of the residual and the occlusion mask, both from one render of
   the stage's start (:func:`_noise_and_occlusion`, :func:`_robust_sigma`, :func:`occlusion_mask`);
8. the photo with the smooth albedo ratio divided out (:func:`_divide_smooth_albedo`).

:func:`write_views` writes the variables into the views' scenes at each iteration.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import drjit as dr
import numpy as np

from ..imaging import resize_image, widen_to_steps
from ..model.morphable import MorphableModel
from ..params import Camera, RenderParameters
from .albedo_ratio import smooth_log_albedo_ratio
from .runtime import lod_enabled, mix_seed, owned
from .schedule import EnergyWeights, Stage
from .variables import FitVariables, masked_renderer_dict

__all__ = ["StageView", "prepare_views", "write_views", "counting_window", "level_of_detail", "occlusion_mask",
           "LOD_VERTICES_PER_PIXEL", "ALBEDO_RATIO_SPP", "WINDOW_STEP_FRACTION"]

LOD_VERTICES_PER_PIXEL = 0.5
"""Vertices of the mesh a stage renders per pixel of its (square) resolution: at 64 px
about 2,000 of the default model's 9,094 (see :func:`level_of_detail`)."""
_LODS: dict = {}
"""Decimated models by (model id, vertex count): a cache of at most 9."""

ALBEDO_RATIO_SPP = 16
"""Samples per pixel of the render the smooth albedo ratio is estimated against."""


@dataclass(frozen=True, eq=False)
class StageView:
    """Per-image constants of one stage.  A Dr.Jit PyTree: the frozen energy takes it as an
    input, so that every array (and the renderer's scene) is traversed; the noise levels
    are Dr.Jit values so that one recording serves every photo.

    Attributes:
        renderer: the stage's :class:`~mitsuface.render.face_renderer.FaceRenderer` of the image.
        target: Array3f, the photo in the renderer's window (linear RGB), per pixel.
        valid: Float, per pixel, the weight E_I may give it (the face region less the occlusion mask).
        landmarks: (u, v, weights, vertex ids) Dr.Jit arrays at the stage's resolution, or None.
        start: the stage's starting variables (the centres of the ρ priors).
        sigma_image: σ_I, mi.Float of width 1 (linear RGB).
        sigma_landmark_px: σ_F, mi.Float of width 1 (px at the stage's resolution).
    """

    renderer: object
    target: object
    valid: object
    landmarks: tuple | None
    start: dict
    sigma_image: object
    sigma_landmark_px: object


def level_of_detail(model: MorphableModel, resolution: int) -> MorphableModel:
    """The model whose mesh a stage at ``resolution`` px renders: the full model, or below
    about 100 px a decimated one (:func:`mitsuface.model.decimate.decimated`: a subset of
    the vertices with the same coefficients and landmarks).  Its BVH rebuild and render
    cost a fraction of the full mesh's; at 64 px the two render 0.0075 apart in mean
    absolute sRGB (the image's mean 0.26; 2-spp noise is larger).  ``MITSUFACE_LOD=0``
    turns it off (:func:`~mitsuface.fit.runtime.lod_enabled`)."""
    from ..model.decimate import decimated

    if not lod_enabled():
        return model
    n = int(LOD_VERTICES_PER_PIXEL * resolution * resolution)
    if n >= 0.6 * model.n_vertices or not model.has_ibug68:
        return model
    key = (model.id, n)
    if key not in _LODS:
        if len(_LODS) > 8:
            _LODS.clear()
        _LODS[key] = decimated(model, n)
    return _LODS[key]


WINDOW_STEP_FRACTION = 1 / 16
"""The counting window's sides are rounded up to multiples of this fraction of the stage's
resolution (16 px at 256, 4 at 64; :func:`counting_window`): Mitsuba bakes the image size
into the render kernels, so a window of every photo's own size compiled every stage's
kernels anew for each photo (10-17 kernels, 14-18 s of LLVM per job in a warm batch worker
on the loaded 2-core machine); with the steps the photos of a batch share a few sizes (the
8 synthetic faces of scripts/bench_batch.py and the demo: 2 sizes per stage at 256 and 64 px,
3 at 128), for 5 % more rendered pixels (of weight 0) at 64 and 256 px, 13 % at 128."""


def counting_window(valid: np.ndarray, margin: int = 2, step: int = 1) -> tuple[int, int, int, int]:
    """The box ``(x0, y0, width, height)`` of the pixels that can count in E_I (``valid``
    > 0), widened by ``margin`` px and then to sides that are multiples of ``step`` (at most
    the image's; centred on the box, inside the image): the fit renders only this window
    (with the default face crop about a third of the image: the rest has weight 0 and cost
    full rays).  The margin keeps the one-pixel erosion of the coverage (``interior``) exact
    at the window's edge; the pixels the steps add have weight 0 too."""
    ys, xs = np.nonzero(np.asarray(valid) > 0)
    H, W = valid.shape
    if not len(xs):
        return (0, 0, W, H)
    x0, y0 = max(0, int(xs.min()) - margin), max(0, int(ys.min()) - margin)
    x1, y1 = min(W, int(xs.max()) + 1 + margin), min(H, int(ys.max()) + 1 + margin)
    x0, w = widen_to_steps(x0, max(x1 - x0, 1), W, step)
    y0, h = widen_to_steps(y0, max(y1 - y0, 1), H, step)
    return (x0, y0, w, h)


def _robust_sigma(rgb: np.ndarray, target: np.ndarray, weight: np.ndarray, floor: float) -> float:
    """The noise level of the face's residual (RGB norm / sqrt(3), per channel), >= floor.

    The smaller of the median-based (1.4826 x median |r|) and the lower-quartile-based
    (q25 |r| / 0.319) Gaussian estimates: an occluder or unexplained texture over up to
    three quarters of the face raises the median but not the lower quartile.
    """
    r = np.linalg.norm(rgb - target, axis=1) / math.sqrt(3.0)
    m = weight > 0.5
    if m.sum() < 10:
        return floor
    return max(floor, min(1.4826 * float(np.median(r[m])), float(np.percentile(r[m], 25)) / 0.319))


def occlusion_mask(rgb: np.ndarray, target: np.ndarray, sigma: float, threshold: float,
                   weight: np.ndarray | None = None) -> np.ndarray:
    """(N,) float32: 0 where the current fit misses the pixel by more than ``threshold`` σ.

    The occlusion (outlier) labelling of the Basel group's occlusion-aware fitting,
    reduced to a per-stage decision: a pixel whose RGB residual norm / sqrt(3) under the
    stage's starting state exceeds ``threshold`` x σ_I (the noise level of the
    well-explained pixels, see :func:`_robust_sigma`) is taken for something the face
    model cannot be (an occluder, hair, glasses, a deep shadow the light model lacks)
    and leaves E_I for that stage.  If that would drop more than half of the face's
    pixels the threshold is raised to keep the better-explained half.
    """
    r = np.linalg.norm(np.asarray(rgb) - np.asarray(target), axis=1) / math.sqrt(3.0)
    face = np.ones(r.shape, bool) if weight is None else np.asarray(weight) > 0.5
    if face.sum() < 10:
        return np.ones(r.shape, np.float32)
    keep = r <= threshold * max(sigma, 1e-6)
    if keep[face].mean() < 0.5:
        keep = r <= float(np.median(r[face]))
    return keep.astype(np.float32)


def _divide_smooth_albedo(r, v: dict, img: np.ndarray, valid: np.ndarray, ti: int,
                          sigma_px: float) -> np.ndarray:
    """The stage's target with the smooth albedo the colour model lacks divided out
    (:mod:`mitsuface.fit.albedo_ratio`), estimated against the stage's starting render.

    Args:
        r, v: the stage's :class:`~mitsuface.render.face_renderer.FaceRenderer` and its variables.
        img: (h, w, 3) the photo in the renderer's window, linear RGB.
        valid: (h, w) the pixels E_I may count (the face region less the occlusion mask).
        sigma_px: the smoothing's σ in pixels of this stage.
    """
    with dr.suspend_grad():
        out = r.render(v, seed=mix_seed(ti, 104729), spp=ALBEDO_RATIO_SPP)
        clean = out.numpy_rgb().reshape(img.shape)
        face = (out.interior.numpy().reshape(valid.shape) > 0.5) & (valid > 0.5)
    log_a = smooth_log_albedo_ratio(img, clean, face, sigma_px)
    return (img * np.exp(-log_a)).astype(np.float32)


# ------------------------------------------------------------------ the steps of prepare_views
def _stage_images(tgt, stage: Stage) -> tuple[Camera, np.ndarray, np.ndarray]:
    """The stage's camera (longer side ``stage.resolution``) and the target's (h, w, 3)
    image and (h, w) valid mask (float32, 1 without one) resized to it."""
    cam = tgt.camera.at_longer_side(stage.resolution)
    img = resize_image(tgt.image, cam.width_px, cam.height_px)
    valid = (np.ones(img.shape[:2], np.float32) if tgt.valid is None
             else resize_image(tgt.valid.astype(np.float32), cam.width_px, cam.height_px))
    return cam, img, valid


def _mesh_model(model: MorphableModel, stage: Stage) -> MorphableModel:
    """The decimated mesh only where it saves the BVH rebuilds: with the geometry fixed it
    saves little, and the light stage's estimate on it cost 0.2 dB of PSNR."""
    from ..render.face_renderer import GEOMETRY_KEYS

    return level_of_detail(model, stage.resolution) if set(stage.free) & GEOMETRY_KEYS else model


def _renderer(renderers: dict, ti: int, cam: Camera, stage: Stage, window: tuple, mesh_model: MorphableModel,
              renderer_name: str):
    """Image ``ti``'s renderer from the cache ``renderers``, shared by the stages of a fit (the
    same image size, samples, segmentation, window and mesh: the same scene)."""
    from ..render.face_renderer import FaceRenderer, RenderSettings

    key = (ti, cam.width_px, cam.height_px, stage.spp, stage.segmented, window, mesh_model.n_vertices)
    if key not in renderers:
        renderers[key] = FaceRenderer(mesh_model, cam, RenderSettings(
            renderer=renderer_name, integrator="direct", spp=stage.spp, segmented=stage.segmented, crop=window))
    return renderers[key]


def _landmark_sigma_px(w: EnergyWeights, p: RenderParameters, scale: float) -> float:
    """σ_F in pixels of the stage (``scale``: stage px per input px): ``sigma_landmark_px``
    scaled, or ``sigma_landmark_mm`` at the face's depth."""
    depth = max(abs(float(p.pose.translation_mm[2])), 1.0)
    return (w.sigma_landmark_px * scale if w.sigma_landmark_px is not None
            else w.sigma_landmark_mm * p.camera.focal_px * scale / depth)


def _landmark_arrays(tgt, model: MorphableModel, mesh_model: MorphableModel, stage: Stage, scale: float, Float):
    """(u, v, weights, vertex ids) of the target's landmarks at the stage's resolution, or None
    (no landmarks, the stage leaves them out, or the model has no iBUG-68 vertices)."""
    if tgt.landmarks is None or not stage.landmarks or not model.has_ibug68:
        return None
    lm = np.asarray(tgt.landmarks, np.float64) * scale
    lw = stage.weights.landmark_weights()
    UInt = dr.uint32_array_t(Float)
    return (owned(Float(lm[:, 0])), owned(Float(lm[:, 1])), owned(Float(lw)),
            UInt(np.asarray(mesh_model.ibug68, np.uint32)))


def _noise_and_occlusion(r, v: dict, img: np.ndarray, valid: np.ndarray, ti: int,
                         stage: Stage) -> tuple[float, np.ndarray]:
    """σ_I (adaptive: :func:`_robust_sigma`; else the stage's) and ``valid`` less the
    occlusion mask (:func:`occlusion_mask`), from one render of the stage's start."""
    w = stage.weights
    sigma_i = w.sigma_image
    if not (w.adaptive_sigma or w.occlusion_threshold):
        return sigma_i, valid
    with dr.suspend_grad():
        out = r.render(v, seed=mix_seed(ti, 7919), spp=max(stage.spp, 4))
        rgb = out.numpy_rgb().reshape(-1, 3)
        wgt = out.interior.numpy() * valid.reshape(-1)
    if w.adaptive_sigma:
        sigma_i = _robust_sigma(rgb, img.reshape(-1, 3), wgt, w.sigma_image)
    if w.occlusion_threshold:
        valid = valid * occlusion_mask(rgb, img.reshape(-1, 3), sigma_i, w.occlusion_threshold,
                                       wgt).reshape(valid.shape)
    return sigma_i, valid


def _prepare_view(model: MorphableModel, tgt, p: RenderParameters, ti: int, stage: Stage, renderers: dict,
                  renderer_name: str) -> tuple[StageView, dict]:
    """Image ``ti``'s view of the stage and its starting variables (steps 1-8 of the module docstring)."""
    cam, img, valid = _stage_images(tgt, stage)
    window = counting_window(valid, step=max(1, round(WINDOW_STEP_FRACTION * max(cam.width_px, cam.height_px))))
    mesh_model = _mesh_model(model, stage)
    r = _renderer(renderers, ti, cam, stage, window, mesh_model, renderer_name)
    r.set_material(p)
    img, valid = r.to_window(img), r.to_window(valid)
    v = r.variables(p)
    Float = type(v["shape"])
    s = cam.width_px / tgt.camera.width_px
    sigma_lm = _landmark_sigma_px(stage.weights, p, s)
    lms = _landmark_arrays(tgt, model, mesh_model, stage, s, Float)
    sigma_i, valid = _noise_and_occlusion(r, v, img, valid, ti, stage)
    if stage.weights.albedo_ratio_px:
        img = _divide_smooth_albedo(r, v, img, valid, ti,
                                    stage.weights.albedo_ratio_px * max(cam.width_px, cam.height_px) / 256.0)
    target_px = r.image_to_pixels(img)
    valid_px = owned(r.mask_to_pixels(valid))
    start = {k: owned(Float(np.array(v[k].numpy()))) for k in v}
    view = StageView(r, type(target_px)(*[owned(c) for c in target_px]), valid_px, lms, start,
                     owned(Float(sigma_i)), owned(Float(sigma_lm)))
    return view, {k: owned(Float(np.array(v[k].numpy()))) for k in v}


def prepare_views(model: MorphableModel, targets: Sequence, state: Sequence[RenderParameters], stage: Stage,
                  renderers: dict, renderer_name: str) -> tuple[list[StageView], FitVariables]:
    """Every image's :class:`StageView` of ``stage`` and the stage's starting variables.

    Args:
        targets: the :class:`~mitsuface.fit.loop.FitTarget` images.
        state: the parameters per image at the stage's start.
        renderers: the renderer cache (filled here), shared by the stages of a fit.
        renderer_name: ``"pbr"`` or ``"phong"``.
    """
    views, dicts = [], []
    for ti, (tgt, p) in enumerate(zip(targets, state)):
        view, start = _prepare_view(model, tgt, p, ti, stage, renderers, renderer_name)
        views.append(view)
        dicts.append(start)
    return views, FitVariables.from_renderer_dicts(dicts)


def write_views(views: Sequence[StageView], x: FitVariables, masks: dict, keys) -> tuple:
    """Write the variables ``keys`` of every image into its scene (outside the frozen
    energy: a new mesh needs Embree's BVH rebuilt on the host).

    Returns:
        Per image, the camera-frame vertex positions (mm) when the geometry was written, else None.
    """
    return tuple(vw.renderer.update(masked_renderer_dict(x, ti, masks), keys) for ti, vw in enumerate(views))
