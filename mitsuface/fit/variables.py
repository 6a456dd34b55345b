"""The latent variables of a fit as values, and their names at the optimiser.

Shape and colour coefficients are shared by all images (:class:`IdentityVariables`); pose,
focal length, illumination, colour transform and expression belong to each image
(:class:`ImageVariables`; paper section 4, "multiple images").  Which variable is which,
its size, unit, bounds and learning rate are the table
:data:`~mitsuface.render.variables.VARIABLES`; every key list here is derived from it.

At the optimiser each free variable has a flat name (:func:`flat_name`): its key for a
shared one (``"shape"``), ``"<image>.<key>"`` for one of an image (``"0.rotation"``).
:func:`flat_name` makes them and :func:`parse_flat_name` reads them; nothing else does.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Sequence

import drjit as dr
import numpy as np

from ..model.expressions import Blendshapes
from ..model.morphable import MorphableModel
from ..render.variables import VARIABLE, VARIABLES
from .runtime import owned
from .schedule import Stage

__all__ = ["IDENTITY_KEYS", "IMAGE_KEYS", "RHO_KEYS", "COMPONENT_KEYS", "BOUNDS", "IdentityVariables",
           "ImageVariables", "FitVariables", "flat_name", "parse_flat_name", "variable_bounds", "component_masks",
           "masked_renderer_dict"]

IDENTITY_KEYS: tuple[str, ...] = tuple(v.name for v in VARIABLES if v.shared)
"""The variables all images share (``shape``, ``color``)."""
IMAGE_KEYS: tuple[str, ...] = tuple(v.name for v in VARIABLES if not v.shared)
"""The variables of each image, in table order."""
RHO_KEYS: tuple[str, ...] = tuple(v.name for v in VARIABLES if v.rho_prior)
"""The rendering variables with a prior around the stage's start (where σ_ρ is given)."""
COMPONENT_KEYS: tuple[str, ...] = tuple(v.name for v in VARIABLES if v.components)
"""The coefficient vectors whose active components a stage chooses (``Stage.n_<key>``)."""
BOUNDS: dict[str, tuple[float, float]] = {v.name: v.bounds for v in VARIABLES if not v.relative}
"""Box constraints applied after every step (focal: 0.2x..5x its starting value, see
:func:`variable_bounds`).  The expression bounds are replaced by the stage's expression
prior bounds for blendshapes (the same as the landmark fit's) and lifted for an expression PCA."""


def _variables_class(name: str, keys: Sequence[str], doc: str):
    cls = dataclasses.make_dataclass(name, [(k, object) for k in keys], frozen=True)
    cls.__module__, cls.__doc__ = __name__, doc
    return cls


IdentityVariables = _variables_class("IdentityVariables", IDENTITY_KEYS, """The variables all images share:
    shape and colour coefficients (std units; (S * k,) when per segment).  Fields are ``mi.Float``,
    one per :data:`IDENTITY_KEYS` entry.""")

ImageVariables = _variables_class("ImageVariables", IMAGE_KEYS, """The variables of one image, one
    ``mi.Float`` field per :data:`IMAGE_KEYS` entry (see :mod:`mitsuface.render.variables` for
    sizes and units).""")


def flat_name(key: str, image: int | None = None) -> str:
    """The optimiser's name of variable ``key`` (of image ``image`` unless shared)."""
    return key if VARIABLE[key].shared else f"{image}.{key}"


def parse_flat_name(name: str) -> tuple[int | None, str]:
    """``(image, key)`` of an optimiser name (``image`` None for a shared variable)."""
    head, _, key = name.rpartition(".")
    return (int(head) if head else None), key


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

    def value(self, name: str):
        """The entry of optimiser name ``name``."""
        image, key = parse_flat_name(name)
        return getattr(self.identity if image is None else self.images[image], key)

    def flat(self, free: Sequence[str]) -> dict[str, object]:
        """The free entries by optimiser name, in the order of ``free`` (and of the images)."""
        names = []
        for key in free:
            names += [key] if VARIABLE[key].shared else [flat_name(key, i) for i in range(len(self.images))]
        return {n: self.value(n) for n in names}

    def with_flat(self, flat: dict[str, object]) -> "FitVariables":
        """A copy with the named entries replaced (inverse of :meth:`flat`)."""
        parts: dict[int | None, dict] = {}
        for name, v in flat.items():
            image, key = parse_flat_name(name)
            parts.setdefault(image, {})[key] = v
        ident = dataclasses.replace(self.identity, **parts.get(None, {}))
        return FitVariables(ident, tuple(dataclasses.replace(im, **parts.get(i, {}))
                                         for i, im in enumerate(self.images)))


def variable_bounds(x0: FitVariables, name: str, model: MorphableModel, stage: Stage) -> tuple[float, float]:
    """The box of optimiser variable ``name`` in a stage starting at ``x0``: the table's
    bounds, times the starting value for a relative one (focal), the stage's expression
    prior's bounds for blendshape weights and none for an expression PCA."""
    _, key = parse_flat_name(name)
    var = VARIABLE[key]
    if var.relative:
        start = float(x0.value(name).numpy()[0])
        return (var.bounds[0] * start, var.bounds[1] * start)
    if key == "expression":
        if isinstance(model.expressions, Blendshapes):
            return stage.weights.expression.bounds
        return (-math.inf, math.inf)
    return var.bounds


def _active_mask(k_total: int, k_active: int | None, n_segments: int) -> np.ndarray:
    m = np.zeros(k_total, np.float32)
    m[: (k_total if k_active is None else min(k_active, k_total))] = 1.0
    return np.tile(m, max(n_segments, 1))


def component_masks(sizes: dict[str, int], n_segments: int, stage: Stage, Float) -> dict:
    """Per :data:`COMPONENT_KEYS` entry, a ``Float`` of 1 for the stage's active components
    (the first ``stage.n_<key>``, in each segment for a shared vector) and 0 elsewhere.

    Args:
        sizes: the renderer's component counts (``{"shape": k_s, ...}``).
        n_segments: the renderer's segments (0: not segmented).
    """
    return {k: owned(Float(_active_mask(sizes[k], getattr(stage, f"n_{k}"), n_segments if VARIABLE[k].shared else 0)))
            for k in COMPONENT_KEYS}


def masked_renderer_dict(x: FitVariables, ti: int, masks: dict) -> dict:
    """Image ``ti``'s renderer variables; inactive components keep their values and get no gradient."""
    v = x.renderer_dict(ti)
    for key in COMPONENT_KEYS:
        val = v[key]
        v[key] = dr.detach(val) + (val - dr.detach(val)) * masks[key]
    return v
