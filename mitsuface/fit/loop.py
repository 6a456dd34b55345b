"""The one optimisation loop: analysis by synthesis over a schedule of stages.

Fits one morphable face to one or several images of the same person.  Shape and colour
coefficients are shared by all images; pose, focal length, illumination, colour transform
and expression belong to each image (:mod:`mitsuface.fit.variables`; paper section 4,
"multiple images").  Each stage starts by preparing a view of every image
(:func:`~mitsuface.fit.views.prepare_views`) and the stage's energy plan
(:class:`~mitsuface.fit.energy.EnergyPlan`).  Each iteration renders every image once (one
primal render), evaluates (:func:`~mitsuface.fit.energy.assemble_energy`)

    E = n_eff/σ_I² · E_I + Σ α² + Σ β² + E_γ + Σ (ρ − ρ̄)²/σ_ρ² + E_F/σ_F²

with E_I a robust (Cauchy) mean error over the face's pixels, σ_I estimated from the
residual at each stage's start (:class:`~mitsuface.fit.schedule.EnergyWeights`), E_γ the
:class:`~mitsuface.model.expressions.ExpressionPrior`, and takes one guarded Adam step
on the free variables of the stage (:func:`~mitsuface.fit.step._step`).  Nothing is printed
or written here: ``callback(event)`` receives every iteration's energies and
``on_stage_end(StageEnd)`` every stage's result.

The iteration is frozen (``dr.freeze``, Dr.Jit 1.5 with Mitsuba 3.9):

1. the free variables are written into each image's scene
   (:func:`~mitsuface.fit.views.write_views`, eager: a new mesh needs its BVH rebuilt by
   Embree on the host, which a recording cannot replay), the mesh only in stages that free
   the geometry;
2. one frozen call renders every image, evaluates the energy and back-propagates
   (:func:`~mitsuface.fit.energy.energy_and_backward`; the gradient flows on through the
   eager model evaluation of step 1);
3. one frozen call takes the guarded Adam step and keeps the best state, with every
   decision on the device (:func:`~mitsuface.fit.step._step`); the energies are read every
   :data:`FLUSH_EVERY` iterations, not every iteration.

Each function is traced on a stage's first iterations and replayed after (Mitsuba
discards the first recording on a scene, so two per stage); recordings are keyed on the
renderers' serial numbers, so a stage at another resolution, with other free variables
or in another fit records anew instead of replaying kernels made for other inputs.
``MITSUFACE_FREEZE=0`` (or ``fit(..., freeze=False)``) runs the same functions eagerly
(:func:`~mitsuface.fit.runtime.freezing_enabled`);
:func:`~mitsuface.fit.inspect.stage_gradient` evaluates one iteration either way (they agree
to float rounding).  Stages render only the window of pixels that can count
(:func:`~mitsuface.fit.views.counting_window`) and, below about 100 px, a decimated mesh
with the same coefficients (:func:`~mitsuface.fit.views.level_of_detail`).

Guards: every energy and gradient is checked for NaN/infinity (the step is undone, the
learning rates halved, and after three failures in a stage :class:`FitDivergedError` is
raised at the next read); the learning rates ramp up over ``Stage.warmup`` iterations and
decay to ``Stage.final_lr`` at the stage's end; optionally, an energy more than
``Stage.rise_tolerance`` above the stage's best restores the best state and halves the
learning rates; every variable is clamped to its bounds
(:func:`~mitsuface.fit.variables.variable_bounds`) after each step; the lowest-energy state
of each stage is kept, so no stage ends above its start.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import drjit as dr
import numpy as np

from ..model.morphable import MorphableModel
from ..params import Camera, RenderParameters
from .energy import EnergyPlan, energy_and_backward, expression_energy
from .runtime import freezing_enabled, mix_seed, owned, sampler_seeds
from .schedule import Schedule, Stage
from .step import _lr_factor, _step, _StepConfig, _StepState
from .uncertainty import gate_shape, shape_covariance
from .variables import FitVariables, component_masks, parse_flat_name, variable_bounds
from .views import prepare_views, write_views

__all__ = ["FitTarget", "FitEvent", "StageEnd", "FitResult", "FitDivergedError", "fit", "frozen_recordings",
           "FLUSH_EVERY", "FREEZE_LIMIT", "MAX_NAN_RETRIES"]

MAX_NAN_RETRIES = 3
FLUSH_EVERY = 10
"""Iterations between host reads of the energies (for the callback and the NaN check)."""
FREEZE_LIMIT = 64
"""Recordings kept per frozen function (least recently used dropped): a default fit makes
about 10 (two per stage: Mitsuba discards the first, which allocates the film)."""


class FitDivergedError(RuntimeError):
    """The energy became NaN or infinite repeatedly."""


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
        landmark_vertices: optional (68,) model vertex of each landmark (the landmark fit's,
            after its contour correspondence; default the model's iBUG-68 vertices), for
            the landmark posterior of a stage's ``shape_gate``.
    """

    image: np.ndarray
    landmarks: np.ndarray | None
    camera: Camera
    valid: np.ndarray | None = None
    name: str = "image"
    landmark_vertices: np.ndarray | None = None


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


