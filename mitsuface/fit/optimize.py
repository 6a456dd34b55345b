"""The one optimisation loop: analysis by synthesis over a schedule of stages.

Fits one morphable face to one or several images of the same person.  Shape and colour
coefficients are shared by all images (:class:`IdentityVariables`); pose, focal length,
illumination, colour transform and expression belong to each image
(:class:`ImageVariables`; paper section 4, "multiple images").  Each iteration renders
every image once (one primal render), evaluates (:func:`assemble_energy`)

    E = n_eff/σ_I² · E_I + Σ α² + Σ β² + E_γ + Σ (ρ − ρ̄)²/σ_ρ² + E_F/σ_F²

with E_I a robust (Cauchy) mean error over the face's pixels, σ_I estimated from the
residual at each stage's start (:class:`~mitsuface.fit.schedule.EnergyWeights`), E_γ the
:class:`~mitsuface.model.expressions.ExpressionPrior`, and takes one guarded Adam step
on the free variables of the stage (:func:`_step`).  Nothing is printed or written here:
``callback(event)`` receives every iteration's energies and ``on_stage_end(StageEnd)``
every stage's result.

The iteration is frozen (``dr.freeze``, Dr.Jit 1.5 with Mitsuba 3.9):

1. the free variables are written into each image's scene (:func:`write_views`, eager:
   a new mesh needs its BVH rebuilt by Embree on the host, which a recording cannot
   replay), the mesh only in stages that free the geometry;
2. one frozen call renders every image, evaluates the energy and back-propagates
   (:func:`_energy_and_backward`; the gradient flows on through the eager model
   evaluation of step 1);
3. one frozen call takes the guarded Adam step and keeps the best state, with every
   decision on the device (:func:`_step`); the energies are read every
   :data:`FLUSH_EVERY` iterations, not every iteration.

Each function is traced on a stage's first iterations and replayed after (Mitsuba
discards the first recording on a scene, so two per stage); recordings are keyed on the
renderers' serial numbers, so a stage at another resolution, with other free variables
or in another fit records anew instead of replaying kernels made for other inputs.
``MITSUFACE_FREEZE=0`` (or ``fit(..., freeze=False)``) runs the same functions eagerly;
:func:`stage_gradient` evaluates one iteration either way (they agree to float rounding).
Stages render only the window of pixels that can count (:func:`counting_window`) and,
below about 100 px, a decimated mesh with the same coefficients (:func:`level_of_detail`).

Guards: every energy and gradient is checked for NaN/infinity (the step is undone, the
learning rates halved, and after three failures in a stage :class:`FitDivergedError` is
raised at the next read); the learning rates ramp up over ``Stage.warmup`` iterations and
decay to ``Stage.final_lr`` at the stage's end; optionally, an energy more than
``Stage.rise_tolerance`` above the stage's best restores the best state and halves the
learning rates; every variable is clamped to :data:`BOUNDS` after each step; the
lowest-energy state of each stage is kept, so no stage ends above its start.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import drjit as dr
import numpy as np

from ..model.expressions import Blendshapes, symmetric_pairs
from ..model.morphable import MorphableModel
from ..imaging import resize_image
from ..params import Camera, RenderParameters
from .albedo_ratio import smooth_log_albedo_ratio
from .energy import light_chroma_prior, landmark_error, rho_prior, robust_image_error, sum_of_squares
from .schedule import Schedule, Stage

__all__ = ["FitTarget", "FitEvent", "StageEnd", "FitResult", "FitDivergedError", "fit", "BOUNDS",
           "IdentityVariables", "ImageVariables", "FitVariables", "assemble_energy", "stage_energy",
           "mix_seed", "occlusion_mask", "write_views", "adam_direction",
           "freezing_enabled", "frozen_recordings", "stage_gradient", "counting_window", "level_of_detail"]

BOUNDS = {
    "shape": (-4.0, 4.0), "color": (-4.0, 4.0), "expression": (0.0, 1.0),
    "rotation": (-1.4, 1.4), "translation": (-5000.0, 5000.0), "ambient": (0.0, 20.0),
    "directed": (0.0, 50.0), "light": (-1.5, 1.5), "gains": (0.05, 10.0),
    "offsets": (-0.5, 0.5), "contrast": (0.0, 2.0),
}
"""Box constraints applied after every step (focal: 0.2x..5x its starting value).  The
expression bounds are replaced by the stage's expression prior bounds for blendshapes
(the same as the landmark fit's) and lifted for an expression PCA."""

RHO_KEYS = ("ambient", "directed", "gains", "offsets", "contrast")
IDENTITY_KEYS = ("shape", "color")
IMAGE_KEYS = ("expression", "rotation", "translation", "focal", "ambient", "directed", "light",
              "gains", "offsets", "contrast")
MAX_NAN_RETRIES = 3


class FitDivergedError(RuntimeError):
    """The energy became NaN or infinite repeatedly."""


def mix_seed(seed: int, stage_index: int = 0) -> int:
    """A 32-bit sampler seed base for a fit seed (any int) and a stage.

    The render of iteration ``it`` of image ``ti`` uses ``mix_seed(...) + it * n + ti``; the
    base leaves room for 2**24 renders below 2**32 whatever the user's seed.
    """
    x = (int(seed) * 0x9E3779B1 + int(stage_index) * 0x85EBCA77) & 0xFFFFFFFF
    x ^= x >> 15
    x = (x * 0x2C1B3C6D) & 0xFFFFFFFF
    x ^= x >> 12
    return x & 0xFEFFFFFF


# ------------------------------------------------------------------ values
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
class StageEnd:
    """A finished stage, passed to ``on_stage_end``.

    Attributes:
        params: the stage's result per image (in the frame of the targets given to :func:`fit`).
        start_energy, best_energy: the stage's first and kept (lowest) energy.
        backtracks: how often the guarded step restored the best state.
    """

    stage: Stage
    stage_index: int
    params: tuple[RenderParameters, ...]
    start_energy: float
    best_energy: float
    backtracks: int
    time_s: float


@dataclass(frozen=True)
class FitResult:
    """Fitted parameters (one per image) and the energy history."""

    params: tuple[RenderParameters, ...]
    history: tuple[FitEvent, ...]
    stage_times_s: dict[str, float]
    total_time_s: float
    schedule: Schedule
    renderer: str
    stages: tuple[StageEnd, ...] = ()
    traces: int = 0
    """How often the frozen iteration functions were traced (recorded) during this fit."""


@dataclass(frozen=True)
class IdentityVariables:
    """The variables all images share: shape and colour coefficients (std units;
    (S * k,) when per segment).  Fields are ``mi.Float``."""

    shape: object
    color: object


@dataclass(frozen=True)
class ImageVariables:
    """The variables of one image (see :mod:`mitsuface.render.variables` for sizes and units)."""

    expression: object
    rotation: object
    translation: object
    focal: object
    ambient: object
    directed: object
    light: object
    gains: object
    offsets: object
    contrast: object


@dataclass(frozen=True)
class FitVariables:
    """All latent variables of a fit: the shared identity plus one part per image."""

    identity: IdentityVariables
    images: tuple[ImageVariables, ...]

    @staticmethod
    def from_renderer_dicts(dicts: Sequence[dict]) -> "FitVariables":
        """From the renderers' variable dicts (the identity is taken from the first)."""
        ident = IdentityVariables(**{k: dicts[0][k] for k in IDENTITY_KEYS})
        return FitVariables(ident, tuple(ImageVariables(**{k: d[k] for k in IMAGE_KEYS}) for d in dicts))

    def renderer_dict(self, i: int) -> dict:
        """The flat dict of Dr.Jit arrays :class:`~mitsuface.render.face_renderer.FaceRenderer` takes."""
        return {**{k: getattr(self.identity, k) for k in IDENTITY_KEYS},
                **{k: getattr(self.images[i], k) for k in IMAGE_KEYS}}

    def flat(self, free: Sequence[str]) -> dict[str, object]:
        """The free entries by optimiser name (``shape``, ``color``, ``<i>.<key>``)."""
        out = {}
        for key in free:
            if key in IDENTITY_KEYS:
                out[key] = getattr(self.identity, key)
            else:
                for i, im in enumerate(self.images):
                    out[f"{i}.{key}"] = getattr(im, key)
        return out

    def with_flat(self, flat: dict[str, object]) -> "FitVariables":
        """A copy with the named entries replaced (inverse of :meth:`flat`)."""
        ident = dataclasses.replace(self.identity, **{k: v for k, v in flat.items() if k in IDENTITY_KEYS})
        images = []
        for i, im in enumerate(self.images):
            prefix = f"{i}."
            images.append(dataclasses.replace(im, **{k[len(prefix):]: v for k, v in flat.items()
                                                      if k.startswith(prefix)}))
        return FitVariables(ident, tuple(images))


# ------------------------------------------------------------------ helpers
LOD_VERTICES_PER_PIXEL = 0.5
"""Vertices of the mesh a stage renders per pixel of its (square) resolution: at 64 px
about 2,000 of the default model's 9,094 (see :func:`level_of_detail`)."""
_LODS: dict = {}


def level_of_detail(model: MorphableModel, resolution: int) -> MorphableModel:
    """The model whose mesh a stage at ``resolution`` px renders: the full model, or below
    about 100 px a decimated one (:func:`mitsuface.model.decimate.decimated`: a subset of
    the vertices with the same coefficients and landmarks).  Its BVH rebuild and render
    cost a fraction of the full mesh's; at 64 px the two render 0.0075 apart in mean
    absolute sRGB (the image's mean 0.26; 2-spp noise is larger).  ``MITSUFACE_LOD=0``
    turns it off."""
    import os

    from ..model.decimate import decimated

    if os.environ.get("MITSUFACE_LOD", "1").strip().lower() in ("0", "false", "no", "off"):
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


def counting_window(valid: np.ndarray, margin: int = 2) -> tuple[int, int, int, int]:
    """The box ``(x0, y0, width, height)`` of the pixels that can count in E_I (``valid``
    > 0), widened by ``margin`` px: the fit renders only this window (with the default
    face crop about a third of the image: the rest has weight 0 and cost full rays).
    The margin keeps the one-pixel erosion of the coverage (``interior``) exact at the
    window's edge."""
    ys, xs = np.nonzero(np.asarray(valid) > 0)
    H, W = valid.shape
    if not len(xs):
        return (0, 0, W, H)
    x0, y0 = max(0, int(xs.min()) - margin), max(0, int(ys.min()) - margin)
    x1, y1 = min(W, int(xs.max()) + 1 + margin), min(H, int(ys.max()) + 1 + margin)
    return (x0, y0, max(x1 - x0, 1), max(y1 - y0, 1))


def _active_mask(k_total: int, k_active: int | None, n_segments: int):
    m = np.zeros(k_total, np.float32)
    m[: (k_total if k_active is None else min(k_active, k_total))] = 1.0
    return np.tile(m, max(n_segments, 1))


@dataclass(frozen=True, eq=False)
class _View:
    """Per-image constants of one stage (internal).  A Dr.Jit PyTree: the frozen energy
    takes it as an input, so that every array (and the renderer's scene) is traversed;
    the noise levels are Dr.Jit values so that one recording serves every photo."""

    renderer: object
    target: object
    valid: object
    landmarks: tuple | None   # (u, v, weights, vertex ids) Dr.Jit arrays at the stage's resolution
    start: dict
    sigma_image: object       # mi.Float, width 1
    sigma_landmark_px: object  # mi.Float, width 1


@dataclass(frozen=True, eq=False)
class _ExpressionEnergy:
    """The expression prior in Dr.Jit: e'Qe + q'e with Q, q of the ExpressionPrior."""

    inv_var: float
    symmetry: float
    left: object
    right: object
    linear: float
    weight: float

    def __call__(self, e):
        total = sum_of_squares(e) * self.inv_var
        if self.left is not None:
            d = dr.gather(type(e), e, self.left) - dr.gather(type(e), e, self.right)
            total += sum_of_squares(d) * (self.symmetry * self.inv_var)
        if self.linear:
            total += dr.sum(e) * self.linear
        return total * self.weight


def _expression_energy(model: MorphableModel, k: int, stage: Stage, UInt) -> _ExpressionEnergy:
    w = stage.weights
    if not isinstance(model.expressions, Blendshapes):
        return _ExpressionEnergy(1.0, 0.0, None, None, 0.0, w.expression_prior)
    ep = w.expression
    pairs = symmetric_pairs(model.expressions.names[:k])
    left = right = None
    if len(pairs) and ep.symmetry > 0:
        left, right = UInt(pairs[:, 0].astype(np.uint32)), UInt(pairs[:, 1].astype(np.uint32))
    return _ExpressionEnergy(1.0 / ep.std ** 2, ep.symmetry, left, right, ep.sparsity / ep.std,
                             w.expression_prior)


def _bounds(key: str, model: MorphableModel, stage: Stage) -> tuple[float, float]:
    if key == "expression":
        if isinstance(model.expressions, Blendshapes):
            return stage.weights.expression.bounds
        return (-math.inf, math.inf)
    return BOUNDS[key]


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


# ------------------------------------------------------------------ energy
@dataclass(frozen=True)
class _EnergyConfig:
    """The Python constants of a stage's energy (hashable: a frozen function keys its
    recordings on them, so one recording serves every fit with the same schedule)."""

    free: tuple
    image_pixels: float
    robust_scale: float
    sigma_rho: tuple          # ((key, sigma), ...) of the free rendering variables
    shape_prior: float
    color_prior: float
    spp_grad: int | None
    landmarks: bool
    light_chroma: float       # σ of the light chroma prior; 0: off (or the ambient is not free)

    @staticmethod
    def of(stage: Stage) -> "_EnergyConfig":
        w = stage.weights
        rho = tuple((k, float(w.sigma_rho[k])) for k in RHO_KEYS if k in stage.free and k in w.sigma_rho)
        chroma = float(w.sigma_light_chroma) if "ambient" in stage.free else 0.0
        return _EnergyConfig(tuple(stage.free), float(w.image_pixels), float(w.robust_scale), rho,
                             float(w.shape_prior), float(w.color_prior), stage.spp_grad, bool(stage.landmarks),
                             chroma)


def _masked(x: FitVariables, ti: int, masks: dict) -> dict:
    """Image ``ti``'s renderer variables; inactive components keep their values and get no gradient."""
    v = x.renderer_dict(ti)
    for key in ("shape", "color", "expression"):
        val = v[key]
        v[key] = dr.detach(val) + (val - dr.detach(val)) * masks[key]
    return v


def write_views(views: Sequence[_View], x: FitVariables, masks: dict, keys) -> tuple:
    """Write the variables ``keys`` of every image into its scene (outside the frozen
    energy: a new mesh needs Embree's BVH rebuilt on the host).

    Returns:
        Per image, the camera-frame vertex positions (mm) when the geometry was written, else None.
    """
    return tuple(vw.renderer.update(_masked(x, ti, masks), keys) for ti, vw in enumerate(views))


def assemble_energy(views: Sequence[_View], x: FitVariables, points: Sequence, cfg: _EnergyConfig,
                    masks: dict, expr_energy: "_ExpressionEnergy", seeds: Sequence):
    """The energy of one iteration (one render per image, of the scenes :func:`write_views`
    left) and its named terms.

    Args:
        points: per image, its vertex positions (mm, camera frame) for the landmark term.
        seeds: per image, the sampler seed (``mi.UInt32`` inside a frozen function).
    Returns:
        (total, terms): Dr.Jit Floats of width 1; ``terms`` by name (``image0``,
        ``landmarks0``, ``expression_prior0``, ``rho_<key>0``, ``light_chroma0``, ``shape_prior``,
        ``color_prior``).
    """
    terms: dict[str, object] = {}
    n_seg = views[0].renderer.n_segments
    for ti, vw in enumerate(views):
        v = _masked(x, ti, masks)
        img = vw.renderer.render_written(v, seed=seeds[ti], spp_grad=cfg.spp_grad)
        weight = img.interior * vw.valid
        terms[f"image{ti}"] = (robust_image_error(img.rgb, vw.target, weight, vw.sigma_image * cfg.robust_scale)
                               * cfg.image_pixels / dr.square(vw.sigma_image))
        if vw.landmarks is not None and cfg.landmarks:
            lu, lv, lw, ids = vw.landmarks
            u, vv = vw.renderer.projected_vertices(v, ids, points=points[ti])
            terms[f"landmarks{ti}"] = landmark_error(u, vv, lu, lv, lw) / dr.square(vw.sigma_landmark_px)
        if "expression" in cfg.free:
            terms[f"expression_prior{ti}"] = expr_energy(v["expression"])
        for key, sigma in cfg.sigma_rho:
            terms[f"rho_{key}{ti}"] = rho_prior(v[key], vw.start[key], sigma)
        if cfg.light_chroma > 0:
            terms[f"light_chroma{ti}"] = light_chroma_prior(v["ambient"], v["directed"], cfg.light_chroma)
    # per-segment coefficients: the prior is averaged over the segments, so that equal
    # coefficients in every segment cost what the global face costs
    seg_norm = 1.0 / max(n_seg, 1)
    terms["shape_prior"] = sum_of_squares(x.identity.shape * masks["shape"]) * (cfg.shape_prior * seg_norm)
    terms["color_prior"] = sum_of_squares(x.identity.color * masks["color"]) * (cfg.color_prior * seg_norm)
    total = None
    for t in terms.values():
        total = t if total is None else total + t
    return total, terms


def _energy_and_backward(views, x, points, cfg, masks, expr_energy, seeds):
    """One iteration's energy, its gradient (``dr.backward``) and the terms as one array
    ``[total, term_0, term_1, ...]`` (one host read per iteration, when it is read)."""
    total, terms = assemble_energy(views, x, points, cfg, masks, expr_energy, seeds)
    dr.backward(total)
    return total, dr.concat([total] + list(terms.values()))


# ------------------------------------------------------------------ the step
@dataclass(frozen=True)
class _StepConfig:
    """The Python constants of a stage's step (hashable, see :class:`_EnergyConfig`)."""

    learning_rates: tuple     # ((optimiser name, lr), ...)
    rise_tolerance: float | None
    beta_1: float = 0.9
    beta_2: float = 0.999
    epsilon: float = 1e-8


@dataclass
class _StepState:
    """Adam's state and the stage's bookkeeping, all on the Dr.Jit side (a PyTree).

    ``x``, ``m``, ``s``, ``best_x``, ``lo``, ``hi``: dicts by optimiser name; ``t``, ``best_e``,
    ``lr_scale``, ``failures``, ``backtracks``: Floats of width 1.
    """

    x: dict
    m: dict
    s: dict
    t: object
    best_x: dict
    best_e: object
    lr_scale: object
    failures: object
    backtracks: object
    lo: dict
    hi: dict


def adam_direction(g, m, s, t, beta_1: float, beta_2: float, epsilon: float):
    """Adam's moments and bias-corrected direction (Kingma & Ba 2015) for gradient ``g``.

    Returns:
        (m, s, direction): the new first and second moments and ``m̂ / (sqrt(ŝ) + ε)``
        (in the ε² form of Dr.Jit's own Adam) for step number ``t`` (>= 1).
    """
    m = beta_1 * m + (1.0 - beta_1) * g
    s = beta_2 * s + (1.0 - beta_2) * dr.square(g)
    corr = dr.sqrt(1.0 - dr.power(beta_2, t)) / (1.0 - dr.power(beta_1, t))
    return m, s, m * dr.rsqrt(s + epsilon * epsilon) * corr


def _step(st: _StepState, grads: dict, energy, lr_factor, cfg: _StepConfig) -> _StepState:
    """One guarded Adam step, decided on the device (no host read):

    * keep the state if it has the lowest energy so far;
    * energy or a gradient not finite, or (with ``rise_tolerance``) an energy that far above
      the best: restore the best state, reset the moments, halve the learning rates
      (counted in ``failures`` or ``backtracks``);
    * else step with learning rate ``lr · lr_scale · lr_factor`` and clamp to the bounds.
    """
    finite = dr.isfinite(energy)
    for g in grads.values():
        finite &= dr.all(dr.isfinite(g))
    improved = finite & (energy < st.best_e)
    rise = dr.zeros(type(finite), 1)
    if cfg.rise_tolerance is not None:
        rise = finite & ~improved & (energy > st.best_e * (1.0 + cfg.rise_tolerance))
    ok = finite & ~rise
    best_x = {k: dr.select(improved, st.x[k], st.best_x[k]) for k in st.x}
    t = st.t + 1.0
    lrs = dict(cfg.learning_rates)
    x, m, s = {}, {}, {}
    for k in st.x:
        mk, sk, d = adam_direction(grads[k], st.m[k], st.s[k], t, cfg.beta_1, cfg.beta_2, cfg.epsilon)
        new = dr.clip(st.x[k] - d * (lrs[k] * st.lr_scale * lr_factor), st.lo[k], st.hi[k])
        x[k] = dr.select(ok, new, best_x[k])
        m[k] = dr.select(ok, mk, 0.0)
        s[k] = dr.select(ok, sk, 0.0)
    return _StepState(x, m, s, dr.select(ok, t, 0.0), best_x, dr.select(improved, energy, st.best_e),
                      dr.select(ok, st.lr_scale, st.lr_scale * 0.5), st.failures + dr.select(finite, 0.0, 1.0),
                      st.backtracks + dr.select(rise, 1.0, 0.0), st.lo, st.hi)


# ------------------------------------------------------------------ frozen functions
FREEZE_LIMIT = 64
"""Recordings kept per frozen function (least recently used dropped): a default fit makes
about 10 (two per stage: Mitsuba discards the first, which allocates the film)."""

def _scene_serials(views, *args, **kwargs):
    """The frozen energy's extra key: a recording is replayed only on the scenes it was
    traced with (Mitsuba allocates a film's image block inside the first render of a
    scene, and kernels bake the image size; replaying on a new scene crashed)."""
    return tuple(vw.renderer.serial for vw in views)


_FROZEN_ENERGY = dr.freeze(_energy_and_backward, limit=FREEZE_LIMIT, auto_opaque=False, state_fn=_scene_serials,
                           warn_after=1 << 30)
_FROZEN_STEP = dr.freeze(_step, limit=FREEZE_LIMIT, auto_opaque=False, warn_after=1 << 30)


def freezing_enabled() -> bool:
    """Whether :func:`fit` runs its iterations as frozen functions (``MITSUFACE_FREEZE=0``
    turns it off, e.g. to compare; the results agree to float rounding)."""
    import os

    return os.environ.get("MITSUFACE_FREEZE", "1").strip().lower() not in ("0", "false", "no", "off")


def frozen_recordings() -> int:
    """How often the frozen energy and step were traced so far in this process."""
    return int(_FROZEN_ENERGY.n_recordings) + int(_FROZEN_STEP.n_recordings)


def _owned(x):
    """A copy of ``x`` in memory Dr.Jit allocated (arrays made from numpy may map its
    memory; a change of its alignment between calls makes a frozen function re-trace)."""
    y = x + dr.opaque(type(x), 0, 1) if dr.width(x) else x
    dr.eval(y)
    return y


# ------------------------------------------------------------------ one stage
def _prepare_views(model, targets, state, stage, renderers, renderer_name):
    from ..render.face_renderer import GEOMETRY_KEYS, FaceRenderer, RenderSettings

    views, dicts = [], []
    for ti, (tgt, p) in enumerate(zip(targets, state)):
        cam = tgt.camera.at_longer_side(stage.resolution)
        img = resize_image(tgt.image, cam.width_px, cam.height_px)
        valid = (np.ones(img.shape[:2], np.float32) if tgt.valid is None
                 else resize_image(tgt.valid.astype(np.float32), cam.width_px, cam.height_px))
        window = counting_window(valid)
        # the decimated mesh only where it saves the BVH rebuilds: with the geometry fixed
        # it saves little, and the light stage's estimate on it cost 0.2 dB of PSNR
        mesh_model = (level_of_detail(model, stage.resolution) if set(stage.free) & GEOMETRY_KEYS
                      else model)
        key = (ti, cam.width_px, cam.height_px, stage.spp, stage.segmented, window, mesh_model.n_vertices)
        if key not in renderers:
            renderers[key] = FaceRenderer(mesh_model, cam, RenderSettings(
                renderer=renderer_name, integrator="direct", spp=stage.spp, segmented=stage.segmented, crop=window))
        r = renderers[key]
        r.set_material(p)
        img, valid = r.to_window(img), r.to_window(valid)
        v = r.variables(p)
        Float = type(v["shape"])
        UInt = dr.uint32_array_t(Float)
        s = cam.width_px / tgt.camera.width_px
        w = stage.weights
        depth = max(abs(float(p.pose.translation_mm[2])), 1.0)
        sigma_lm = (w.sigma_landmark_px * s if w.sigma_landmark_px is not None
                    else w.sigma_landmark_mm * p.camera.focal_px * s / depth)
        lms = None
        if tgt.landmarks is not None and stage.landmarks and model.has_ibug68:
            lm = np.asarray(tgt.landmarks, np.float64) * s
            lw = w.landmark_weights()
            lms = (_owned(Float(lm[:, 0])), _owned(Float(lm[:, 1])), _owned(Float(lw)),
                   UInt(np.asarray(mesh_model.ibug68, np.uint32)))
        sigma_i = w.sigma_image
        if w.adaptive_sigma or w.occlusion_threshold:
            with dr.suspend_grad():
                out = r.render(v, seed=mix_seed(ti, 7919), spp=max(stage.spp, 4))
                rgb = out.numpy_rgb().reshape(-1, 3)
                wgt = out.interior.numpy() * valid.reshape(-1)
            if w.adaptive_sigma:
                sigma_i = _robust_sigma(rgb, img.reshape(-1, 3), wgt, w.sigma_image)
            if w.occlusion_threshold:
                valid = valid * occlusion_mask(rgb, img.reshape(-1, 3), sigma_i, w.occlusion_threshold,
                                               wgt).reshape(valid.shape)
        if w.albedo_ratio_px:
            img = _divide_smooth_albedo(r, v, img, valid, ti,
                                       w.albedo_ratio_px * max(cam.width_px, cam.height_px) / 256.0)
        target_px = r.image_to_pixels(img)
        valid_px = _owned(r.mask_to_pixels(valid))
        start = {k: _owned(Float(np.array(v[k].numpy()))) for k in v}
        views.append(_View(r, type(target_px)(*[_owned(c) for c in target_px]), valid_px, lms, start,
                           _owned(Float(sigma_i)), _owned(Float(sigma_lm))))
        dicts.append({k: _owned(Float(np.array(v[k].numpy()))) for k in v})
    return views, FitVariables.from_renderer_dicts(dicts)


ALBEDO_RATIO_SPP = 16
"""Samples per pixel of the render the smooth albedo ratio is estimated against."""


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


def _lr_factor(stage: Stage, it: int) -> float:
    """Linear warm-up over ``stage.warmup`` iterations, then half a cosine down to ``stage.final_lr``."""
    if stage.warmup and it < stage.warmup:
        return (it + 1) / stage.warmup
    span = max(stage.iterations - 1 - stage.warmup, 1)
    t = min(max(it - stage.warmup, 0) / span, 1.0)
    return stage.final_lr + (1.0 - stage.final_lr) * 0.5 * (1.0 + math.cos(math.pi * t))


def _stage_terms(model, views, stage: Stage, Float):
    """The stage's active-component masks and its expression prior (Dr.Jit)."""
    n_seg = views[0].renderer.n_segments
    sizes = views[0].renderer.dm.sizes
    masks = {"shape": _owned(Float(_active_mask(sizes["shape"], stage.n_shape, n_seg))),
             "color": _owned(Float(_active_mask(sizes["color"], stage.n_color, n_seg))),
             "expression": _owned(Float(_active_mask(sizes["expression"], stage.n_expression, 0)))}
    return masks, _expression_energy(model, sizes["expression"], stage, dr.uint32_array_t(Float))


def _sampler_seeds(seed_base: int, iteration: int, n_views: int) -> list[int]:
    """Iteration ``iteration``'s sampler seed of each image: distinct across iterations and images."""
    return [seed_base + iteration * n_views + ti for ti in range(n_views)]


def _iteration_energy(energy_fn, views, x0: FitVariables, leaves: dict, masks: dict, keys, points,
                      cfg: _EnergyConfig, expr_energy, seed_base: int, it: int):
    """One iteration up to its gradient: the variables ``keys`` of ``x0`` with ``leaves``
    (made differentiable here) written into the scenes, then ``energy_fn`` (the frozen or
    eager :func:`_energy_and_backward`) with iteration ``it``'s sampler seeds.

    Args:
        points: per image, the vertex positions to use where this iteration does not write
            the geometry.
    Returns:
        (total, terms vector, points).
    """
    for v in leaves.values():
        dr.enable_grad(v)
    x = x0.with_flat(leaves)
    written = write_views(views, x, masks, keys)
    points = tuple(p if p is not None else q for p, q in zip(written, points))
    UInt = dr.uint32_array_t(type(x0.identity.shape))
    seeds = tuple(dr.opaque(UInt, sd) for sd in _sampler_seeds(seed_base, it, len(views)))
    total, tv = energy_fn(tuple(views), x, points, cfg, masks, expr_energy, seeds)
    return total, tv, points


FLUSH_EVERY = 10
"""Iterations between host reads of the energies (for the callback and the NaN check)."""


def _run_stage(model, views, x0: FitVariables, stage: Stage, si: int, seed: int, callback, t_start,
               history, *, freeze: bool = True) -> tuple[FitVariables, float, float, int]:
    """Adam over the stage's free variables with warm-up, guards and keep-the-best.

    Each iteration: the free variables are written into the scenes (:func:`write_views`;
    the mesh and its BVH only when the geometry is free), then one call renders every
    image, evaluates the energy and back-propagates (:func:`_energy_and_backward`), and
    one call takes the guarded step (:func:`_step`).  With ``freeze`` both calls are
    ``dr.freeze`` functions: traced on a stage's first iterations, replayed after.  The
    energies are read every :data:`FLUSH_EVERY` iterations.
    """
    from ..render.face_renderer import VARIABLE_WRITES

    Float = type(x0.identity.shape)
    masks, expr_energy = _stage_terms(model, views, stage, Float)
    cfg = _EnergyConfig.of(stage)
    flat0 = x0.flat(stage.free)
    lo, hi, lrs = {}, {}, []
    for name, val in flat0.items():
        key = name.split(".")[-1]
        if key == "focal":
            f0 = float(x0.images[int(name.split(".")[0])].focal.numpy()[0])
            b = (0.2 * f0, 5.0 * f0)
        else:
            b = _bounds(key, model, stage)
        lo[name], hi[name] = _owned(Float(b[0])), _owned(Float(b[1]))
        lrs.append((name, stage.learning_rate(key)))
    step_cfg = _StepConfig(tuple(lrs), stage.rise_tolerance)

    def zeros_like(v):
        return _owned(dr.zeros(Float, dr.width(v)))

    st = _StepState({k: _owned(v) for k, v in flat0.items()}, {k: zeros_like(v) for k, v in flat0.items()},
                    {k: zeros_like(v) for k, v in flat0.items()}, _owned(Float(0.0)),
                    {k: _owned(v) for k, v in flat0.items()}, _owned(Float(math.inf)), _owned(Float(1.0)),
                    _owned(Float(0.0)), _owned(Float(0.0)), lo, hi)
    energy_fn = _FROZEN_ENERGY if freeze else _energy_and_backward
    step_fn = _FROZEN_STEP if freeze else _step
    seed_base = mix_seed(seed, si)
    keys_free = frozenset(stage.free) & VARIABLE_WRITES
    names = list(_term_names(views, cfg))  # (the energy returns only the terms' values)
    points = (None,) * len(views)
    pending: list = []
    start_e = None

    def flush():
        nonlocal start_e
        for it, tv, elapsed in pending:
            vals = tv.numpy()
            energy = float(vals[0])
            if not (math.isfinite(energy) and np.all(np.isfinite(vals))):
                continue
            if start_e is None:
                start_e = energy
            history.append(FitEvent(stage.name, si, it, stage.iterations, energy,
                                    dict(zip(names, (float(t) for t in vals[1:]))), elapsed))
            if callback is not None:
                callback(history[-1])
        pending.clear()
        failures = float(st.failures.numpy()[0])
        if failures >= MAX_NAN_RETRIES or (failures > 0 and not math.isfinite(float(st.best_e.numpy()[0]))):
            raise FitDivergedError(f"stage {stage.name!r}: the energy or its gradient was NaN/inf {failures:.0f} times "
                                   "(each time the best state was restored and the learning rates halved); "
                                   "try smaller learning rates")

    for it in range(stage.iterations):
        leaves = {k: dr.detach(v) for k, v in st.x.items()}
        total, tv, points = _iteration_energy(energy_fn, views, x0, leaves, masks,
                                              VARIABLE_WRITES if it == 0 else keys_free, points, cfg,
                                              expr_energy, seed_base, it)
        grads = {k: dr.grad(v) for k, v in leaves.items()}
        dr.make_opaque(grads)  # (a gradient that is a literal changes the recording's key)
        st = step_fn(st, grads, dr.detach(total), dr.opaque(Float, _lr_factor(stage, it)), step_cfg)
        if not freeze:  # (a frozen function's outputs are evaluated)
            dr.eval(tv, st)
        pending.append((it, tv, time.perf_counter() - t_start))
        if len(pending) >= FLUSH_EVERY:
            flush()
    flush()
    best_e = float(st.best_e.numpy()[0])
    x = x0.with_flat({k: dr.detach(v) for k, v in st.best_x.items()})
    return x, (start_e if start_e is not None else math.nan), best_e, int(st.backtracks.numpy()[0])


def _term_names(views, cfg: _EnergyConfig):
    """The names of :func:`assemble_energy`'s terms, in its order."""
    for ti, vw in enumerate(views):
        yield f"image{ti}"
        if vw.landmarks is not None and cfg.landmarks:
            yield f"landmarks{ti}"
        if "expression" in cfg.free:
            yield f"expression_prior{ti}"
        for key, _ in cfg.sigma_rho:
            yield f"rho_{key}{ti}"
        if cfg.light_chroma > 0:
            yield f"light_chroma{ti}"
    yield "shape_prior"
    yield "color_prior"


def stage_energy(model: MorphableModel, targets: Sequence[FitTarget], params: Sequence[RenderParameters],
                 stage: Stage, *, renderer: str = "pbr", seed: int = 0):
    """The energy a stage minimises, as a function, for inspection and gradient checks.

    Returns:
        (x0, energy): the stage's starting :class:`FitVariables` for ``params`` and
        ``energy(x, iteration=0) -> (total, terms)`` (Dr.Jit Floats; differentiable in
        every entry of ``x``), exactly as :func:`fit` evaluates it in that stage (unfrozen).
    """
    from ..render.face_renderer import VARIABLE_WRITES

    views, x0 = _prepare_views(model, targets, tuple(params), stage, {}, renderer)
    masks, expr_energy = _stage_terms(model, views, stage, type(x0.identity.shape))
    cfg = _EnergyConfig.of(stage)
    base = mix_seed(seed, 0)

    def energy(x: FitVariables, iteration: int = 0):
        points = write_views(views, x, masks, VARIABLE_WRITES)
        seeds = _sampler_seeds(base, iteration, len(views))
        return assemble_energy(views, x, points, cfg, masks, expr_energy, seeds)

    return x0, energy


def stage_gradient(model: MorphableModel, targets: Sequence[FitTarget], params: Sequence[RenderParameters],
                   stage: Stage, *, renderer: str = "pbr", seed: int = 0, freeze: bool = True,
                   renderers: dict | None = None):
    """One iteration of a stage exactly as :func:`fit` runs it, frozen or not, for checks.

    Returns:
        (x0, evaluate): the stage's free variables at ``params`` (numpy, by optimiser name)
        and ``evaluate(values, iteration) -> (energy, terms, gradients)``: the energy and
        its terms (floats) and the gradient of every free variable (numpy) at ``values``
        (numpy arrays by optimiser name), with the iteration's sampler seeds.  Each call
        of a frozen ``evaluate`` builds nothing anew, so calls after the first two replay.
        ``renderers``: a cache shared between calls, as :func:`fit` shares it between stages
        (same image size and samples: the same scene).
    """
    from ..render.face_renderer import VARIABLE_WRITES

    views, x0 = _prepare_views(model, targets, tuple(params), stage, {} if renderers is None else renderers,
                               renderer)
    Float = type(x0.identity.shape)
    masks, expr_energy = _stage_terms(model, views, stage, Float)
    cfg = _EnergyConfig.of(stage)
    energy_fn = _FROZEN_ENERGY if freeze else _energy_and_backward
    seed_base = mix_seed(seed, 0)
    names = list(_term_names(views, cfg))

    def evaluate(values: dict, iteration: int = 0):
        leaves = {k: _owned(Float(np.asarray(v, np.float32))) for k, v in values.items()}
        total, tv, _ = _iteration_energy(energy_fn, views, x0, leaves, masks, VARIABLE_WRITES,
                                         (None,) * len(views), cfg, expr_energy, seed_base, iteration)
        vals = tv.numpy()
        return float(vals[0]), dict(zip(names, map(float, vals[1:]))), {k: np.array(dr.grad(v).numpy())
                                                                          for k, v in leaves.items()}

    return {k: np.array(v.numpy()) for k, v in x0.flat(stage.free).items()}, evaluate


# ------------------------------------------------------------------ the loop
def fit(model: MorphableModel, targets: Sequence[FitTarget], initial: Sequence[RenderParameters],
        schedule: Schedule, *, renderer: str = "pbr", seed: int = 0,
        callback: Callable[[FitEvent], None] | None = None,
        on_stage_end: Callable[[StageEnd], None] | None = None, freeze: bool | None = None) -> FitResult:
    """Fit the model to the images.

    Args:
        model: the morphable model.
        targets: one or more images of the same person.
        initial: starting parameters per image (e.g. from the landmark fit).
        schedule: the stages.
        renderer: ``"pbr"`` or ``"phong"``.
        seed: seed of the Monte Carlo renders (any integer; mixed by :func:`mix_seed`).
        callback: receives a :class:`FitEvent` per iteration (in batches of
            :data:`FLUSH_EVERY`: the energies are read from the device that often).
        on_stage_end: receives a :class:`StageEnd` after each stage.
        freeze: run the iterations as Dr.Jit frozen functions (default:
            :func:`freezing_enabled`).
    Returns:
        A :class:`FitResult`.
    Raises:
        FitDivergedError: the energy stayed NaN/inf after retries.
    """
    if len(targets) != len(initial) or not targets:
        raise ValueError(f"{len(targets)} images but {len(initial)} initial parameter sets")
    seen_segmented = False
    for st in schedule.stages:
        if seen_segmented and not st.segmented:
            raise ValueError(f"stage {st.name!r}: unsegmented stages cannot follow a segmented one")
        seen_segmented |= st.segmented
    if seen_segmented and model.segments is None:
        raise ValueError("the schedule has a segmented stage but the model has no segments")
    freeze = freezing_enabled() if freeze is None else bool(freeze)

    state = tuple(p.replace(model_id=model.id) for p in initial)
    history: list[FitEvent] = []
    ends: list[StageEnd] = []
    stage_times: dict[str, float] = {}
    t_start = time.perf_counter()
    renderers: dict[tuple, object] = {}
    traces0 = frozen_recordings()
    try:
        for si, stage in enumerate(schedule.stages):
            t_stage = time.perf_counter()
            views, x0 = _prepare_views(model, targets, state, stage, renderers, renderer)
            x, e0, e_best, backtracks = _run_stage(model, views, x0, stage, si, seed, callback, t_start, history,
                                                   freeze=freeze)
            state = tuple(vw.renderer.parameters(x.renderer_dict(ti), base)
                          for ti, (vw, base) in enumerate(zip(views, state)))
            stage_times[stage.name] = time.perf_counter() - t_stage
            end = StageEnd(stage, si, state, e0, e_best, backtracks, stage_times[stage.name])
            ends.append(end)
            if on_stage_end is not None:
                on_stage_end(end)
        traces = frozen_recordings() - traces0 if freeze else 0
    finally:
        # the energy's recordings are keyed on this fit's scenes and serve no later fit;
        # each holds about 0.5 MB (measured: +5 MB per fit without this, flat with it)
        _FROZEN_ENERGY.frozen.clear()
    return FitResult(state, tuple(history), stage_times, time.perf_counter() - t_start, schedule, renderer,
                     tuple(ends), traces)
