"""The coarse-to-fine fitting schedule, as data (paper section 4).

A :class:`Schedule` is a tuple of :class:`Stage` values.  Each stage says which latent
variables are free, how many principal components are active, the image resolution and
samples per pixel, the iteration count, the learning rates and the energy weights.  The
optimisation loop (:mod:`mitsuface.fit.loop`) reads them; it has no constants of its own.

The default follows the paper: first low resolution and the first components with all
rendering parameters free; then more components at a higher resolution; finally the
rendering parameters rho fixed and the coefficients of each segment fitted on their own.

Schedules can be written as TOML (``--schedule FILE.toml``)::

    [[stage]]
    name = "coarse"
    iterations = 60
    resolution = 64
    free = ["shape", "expression", "rotation", "translation", "ambient", "directed"]
    n_shape = 10
    [stage.learning_rates]
    shape = 0.05
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping, Sequence

import numpy as np

from ..io.errors import InputFileError
from ..model.expressions import ExpressionPrior
from ..render.variables import VARIABLE_KEYS, VARIABLES
from .landmark_fit import BROW_SIGMA_FACTOR, JAW_SIGMA_FACTOR, LANDMARK_SIGMA_MM, NASION_SIGMA_FACTOR, group_weights
from .uncertainty import IMAGE_SHAPE_VARIANCE

_EP = ExpressionPrior()

LIGHT_CHROMA_SIGMA = 0.1
"""σ of :func:`~mitsuface.fit.energy.light_chroma_prior` (chromaticity units: a channel over
the mean of the three).  The benchmark's lights differ from their ambient by up to 0.17
(``scripts/bench_real.py``'s warm yaw+30 light), which costs ~5 against an image term of
~200; the bundled photo's fit without it had a green ambient 1.4 away from its light (a cost of 193)."""

__all__ = ["EnergyWeights", "Stage", "Schedule", "default_schedule", "quick_schedule",
           "load_schedule", "FREE_KEYS", "DEFAULT_LEARNING_RATES"]

FREE_KEYS = VARIABLE_KEYS
"""The variables a stage may free (:data:`~mitsuface.render.variables.VARIABLES`, in its order)."""

DEFAULT_LEARNING_RATES: Mapping[str, float] = MappingProxyType({v.name: v.learning_rate for v in VARIABLES})
"""Adam step sizes per variable (units of each variable, e.g. rad, mm, px), from
:data:`~mitsuface.render.variables.VARIABLES`."""


@dataclass(frozen=True)
class EnergyWeights:
    """Weights of E = w_I E_I + E_prior + Σ (ρ - ρ̄)² / σ_ρ² + E_F / σ_F² (paper eq. 5-6).

    Attributes:
        sigma_image: σ_I, standard deviation of the image noise (linear RGB units); with
            ``adaptive_sigma`` its lower bound.
        image_pixels: n_eff, how many independent pixels E_I counts: E_I is the mean
            (robust) squared error over the face's pixels times n_eff, so the balance
            against the prior does not change with the resolution of the stage.  200:
            the residual of a real face is texture the model lacks, correlated over many
            pixels; with 400 the image term outweighed the shape prior and the landmarks
            and the real scan's NoW error rose from 1.03 to 2.7 mm (``scripts/bench_real.py``);
            100 and 200 score alike there (mean over 4 views 1.09 mm), and 200 recovers
            synthetic shapes better (``scripts/bench_fit.py``: 2.72 against 2.89 mm).
        adaptive_sigma: estimate σ_I at the start of each stage from the residual of the
            current fit (robustly: 1.4826 x the median absolute RGB residual), so that what
            the model cannot explain (the real skin's texture, hair, stubble, glasses, cast
            shadows) sets the noise level instead of the sensor noise.  Measured on the real
            scan (``scripts/bench_real.py``): with σ_I = 0.05 fixed the image term outweighed
            the priors ~10:1 and the shape left the landmark fit for a worse one.
        robust_scale: the per-pixel error is Cauchy's ρ(r) = c² log(1 + r²/c²) with
            c = ``robust_scale`` σ_I, quadratic for small residuals and logarithmic for
            outliers (occluders, specular highlights, eyebrows the colour model lacks).
        occlusion_threshold: pixels the stage's starting state misses by more than this
            many σ_I leave E_I for the stage (:func:`~mitsuface.fit.views.occlusion_mask`;
            0 keeps every pixel).
        sigma_landmark_mm: σ_F in millimetres on the face, converted to pixels at the
            face's depth (the landmark fit's :data:`~mitsuface.fit.landmark_fit.LANDMARK_SIGMA_MM`).
        sigma_landmark_px: if set, σ_F in pixels of the *input* image instead.
        jaw_landmark_weight: relative weight of the 17 jaw-contour landmarks (an outline,
            placed least consistently; 1 / :data:`~mitsuface.fit.landmark_fit.JAW_SIGMA_FACTOR`²).
        brow_landmark_weight, nasion_landmark_weight: the same for the 10 eyebrow landmarks
            and the nose bridge's top (1 / :data:`~mitsuface.fit.landmark_fit.BROW_SIGMA_FACTOR`²,
            1 / :data:`~mitsuface.fit.landmark_fit.NASION_SIGMA_FACTOR`²), as in the landmark fit.
        shape_prior, color_prior, expression_prior: multipliers of the priors (1 = the paper's Σ c²
            for shape and colour; the :class:`~mitsuface.model.expressions.ExpressionPrior`).
        expression_std, expression_symmetry, expression_sparsity: that expression prior.
        sigma_rho: σ_ρ per rendering variable, around the stage's starting values ρ̄.
            Offsets 0.02 (a black level): with 0.1 the bundled photo's fit added a red
            offset of 0.13 everywhere, which its texture then subtracted from the dark hair
            (cyan streaks) and its relit shadows lacked.
        sigma_light_chroma: σ of the ambient light's chromaticity around the directed
            light's (:func:`~mitsuface.fit.energy.light_chroma_prior`), in stages that free
            the ambient light; 0 leaves the ambient's colour free.
        albedo_ratio_px: if > 0, at the stage's start the photo's smooth albedo that the
            colour model lacks (stubble, brows, blotches) is estimated as the Gaussian-
            smoothed log ratio of photo and starting render, with this σ in pixels of a
            256-px stage (scaled with the stage's resolution), and divided out of the photo
            for the stage (:mod:`mitsuface.fit.albedo_ratio`), so that the shape follows the
            shading rather than the texture.  0: the photo as it is.
    """

    sigma_image: float = 0.05
    image_pixels: float = 200.0
    adaptive_sigma: bool = True
    robust_scale: float = 1.0
    occlusion_threshold: float = 3.0
    sigma_landmark_mm: float = LANDMARK_SIGMA_MM
    sigma_landmark_px: float | None = None
    jaw_landmark_weight: float = 1.0 / JAW_SIGMA_FACTOR ** 2
    brow_landmark_weight: float = 1.0 / BROW_SIGMA_FACTOR ** 2
    nasion_landmark_weight: float = 1.0 / NASION_SIGMA_FACTOR ** 2
    shape_prior: float = 1.0
    color_prior: float = 1.0
    expression_prior: float = 1.0
    expression_std: float = _EP.std
    expression_symmetry: float = _EP.symmetry
    expression_sparsity: float = _EP.sparsity
    sigma_rho: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({
        "gains": 0.5, "offsets": 0.02, "contrast": 0.5, "ambient": 2.0, "directed": 4.0}))
    sigma_light_chroma: float = LIGHT_CHROMA_SIGMA
    albedo_ratio_px: float = 0.0

    def __post_init__(self) -> None:
        for k in ("sigma_image", "image_pixels", "sigma_landmark_mm", "robust_scale", "expression_std"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ValueError(f"EnergyWeights.{k} must be a number > 0, got {v!r}")
        if self.sigma_landmark_px is not None and not self.sigma_landmark_px > 0:
            raise ValueError(f"EnergyWeights.sigma_landmark_px must be > 0, got {self.sigma_landmark_px!r}")
        for k in ("occlusion_threshold", "albedo_ratio_px", "sigma_light_chroma", "jaw_landmark_weight",
                  "brow_landmark_weight", "nasion_landmark_weight", "shape_prior", "color_prior", "expression_prior",
                  "expression_symmetry", "expression_sparsity"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0:
                raise ValueError(f"EnergyWeights.{k} must be a number >= 0, got {v!r}")
        object.__setattr__(self, "sigma_rho", MappingProxyType(dict(self.sigma_rho)))

    def landmark_weights(self) -> np.ndarray:
        """(68,) relative weights of the landmarks in E_F (the jaw, brow and nose-bridge-top
        weights; 1 elsewhere), as :func:`~mitsuface.fit.landmark_fit.definition_weights`."""
        return group_weights(self.jaw_landmark_weight, self.brow_landmark_weight,
                             self.nasion_landmark_weight).astype(np.float32)

    @property
    def expression(self) -> ExpressionPrior:
        """The expression prior (shared with the landmark fit)."""
        return ExpressionPrior(self.expression_std, self.expression_symmetry, self.expression_sparsity)


@dataclass(frozen=True)
class Stage:
    """One stage of the schedule.

    Attributes:
        name: shown in progress and the report.
        iterations: Adam steps.
        resolution: longer image side in pixels of this stage's renders.
        spp: samples per pixel of the primal render.
        spp_grad: samples per pixel of the gradient pass (``None``: ``spp``).
        free: latent variables optimised in this stage (the others stay fixed).
        n_shape, n_color, n_expression: active components (the rest are held at 0 or
            their current values); ``None`` = all the renderer carries.
        segmented: fit the coefficients of each segment on their own (paper: last stage).
        landmarks: include the landmark term E_F.
        learning_rates: overrides of :data:`DEFAULT_LEARNING_RATES`.
        weights: the energy weights.
        warmup: the learning rates ramp up linearly over this many iterations (Adam's first
            steps move every variable by its full learning rate, whatever its gradient;
            at a stage's start that overshot and the stage's energy climbed).  Measured with
            ``scripts/bench_fit.py`` (10 faces): 12 stages of 50 rose more than 10 % above
            their start with a warm-up of 5, none with 12 (and shape 2.60 against 2.72 mm).
        final_lr: after the warm-up the learning rates decay (half a cosine) to this
            fraction of their value at the stage's last iteration, so that the energy
            settles instead of jittering at the size of the last steps.
        rise_tolerance: if set, when the energy exceeds the stage's best by this fraction
            the step backtracks: the best state is restored, Adam's moments are reset and
            the learning rates halved.  Off by default: measured on the two-view test fit
            (``tests/test_fit.py``) its halvings in Adam's noisy first iterations stalled
            the fit (shape error 1.9 mm against 1.0 mm without).
        shape_gate: if set (g > 0), at the stage's start the shape keeps the image's move
            only where the landmarks leave it free: the photometric fit's shape is combined
            with the landmark fit's posterior, taking the image's estimate of each
            coefficient to have variance g (prior units;
            :func:`~mitsuface.fit.uncertainty.gate_shape`).  The default schedule sets it
            on its last stage (:data:`~mitsuface.fit.uncertainty.IMAGE_SHAPE_VARIANCE`).
    """

    name: str
    iterations: int
    resolution: int
    spp: int = 2
    spp_grad: int | None = None
    free: tuple[str, ...] = ("shape", "color", "expression", "rotation", "translation", "ambient",
                             "directed", "light", "gains", "offsets", "contrast")
    n_shape: int | None = None
    n_color: int | None = None
    n_expression: int | None = None
    segmented: bool = False
    landmarks: bool = True
    learning_rates: Mapping[str, float] = field(default_factory=dict)
    weights: EnergyWeights = field(default_factory=EnergyWeights)
    warmup: int = 12
    final_lr: float = 0.3
    rise_tolerance: float | None = None
    shape_gate: float | None = None

    def __post_init__(self) -> None:
        if self.shape_gate is not None and (isinstance(self.shape_gate, bool) or not self.shape_gate > 0
                                            or not math.isfinite(self.shape_gate)):
            raise ValueError(f"stage {self.name!r}: shape_gate must be a number > 0, got {self.shape_gate!r}")
        if self.iterations < 0:
            raise ValueError(f"stage {self.name!r}: iterations must be >= 0")
        if self.resolution < 8:
            raise ValueError(f"stage {self.name!r}: resolution must be >= 8 px")
        if self.warmup < 0 or not 0 < self.final_lr <= 1 or (self.rise_tolerance is not None
                                                               and not self.rise_tolerance > 0):
            raise ValueError(f"stage {self.name!r}: warmup must be >= 0, final_lr in (0, 1] and "
                             "rise_tolerance > 0")
        if self.spp < 1 or (self.spp_grad is not None and self.spp_grad < 1):
            raise ValueError(f"stage {self.name!r}: spp and spp_grad must be >= 1")
        bad = [k for k in self.free if k not in FREE_KEYS]
        if bad:
            raise ValueError(f"stage {self.name!r}: unknown free variables {bad}; known: {', '.join(FREE_KEYS)}")
        object.__setattr__(self, "free", tuple(self.free))
        unknown = [k for k in self.learning_rates if k not in FREE_KEYS]
        if unknown:
            raise ValueError(f"stage {self.name!r}: learning rates for unknown variables {unknown}")
        object.__setattr__(self, "learning_rates", MappingProxyType(dict(self.learning_rates)))

    def learning_rate(self, key: str) -> float:
        return float(self.learning_rates.get(key, DEFAULT_LEARNING_RATES[key]))


@dataclass(frozen=True)
class Schedule:
    stages: tuple[Stage, ...]

    def __post_init__(self) -> None:
        if not self.stages:
            raise ValueError("a schedule needs at least one stage")
        object.__setattr__(self, "stages", tuple(self.stages))

    @property
    def total_iterations(self) -> int:
        return sum(s.iterations for s in self.stages)

    def scaled(self, iteration_factor: float) -> "Schedule":
        """The same schedule with every stage's iteration count scaled."""
        return Schedule(tuple(dataclasses.replace(s, iterations=max(1, int(round(s.iterations * iteration_factor))))
                              for s in self.stages))

    def to_dict(self) -> dict[str, Any]:
        """Plain data in the TOML layout of :func:`load_schedule` (``{"stage": [...]}``;
        unset optional fields are left out, as TOML has no null)."""
        def plain(dc) -> dict[str, Any]:
            return {f.name: getattr(dc, f.name) for f in dataclasses.fields(dc) if getattr(dc, f.name) is not None}

        out = []
        for s in self.stages:
            d = plain(s)
            d["free"] = list(s.free)
            d["learning_rates"] = dict(s.learning_rates)
            d["weights"] = {**plain(s.weights), "sigma_rho": dict(s.weights.sigma_rho)}
            out.append(d)
        return {"stage": out}

    def with_overrides(self, sets: Sequence[str] = (), drops: Sequence[str] = ()) -> "Schedule":
        """A copy with stages removed and fields changed by command-line style edits.

        Args:
            sets: ``"STAGE.KEY=VALUE"`` edits, applied in order.  STAGE is a stage's name or
                ``*`` (every stage).  KEY is a :class:`Stage` field (``iterations``,
                ``n_shape``, ``free``, ...), ``weights.FIELD`` (an :class:`EnergyWeights`
                field), ``weights.sigma_rho.VAR``, ``lr.VAR`` (a learning rate), or
                ``free+`` / ``free-`` (variables added to / removed from ``free``).  VALUE
                is read as ``true`` / ``false``, ``none``, an integer, a number, a list of
                names (``shape,color`` or ``[shape, color]``), or else a string; it must
                have the field's type (an integer where a number is expected is kept as
                it is; learning rates and ``sigma_rho`` entries become floats).
            drops: names of stages to remove, before the ``sets`` are applied.  (A single
                string is one edit or one name.)
        Returns:
            The edited schedule (this one is unchanged).
        Raises:
            ValueError: naming the edit and the culprit: a drop or STAGE that names no
                stage (the stages are listed), an unknown KEY or variable (the known ones
                are listed), a VALUE of the wrong type, or a stage the edit makes invalid.

        Example::

            default_schedule(256).with_overrides(["fine.iterations=0", "*.lr.shape=0.02",
                                                  "medium.free-=expression"], drops=["segments"])
        """
        sets, drops = ([x] if isinstance(x, str) else list(x) for x in (sets, drops))
        names = [s.name for s in self.stages]
        unknown = [d for d in drops if d not in names]
        if unknown:
            raise ValueError(f"schedule override: cannot drop {', '.join(map(repr, unknown))}: no such stage "
                             f"(stages: {', '.join(names)})")
        stages = [s for s in self.stages if s.name not in set(drops)]
        if not stages:
            raise ValueError(f"schedule override: dropping {', '.join(map(repr, drops))} leaves no stage")
        for item in sets:
            stages = _apply_override(stages, item)
        return Schedule(tuple(stages))


_RHO = ("ambient", "directed", "light", "offsets")
"""Rendering variables the default schedules free.  Gains and contrast are left fixed
(gains at the brightness-matched start, contrast at 1, or 0 for grey photos): with RGB
light intensities free the gains are redundant (a linear renderer gives
gain * I(ambient, directed) = I(gain * ambient, gain * directed)), and because the colour
transform acts on the primal render outside ``mi.render`` their gradient uses the same
Monte Carlo samples as the residual, which biases it by gain * Var(I) (measured: +80 % at
4 spp with ``direct``) and drags the gains down and the albedo up.  Free them in a schedule
file where a camera's response needs them; use more spp then."""


_LIGHT_WEIGHTS = EnergyWeights(robust_scale=3.0, occlusion_threshold=0.0)
"""The first (light-only) stage: no occlusion mask and a milder robust error.  It starts
with the light at the camera, so the residual is large wherever the real light falls
differently -- exactly the pixels that say where it is; masking them kept the light at the
camera (measured on the real scan's yaw+30 view: PSNR 18.8 dB)."""


_SPP_GRAD_FULL = 1
"""Samples per pixel of the gradient pass in the default schedule's full-resolution stages
(fine, segments; the primal renders keep 2, the other stages 2 and 2).  Their gradient
pass is most of their render time; on the 20-face synthetic benchmark (with the render
window and the level of detail) spp_grad 1 there left the fits where spp_grad 2 did
(shape error vs the earlier loop +0.001 vs -0.002 mm on average over the faces, PSNR
-0.23 dB both, colour +0.0019 vs +0.0012) and the median fit time went from 10.9 to 9.9 s.
1 in every stage cost 0.035 mm of shape error on average."""


_N_SHAPE_FINE = 40
"""Shape components the fine stage frees (of the default model's 56; the rest keep the
landmark fit's values, 0).  On the real scan (``scripts/bench_real.py``, NoW median
frontal / yaw+30 / yaw-45 / side-light, the mean of seeds 0 and 1): with all 56
1.045 / 1.026 / 0.963 / 1.016 mm, with 40 0.982 / 0.999 / 0.984 / 0.991, with 30
1.000 / 1.017 / 0.884 / 0.990 (the landmark-only start 0.984 / 0.986 / 1.031 / 1.015): the
highest components' image gradient follows the skin's texture, which the colour model
lacks, more than its shading.  On the synthetic faces (``scripts/bench_fit.py``, 10 faces
drawn from all 56) 40 costs 0.03 mm of shape error against 56 (2.746 against 2.714 mm), 30
costs 0.07 mm; 30 scores better on the scan on average (0.973 against 0.989 mm) but worse at
yaw+30 and frontal, and costs more on the synthetic faces.  The same 40 applies to any model
(as the medium stage's 30 does); a model with fewer components frees all of them."""


_SHAPE_WEIGHTS = EnergyWeights(albedo_ratio_px=24.0)
"""The medium and fine stages: the photo's smooth albedo that the colour model lacks is
divided out at each stage's start (σ 24 px at 256², about a fifth of the face's width;
:mod:`~mitsuface.fit.albedo_ratio`).  On the real scan (``scripts/bench_real.py``, NoW
median frontal / yaw+30 / yaw-45 / side light, seeds 0 and 1; the landmark-only start
0.984 / 0.986 / 1.031 / 1.015): without the division 0.971 / 0.993 / 1.055 / 1.001 and
0.991 / 1.002 / 1.050 / 1.005 (means 1.005, 1.012); with it in the medium and fine stages
0.932 / 0.999 / 0.891 / 1.013 and 0.952 / 1.019 / 0.897 / 1.016 (means 0.959, 0.971); in the
coarse stage as well 0.935 / 1.039 / 0.892 / 1.009 and 0.918 / 1.048 / 0.903 / 1.006 (means
0.969, 0.969: yaw +30 worse by 0.04 on both seeds).  The coarse stage, whose 10 components
are the face's broad shape, fits the photo as it is, as do the light stage and the
segments stage (the colour alone)."""


def default_schedule(final_resolution: int = 256) -> Schedule:
    """The default coarse-to-fine schedule ending at ``final_resolution`` px.

    The first stage fits only the colour and the light to the landmark fit's geometry:
    with a wrong light the first shape steps explain the brightness with the geometry
    (measured: the shape error of a clean synthetic fit rose from 3.1 to 3.6 mm in its
    coarse stage), and with real skin texture it locked in a worse shape.
    The medium stage frees 30 shape components, the fine stage :data:`_N_SHAPE_FINE` (40).
    The segments stage fits each segment's colour coefficients alone (the paper fits shape
    and colour there): on the real scan its per-segment shape freedom made the NoW error
    worse in 3 of 4 views (by 0.07-0.24 mm) while the colour gains the region detail.
    Before it, the align stage starts from the shape that keeps the image's move only where
    the landmarks leave it free (``shape_gate``): on the real scan in conditions drawn from a
    seed (``scripts/bench_conditions.py``, the choosing half) the ungated shape ended worse
    than the landmark fit in 5 of 12 conditions, by up to 0.45 mm; gated, in 2 by at most
    0.04 mm, the median 0.04 mm better.  The align stage then fits the pose, the colour and
    the light's intensities to the gated shape (shape, expression and the light's direction
    fixed): without it the pose of the ungated shape stayed (``scripts/bench_fit.py``,
    synthetic faces 0-5: the fitted landmarks 1.2-2.5 px off, with it 1.2-1.5, ungated
    0.9-1.3; the face region's PSNR median 28.4 dB, with it 29.7, ungated 30.7).  With the
    light's direction free there too its error on the choosing half rose from 13.5 to 15.5
    degrees (median).
    The focal length stays fixed (at the photo's assumed or EXIF focal): from one image it
    trades off against the face's depth and size (measured on the real scan: free focal
    and depth left the face 10-16 % too small and 40-60 mm too close); free it in a
    schedule file for several images or a known camera model.
    """
    r = final_resolution
    geo = ("shape", "expression", "rotation", "translation")
    g = _SPP_GRAD_FULL
    return Schedule((
        Stage("light", iterations=40, resolution=max(32, r // 4), spp=2, free=("color",) + _RHO,
              n_color=5, learning_rates={"light": 0.06}, weights=_LIGHT_WEIGHTS),
        Stage("coarse", iterations=50, resolution=max(32, r // 4), spp=2, free=geo + ("color",) + _RHO,
              n_shape=10, n_color=5, n_expression=12),
        Stage("medium", iterations=50, resolution=max(48, r // 2), spp=2, free=geo + ("color",) + _RHO,
              n_shape=30, n_color=10, weights=_SHAPE_WEIGHTS),
        Stage("fine", iterations=40, resolution=r, spp=2, spp_grad=g, free=geo + ("color",) + _RHO,
              n_shape=_N_SHAPE_FINE, weights=_SHAPE_WEIGHTS),
        Stage("align", iterations=20, resolution=r, spp=2, spp_grad=g, shape_gate=IMAGE_SHAPE_VARIANCE,
              free=("rotation", "translation", "color") + tuple(v for v in _RHO if v != "light")),
        Stage("segments", iterations=30, resolution=r, spp=2, spp_grad=g, free=("color",), segmented=True,
              learning_rates={"color": 0.03}),
    ))


def quick_schedule(final_resolution: int = 64) -> Schedule:
    """A short schedule for tests and previews."""
    r = final_resolution
    return Schedule((
        Stage("light", iterations=15, resolution=max(24, r // 2), spp=1, free=("color",) + _RHO, n_color=4,
              learning_rates={"light": 0.06}, weights=_LIGHT_WEIGHTS),
        Stage("coarse", iterations=25, resolution=max(24, r // 2), spp=1,
              free=("shape", "expression", "rotation", "translation", "color") + _RHO, n_shape=6, n_color=4),
        Stage("fine", iterations=20, resolution=r, spp=1,
              free=("shape", "expression", "rotation", "translation", "color") + _RHO, weights=_SHAPE_WEIGHTS),
    ))


_INT_KEYS = ("iterations", "resolution", "spp", "spp_grad", "n_shape", "n_color", "n_expression")
_BOOL_KEYS = ("segmented", "landmarks")
_TABLE_KEYS = ("learning_rates", "weights")


def _type_name(v) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "an array",
            dict: "a table"}.get(type(v), type(v).__name__)


def _field_types(cls) -> dict[str, str]:
    return {f.name: str(f.type) for f in dataclasses.fields(cls)}


def _check_stage_types(d: Any, where: str, source: str) -> None:
    """Refuse values of the wrong TOML type before the dataclasses see them."""
    def bad(key, expected, v):
        raise InputFileError(source, f"{where}: {key} = {expected}", f"{key} = {v!r} ({_type_name(v)})")

    if not isinstance(d, dict):
        raise InputFileError(source, f"{where}: a [[stage]] table (name = ..., iterations = ...)",
                             f"{d!r} ({_type_name(d)}); write stages as [[stage]] tables")
    if "name" in d and not isinstance(d["name"], str):
        bad("name", "a string", d["name"])
    for k in _INT_KEYS:
        if k in d and (isinstance(d[k], bool) or not isinstance(d[k], int)):
            bad(k, "an integer", d[k])
        if k in d and d[k] < 0:
            bad(k, "an integer >= 0", d[k])
    for k in _BOOL_KEYS:
        if k in d and not isinstance(d[k], bool):
            bad(k, "true or false", d[k])
    if "free" in d and (not isinstance(d["free"], list) or not all(isinstance(x, str) for x in d["free"])):
        bad("free", "an array of names, e.g. [\"shape\", \"color\"]", d["free"])
    for k in _TABLE_KEYS:
        if k in d and not isinstance(d[k], dict):
            bad(k, "a table", d[k])
    for k, v in d.get("learning_rates", {}).items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            bad(f"learning_rates.{k}", "a finite number >= 0", v)
    _WEIGHT_TYPES = _field_types(EnergyWeights)
    for k, v in d.get("weights", {}).items():
        if k == "sigma_rho":
            if not isinstance(v, dict):
                bad("weights.sigma_rho", "a table", v)
            for kk, vv in v.items():
                if isinstance(vv, bool) or not isinstance(vv, (int, float)) or not math.isfinite(vv) or vv <= 0:
                    bad(f"weights.sigma_rho.{kk}", "a finite number > 0", vv)
        elif _WEIGHT_TYPES.get(k) == "bool":
            if not isinstance(v, bool):
                bad(f"weights.{k}", "true or false", v)
        elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            bad(f"weights.{k}", "a finite number", v)


def _stage_from_dict(d: dict[str, Any], source: str, index: int = 0) -> Stage:
    _check_stage_types(d, f"stage {index + 1}", source)
    d = dict(d)
    try:
        w = d.pop("weights", {}) or {}
        weights = EnergyWeights(**w)
        if "free" in d:
            d["free"] = tuple(d["free"])
        return Stage(weights=weights, **d)
    except TypeError as e:
        raise InputFileError(source, "stage tables with known keys (name, iterations, resolution, spp, spp_grad, free, "
                                     "n_shape, n_color, n_expression, segmented, landmarks, learning_rates, weights, "
                                     "shape_gate)",
                             str(e)) from None
    except ValueError as e:
        raise InputFileError(source, "a valid stage", str(e)) from None


def load_schedule(path) -> Schedule:
    """Read a schedule from TOML (``[[stage]]`` tables, see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "a schedule TOML file", "no such file")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputFileError(path, "TOML text", f"invalid TOML ({e})") from None
    stages = data.get("stage")
    if isinstance(stages, dict):
        raise InputFileError(path, "[[stage]] tables (double brackets: an array of tables)",
                             "a single [stage] table")
    if not isinstance(stages, list) or not stages:
        raise InputFileError(path, "one or more [[stage]] tables", f"keys {sorted(data)}")
    return Schedule(tuple(_stage_from_dict(s, str(path), i) for i, s in enumerate(stages)))


# ------------------------------------------------------------------ command-line edits
_OVERRIDE_TYPE_WORDS = {"int": "an integer", "float": "a number", "bool": "true or false", "str": "a string",
                        "None": "none", "tuple[str, ...]": "a comma-separated list of names"}


def _parse_override_value(text: str) -> Any:
    """An override's VALUE: true/false, none/null, an int, a float, a list of names, else the string."""
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    if "," in text or text.startswith("["):
        return tuple(x.strip() for x in text.strip("[]").split(",") if x.strip())
    return text


def _override_accepts(type_name: str, v: Any) -> bool:
    """Whether ``v`` has the type a dataclass field is annotated with (``"int | None"``, ...)."""
    for t in (x.strip() for x in type_name.split("|")):
        if (t == "None" and v is None) or (t == "bool" and isinstance(v, bool)) or (t == "str" and isinstance(v, str)):
            return True
        if isinstance(v, bool):
            continue
        if (t == "int" and isinstance(v, int)) or (t == "float" and isinstance(v, (int, float)) and math.isfinite(v)):
            return True
        if t.startswith("tuple") and isinstance(v, tuple) and all(isinstance(x, str) for x in v):
            return True
    return False


def _override_check(key: str, type_name: str, v: Any) -> None:
    if not _override_accepts(type_name, v):
        words = " or ".join(_OVERRIDE_TYPE_WORDS.get(t.strip(), t.strip()) for t in type_name.split("|"))
        raise ValueError(f"{key} must be {words}, found {v!r}")


def _override_variable(key: str, var: str) -> None:
    if var not in FREE_KEYS:
        raise ValueError(f"{key}: unknown variable {var!r}; known: {', '.join(FREE_KEYS)}")


def _override_weights(w: EnergyWeights, key: str, value: Any) -> EnergyWeights:
    """``w`` with ``weights.FIELD`` or ``weights.sigma_rho.VAR`` (``key``) set to ``value``."""
    name = key[len("weights."):]
    if name.startswith("sigma_rho."):
        _override_variable(key, name[len("sigma_rho."):])
        _override_check(key, "float", value)
        return dataclasses.replace(w, sigma_rho={**w.sigma_rho, name[len("sigma_rho."):]: float(value)})
    types = _field_types(EnergyWeights)
    if name not in types or name == "sigma_rho":
        known = [k for k in types if k != "sigma_rho"] + ["sigma_rho.VAR"]
        raise ValueError(f"unknown key {key!r}; weights keys: {', '.join(known)}")
    _override_check(key, types[name], value)
    return dataclasses.replace(w, **{name: value})


def _override_stage(st: Stage, key: str, value: Any) -> Stage:
    """``st`` with one KEY of an override set to ``value`` (see :meth:`Schedule.with_overrides`)."""
    if key.startswith("lr."):
        _override_variable(key, key[3:])
        _override_check(key, "float", value)
        return dataclasses.replace(st, learning_rates={**st.learning_rates, key[3:]: float(value)})
    if key.startswith("weights."):
        return dataclasses.replace(st, weights=_override_weights(st.weights, key, value))
    if key in ("free", "free+", "free-"):
        names = value if isinstance(value, tuple) else (value,)
        _override_check(key, "tuple[str, ...]", names)
        free = {"free": names, "free+": st.free + names,
                "free-": tuple(k for k in st.free if k not in names)}[key]
        return dataclasses.replace(st, free=free)
    types = _field_types(Stage)
    if key not in types or key in _TABLE_KEYS:
        known = [k for k in types if k not in _TABLE_KEYS] + ["free+", "free-", "lr.VAR", "weights.FIELD",
                                                              "weights.sigma_rho.VAR"]
        raise ValueError(f"unknown key {key!r}; keys: {', '.join(known)}")
    _override_check(key, types[key], value)
    return dataclasses.replace(st, **{key: value})


def _apply_override(stages: list[Stage], item: str) -> list[Stage]:
    """``stages`` with the edit ``item`` (``"STAGE.KEY=VALUE"``) applied to every stage it names."""
    lhs, eq, rhs = item.partition("=")
    name, dot, key = lhs.partition(".")
    if not eq or not rhs or not dot or not name or not key:
        raise ValueError(f"schedule override {item!r}: expected STAGE.KEY=VALUE")
    if name != "*" and name not in [s.name for s in stages]:
        raise ValueError(f"schedule override {item!r}: no stage named {name!r} "
                         f"(stages: {', '.join(s.name for s in stages)})")
    value = _parse_override_value(rhs)
    try:
        return [_override_stage(s, key, value) if name in ("*", s.name) else s for s in stages]
    except ValueError as e:
        raise ValueError(f"schedule override {item!r}: {e}") from None