# ------------------------------------------------------------------ frozen functions
def _scene_serials(views, *args, **kwargs):
    """The frozen energy's extra key: a recording is replayed only on the scenes it was
    traced with (Mitsuba allocates a film's image block inside the first render of a
    scene, and kernels bake the image size; replaying on a new scene crashed)."""
    return tuple(vw.renderer.serial for vw in views)


_FROZEN_ENERGY = dr.freeze(energy_and_backward, limit=FREEZE_LIMIT, auto_opaque=False, state_fn=_scene_serials,
                           warn_after=1 << 30)
_FROZEN_STEP = dr.freeze(_step, limit=FREEZE_LIMIT, auto_opaque=False, warn_after=1 << 30)


def frozen_recordings() -> int:
    """How often the frozen energy and step were traced so far in this process."""
    return int(_FROZEN_ENERGY.n_recordings) + int(_FROZEN_STEP.n_recordings)


# ------------------------------------------------------------------ one stage
def _stage_energy_inputs(model: MorphableModel, views, stage: Stage, Float):
    """The stage's active-component masks, its expression prior (Dr.Jit) and its energy plan."""
    r = views[0].renderer
    sizes = r.dm.sizes
    masks = component_masks(sizes, r.n_segments, stage, Float)
    expr_energy = expression_energy(model, sizes["expression"], stage, dr.uint32_array_t(Float))
    return masks, expr_energy, EnergyPlan.of(views, stage)


