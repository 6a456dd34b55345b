"""The guarded Adam step of the fit, decided on the device, and its learning-rate schedule.

:func:`_step` takes one Adam step (Kingma & Ba 2015, :func:`adam_direction`) on a stage's
free variables with every decision on the device, so that it can run as a frozen function
(no host read):

* the lowest-energy state of the stage is kept, so no stage ends above its start;
* an energy or gradient that is NaN or infinite undoes the step, resets the moments and
  halves the learning rates (counted in ``failures``; the loop raises after three);
* optionally (``Stage.rise_tolerance``) an energy that far above the stage's best does the
  same (counted in ``backtracks``);
* every variable is clamped to its bounds after the step
  (:func:`~mitsuface.fit.variables.variable_bounds`).

The learning rates ramp up over ``Stage.warmup`` iterations and decay to
``Stage.final_lr`` at the stage's end (:func:`_lr_factor`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr

from .runtime import owned
from .schedule import Stage

__all__ = ["adam_direction"]


@dataclass(frozen=True)
class _StepConfig:
    """The Python constants of a stage's step (hashable: a frozen function keys its
    recordings on them)."""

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

    @staticmethod
    def start(x0: dict, lo: dict, hi: dict, Float) -> "_StepState":
        """The state at a stage's start: at ``x0`` (by optimiser name), zero moments, no best yet."""
        def zeros_like(v):
            return owned(dr.zeros(Float, dr.width(v)))

        return _StepState({k: owned(v) for k, v in x0.items()}, {k: zeros_like(v) for k, v in x0.items()},
                          {k: zeros_like(v) for k, v in x0.items()}, owned(Float(0.0)),
                          {k: owned(v) for k, v in x0.items()}, owned(Float(math.inf)), owned(Float(1.0)),
                          owned(Float(0.0)), owned(Float(0.0)), lo, hi)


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


def _lr_factor(stage: Stage, it: int) -> float:
    """Linear warm-up over ``stage.warmup`` iterations, then half a cosine down to ``stage.final_lr``."""
    if stage.warmup and it < stage.warmup:
        return (it + 1) / stage.warmup
    span = max(stage.iterations - 1 - stage.warmup, 1)
    t = min(max(it - stage.warmup, 0) / span, 1.0)
    return stage.final_lr + (1.0 - stage.final_lr) * 0.5 * (1.0 + math.cos(math.pi * t))
