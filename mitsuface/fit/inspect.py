"""The fit's energy and one of its iterations, exactly as :func:`~mitsuface.fit.loop.fit`
evaluates them in a stage, for inspection and gradient checks.

:func:`stage_energy` gives the stage's energy as a differentiable function of the
variables (unfrozen); :func:`stage_gradient` runs one whole iteration up to its gradients,
frozen or eager, as the loop does.
"""
from __future__ import annotations

from typing import Sequence

import drjit as dr
import numpy as np

from ..model.morphable import MorphableModel
from ..params import RenderParameters
from .energy import assemble_energy, energy_and_backward
from .loop import _FROZEN_ENERGY, FitTarget, _iteration_energy, _stage_energy_inputs
from .runtime import mix_seed, owned, sampler_seeds
from .schedule import Stage
from .variables import FitVariables
from .views import prepare_views, write_views

__all__ = ["stage_energy", "stage_gradient"]


def stage_energy(model: MorphableModel, targets: Sequence[FitTarget], params: Sequence[RenderParameters],
                 stage: Stage, *, renderer: str = "pbr", seed: int = 0):
    """The energy a stage minimises, as a function, for inspection and gradient checks.

    Returns:
        (x0, energy): the stage's starting :class:`~mitsuface.fit.variables.FitVariables` for
        ``params`` and ``energy(x, iteration=0) -> (total, terms)`` (Dr.Jit Floats;
        differentiable in every entry of ``x``), exactly as :func:`~mitsuface.fit.loop.fit`
        evaluates it in that stage (unfrozen).
    """
    from ..render.face_renderer import VARIABLE_WRITES

    views, x0 = prepare_views(model, targets, tuple(params), stage, {}, renderer)
    masks, expr_energy, plan = _stage_energy_inputs(model, views, stage, type(x0.identity.shape))
    base = mix_seed(seed, 0)

    def energy(x: FitVariables, iteration: int = 0):
        points = write_views(views, x, masks, VARIABLE_WRITES)
        seeds = sampler_seeds(base, iteration, len(views))
        return assemble_energy(views, x, points, plan, masks, expr_energy, seeds)

    return x0, energy


def stage_gradient(model: MorphableModel, targets: Sequence[FitTarget], params: Sequence[RenderParameters],
                   stage: Stage, *, renderer: str = "pbr", seed: int = 0, freeze: bool = True,
                   renderers: dict | None = None):
    """One iteration of a stage exactly as :func:`~mitsuface.fit.loop.fit` runs it, frozen or
    not, for checks.

    Returns:
        (x0, evaluate): the stage's free variables at ``params`` (numpy, by optimiser name)
        and ``evaluate(values, iteration) -> (energy, terms, gradients)``: the energy and
        its terms (floats) and the gradient of every free variable (numpy) at ``values``
        (numpy arrays by optimiser name), with the iteration's sampler seeds.  Each call
        of a frozen ``evaluate`` builds nothing anew, so calls after the first two replay.
        ``renderers``: a cache shared between calls, as :func:`~mitsuface.fit.loop.fit`
        shares it between stages (same image size and samples: the same scene).
    """
    from ..render.face_renderer import VARIABLE_WRITES

    views, x0 = prepare_views(model, targets, tuple(params), stage, {} if renderers is None else renderers,
                              renderer)
    Float = type(x0.identity.shape)
    masks, expr_energy, plan = _stage_energy_inputs(model, views, stage, Float)
    energy_fn = _FROZEN_ENERGY if freeze else energy_and_backward
    seed_base = mix_seed(seed, 0)

    def evaluate(values: dict, iteration: int = 0):
        leaves = {k: owned(Float(np.asarray(v, np.float32))) for k, v in values.items()}
        total, tv, _ = _iteration_energy(energy_fn, views, x0, leaves, masks, VARIABLE_WRITES,
                                         (None,) * len(views), plan, expr_energy, seed_base, iteration)
        vals = tv.numpy()
        return float(vals[0]), dict(zip(plan.names, map(float, vals[1:]))), {k: np.array(dr.grad(v).numpy())
                                                                               for k, v in leaves.items()}

    return {k: np.array(v.numpy()) for k, v in x0.flat(stage.free).items()}, evaluate