def _iteration_energy(energy_fn, views, x0: FitVariables, leaves: dict, masks: dict, keys, points,
                      plan: EnergyPlan, expr_energy, seed_base: int, it: int):
    """One iteration up to its gradient: the variables ``keys`` of ``x0`` with ``leaves``
    (made differentiable here) written into the scenes, then ``energy_fn`` (the frozen or
    eager :func:`~mitsuface.fit.energy.energy_and_backward`) with iteration ``it``'s sampler seeds.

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
    seeds = tuple(dr.opaque(UInt, sd) for sd in sampler_seeds(seed_base, it, len(views)))
    total, tv = energy_fn(tuple(views), x, points, plan, masks, expr_energy, seeds)
    return total, tv, points


def _step_start(model: MorphableModel, x0: FitVariables, stage: Stage, Float) -> tuple[_StepState, _StepConfig]:
    """The guarded step's state at the stage's start (its free variables, bounds) and its constants."""
    flat0 = x0.flat(stage.free)
    lo, hi, lrs = {}, {}, []
    for name in flat0:
        b = variable_bounds(x0, name, model, stage)
        lo[name], hi[name] = owned(Float(b[0])), owned(Float(b[1]))
        lrs.append((name, stage.learning_rate(parse_flat_name(name)[1])))
    return _StepState.start(flat0, lo, hi, Float), _StepConfig(tuple(lrs), stage.rise_tolerance)


class _EnergyReader:
    """Reads the iterations' energies off the device every :data:`FLUSH_EVERY` iterations,
    records them as :class:`FitEvent` (and calls ``callback``) and checks the step's
    failure count (raising :class:`FitDivergedError`)."""

    def __init__(self, stage: Stage, si: int, names: Sequence[str], history: list, callback):
        self.stage, self.si, self.names, self.history, self.callback = stage, si, list(names), history, callback
        self.pending: list = []
        self.start_e: float | None = None

    def add(self, it: int, tv, elapsed_s: float, st: _StepState) -> None:
        self.pending.append((it, tv, elapsed_s))
        if len(self.pending) >= FLUSH_EVERY:
            self.flush(st)

    def flush(self, st: _StepState) -> None:
        for it, tv, elapsed in self.pending:
            vals = tv.numpy()
            energy = float(vals[0])
            if not (math.isfinite(energy) and np.all(np.isfinite(vals))):
                continue
            if self.start_e is None:
                self.start_e = energy
            self.history.append(FitEvent(self.stage.name, self.si, it, self.stage.iterations, energy,
                                         dict(zip(self.names, (float(t) for t in vals[1:]))), elapsed))
            if self.callback is not None:
                self.callback(self.history[-1])
        self.pending.clear()
        failures = float(st.failures.numpy()[0])
        if failures >= MAX_NAN_RETRIES or (failures > 0 and not math.isfinite(float(st.best_e.numpy()[0]))):
            raise FitDivergedError(f"stage {self.stage.name!r}: the energy or its gradient was NaN/inf "
                                   f"{failures:.0f} times (each time the best state was restored and the learning "
                                   "rates halved); try smaller learning rates")


def _run_stage(model, views, x0: FitVariables, stage: Stage, si: int, seed: int, callback, t_start,
               history, *, freeze: bool = True) -> tuple[FitVariables, float, float, int]:
    """Adam over the stage's free variables with warm-up, guards and keep-the-best.

    Each iteration: the free variables are written into the scenes
    (:func:`~mitsuface.fit.views.write_views`; the mesh and its BVH only when the geometry is
    free), then one call renders every image, evaluates the energy and back-propagates
    (:func:`~mitsuface.fit.energy.energy_and_backward`), and one call takes the guarded step
    (:func:`~mitsuface.fit.step._step`).  With ``freeze`` both calls are ``dr.freeze``
    functions: traced on a stage's first iterations, replayed after.  The energies are read
    every :data:`FLUSH_EVERY` iterations.
    """
    from ..render.face_renderer import VARIABLE_WRITES

    Float = type(x0.identity.shape)
    masks, expr_energy, plan = _stage_energy_inputs(model, views, stage, Float)
    st, step_cfg = _step_start(model, x0, stage, Float)
    energy_fn = _FROZEN_ENERGY if freeze else energy_and_backward
    step_fn = _FROZEN_STEP if freeze else _step
    seed_base = mix_seed(seed, si)
    keys_free = frozenset(stage.free) & VARIABLE_WRITES
    reader = _EnergyReader(stage, si, plan.names, history, callback)  # (the energy returns only the values)
    points = (None,) * len(views)
    for it in range(stage.iterations):
        leaves = {k: dr.detach(v) for k, v in st.x.items()}
        total, tv, points = _iteration_energy(energy_fn, views, x0, leaves, masks,
                                              VARIABLE_WRITES if it == 0 else keys_free, points, plan,
                                              expr_energy, seed_base, it)
        grads = {k: dr.grad(v) for k, v in leaves.items()}
        dr.make_opaque(grads)  # (a gradient that is a literal changes the recording's key)
        st = step_fn(st, grads, dr.detach(total), dr.opaque(Float, _lr_factor(stage, it)), step_cfg)
        if not freeze:  # (a frozen function's outputs are evaluated)
            dr.eval(tv, st)
        reader.add(it, tv, time.perf_counter() - t_start, st)
    reader.flush(st)
    best_e = float(st.best_e.numpy()[0])
    x = x0.with_flat({k: dr.detach(v) for k, v in st.best_x.items()})
    start_e = reader.start_e
    return x, (start_e if start_e is not None else math.nan), best_e, int(st.backtracks.numpy()[0])


# ------------------------------------------------------------------ the loop
def _check_schedule(model: MorphableModel, schedule: Schedule) -> None:
    seen_segmented = False
    for st in schedule.stages:
        if seen_segmented and not st.segmented:
            raise ValueError(f"stage {st.name!r}: unsegmented stages cannot follow a segmented one")
        seen_segmented |= st.segmented
    if seen_segmented and model.segments is None:
        raise ValueError("the schedule has a segmented stage but the model has no segments")


def gated_shape_state(model: MorphableModel, targets: Sequence[FitTarget], initial: Sequence[RenderParameters],
                      state: Sequence[RenderParameters], image_variance: float) -> tuple[RenderParameters, ...]:
    """``state`` with its shape combined with the landmark fit's (``initial``'s shape, its
    posterior given every target's landmarks and the prior):
    :func:`~mitsuface.fit.uncertainty.gate_shape`.  Targets without landmarks add nothing."""
    with_lm = [(t, p) for t, p in zip(targets, initial) if t.landmarks is not None]
    if not with_lm:
        return tuple(state)
    cov = shape_covariance(model, [p for _, p in with_lm], [t.landmark_vertices for t, _ in with_lm])
    start = initial[0].coefficients.shape
    return tuple(p.replace(coefficients=p.coefficients.replace(
        shape=gate_shape(start, p.coefficients.shape, cov, image_variance))) for p in state)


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
        seed: seed of the Monte Carlo renders (any integer; mixed by
            :func:`~mitsuface.fit.runtime.mix_seed`).
        callback: receives a :class:`FitEvent` per iteration (in batches of
            :data:`FLUSH_EVERY`: the energies are read from the device that often).
        on_stage_end: receives a :class:`StageEnd` after each stage.
        freeze: run the iterations as Dr.Jit frozen functions (default:
            :func:`~mitsuface.fit.runtime.freezing_enabled`).
    Returns:
        A :class:`FitResult`.
    Raises:
        FitDivergedError: the energy stayed NaN/inf after retries.
    """
    if len(targets) != len(initial) or not targets:
        raise ValueError(f"{len(targets)} images but {len(initial)} initial parameter sets")
    _check_schedule(model, schedule)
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
            if stage.shape_gate is not None:
                state = gated_shape_state(model, targets, initial, state, stage.shape_gate)
            views, x0 = prepare_views(model, targets, state, stage, renderers, renderer)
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
