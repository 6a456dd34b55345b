"""How the fit engine runs on Dr.Jit: its environment switches, its sampler seeds, and
:func:`owned` memory for the frozen functions.

The two documented switches are read here and nowhere else:

* ``MITSUFACE_FREEZE=0`` runs the iterations eagerly instead of as frozen functions
  (:func:`freezing_enabled`; the results agree to float rounding);
* ``MITSUFACE_LOD=0`` renders every stage with the full mesh (:func:`lod_enabled`; see
  :func:`mitsuface.fit.views.level_of_detail`).

``0``, ``false``, ``no`` and ``off`` (any case) turn a switch off; anything else, or
unset, leaves it on.
"""
from __future__ import annotations

import os

import drjit as dr

__all__ = ["FREEZE_SWITCH", "LOD_SWITCH", "freezing_enabled", "lod_enabled", "mix_seed", "sampler_seeds",
           "owned"]

FREEZE_SWITCH = "MITSUFACE_FREEZE"
LOD_SWITCH = "MITSUFACE_LOD"
_OFF = ("0", "false", "no", "off")


def _switch_on(name: str) -> bool:
    return os.environ.get(name, "1").strip().lower() not in _OFF


def freezing_enabled() -> bool:
    """Whether :func:`~mitsuface.fit.loop.fit` runs its iterations as frozen functions
    (``MITSUFACE_FREEZE=0`` turns it off, e.g. to compare; the results agree to float rounding)."""
    return _switch_on(FREEZE_SWITCH)


def lod_enabled() -> bool:
    """Whether stages below about 100 px render a decimated mesh (``MITSUFACE_LOD=0`` turns it off)."""
    return _switch_on(LOD_SWITCH)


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


def sampler_seeds(seed_base: int, iteration: int, n_views: int) -> list[int]:
    """Iteration ``iteration``'s sampler seed of each image: distinct across iterations and images."""
    return [seed_base + iteration * n_views + ti for ti in range(n_views)]


def owned(x):
    """A copy of ``x`` in memory Dr.Jit allocated (arrays made from numpy may map its
    memory; a change of its alignment between calls makes a frozen function re-trace)."""
    y = x + dr.opaque(type(x), 0, 1) if dr.width(x) else x
    dr.eval(y)
    return y
