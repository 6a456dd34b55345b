"""The latent variables of a fit: one table (:data:`VARIABLES`), and the flat dict of
Dr.Jit arrays (``mi.Float``, one per variable) that a :class:`~mitsuface.render.face_renderer.FaceRenderer`
takes and :func:`to_variables` / :func:`from_variables` convert to and from
:class:`~mitsuface.params.RenderParameters`.

Every list of variable names is derived from :data:`VARIABLES` (its order is the
optimiser's and the frozen recordings'): :data:`VARIABLE_KEYS` here, the schedule's
``FREE_KEYS`` and ``DEFAULT_LEARNING_RATES``, the fit's ``BOUNDS``, ``IDENTITY_KEYS`` /
``IMAGE_KEYS`` and variable dataclasses, and the renderer's ``GEOMETRY_KEYS`` /
``VARIABLE_WRITES``.  This module imports Mitsuba only inside :func:`to_variables`, so
that the schedule can read the table before a variant is chosen.

The table (made from :data:`VARIABLES`):

"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..model.expressions import EXPRESSION_BOUNDS
from ..model.morphable import FaceCoefficients
from ..params import Camera, RenderParameters

if TYPE_CHECKING:
    import mitsuba as mi

__all__ = ["Variable", "VARIABLES", "VARIABLE", "VARIABLE_KEYS", "SCENE_KEYS", "to_variables",
           "from_variables", "pad"]


@dataclass(frozen=True)
class Variable:
    """One latent variable of the fit.

    Attributes:
        name: its key in the renderer's dict, the schedule's ``free`` and the optimiser.
        size: its length, as a rule (``k_s``: the renderer's shape components; ``S``: segments).
        unit: the unit of its entries (and of its learning rate and bounds).
        meaning: what it is.
        bounds: the box the guarded step clamps it to after every step (see ``relative``).
        relative: ``bounds`` are factors of the stage's starting value (focal: 0.2x..5x).
        learning_rate: the default Adam step size (a ``Stage`` may override it).
        shared: one value for all images of a fit (identity), else one per image.
        geometry: it moves the mesh (writing it rebuilds the BVH).
        written: :meth:`~mitsuface.render.face_renderer.FaceRenderer.update` writes it into the
            scene; the others (the colour transform) act on the render.
        rho_prior: it has the prior (ρ − ρ̄)²/σ_ρ² around the stage's start where the stage's
            ``EnergyWeights.sigma_rho`` gives a σ_ρ.
        components: a vector of the model's components: ``Stage.n_<name>`` sets how many are
            active (the others keep their values and get no gradient).

    The ``expression`` bounds are replaced in the fit by the stage's expression prior's bounds
    for blendshapes and lifted for an expression PCA.
    """

    name: str
    size: str
    unit: str
    meaning: str
    bounds: tuple[float, float]
    learning_rate: float
    shared: bool = False
    geometry: bool = False
    written: bool = False
    rho_prior: bool = False
    relative: bool = False
    components: bool = False


VARIABLES: tuple[Variable, ...] = (
    Variable("shape", "k_s (S*k_s per segment)", "std", "shape coefficients", (-4.0, 4.0), 0.05,
             shared=True, geometry=True, written=True, components=True),
    Variable("color", "k_c (S*k_c per segment)", "std", "colour coefficients", (-4.0, 4.0), 0.05,
             shared=True, written=True, components=True),
    Variable("expression", "k_e", "weight", "expression weights (std units for a PCA)", EXPRESSION_BOUNDS, 0.03,
             geometry=True, written=True, components=True),
    Variable("rotation", "3", "rad", "azimuth, elevation, roll", (-1.4, 1.4), 0.01, geometry=True, written=True),
    Variable("translation", "3", "mm", "model origin in the camera frame", (-5000.0, 5000.0), 3.0,
             geometry=True, written=True),
    Variable("focal", "1", "px", "focal length (at the renderer's resolution)", (0.2, 5.0), 5.0, written=True,
             relative=True),
    Variable("ambient", "3", "linear RGB", "ambient radiance", (0.0, 20.0), 0.02, written=True, rho_prior=True),
    Variable("directed", "3", "linear RGB", "directed irradiance", (0.0, 50.0), 0.05, written=True,
             rho_prior=True),
    Variable("light", "2", "rad", "light azimuth, elevation", (-1.5, 1.5), 0.03, written=True),
    Variable("gains", "3", "factor", "colour-transform gains", (0.05, 10.0), 0.01, rho_prior=True),
    Variable("offsets", "3", "linear RGB", "colour-transform offsets", (-0.5, 0.5), 0.005, rho_prior=True),
    Variable("contrast", "1", "factor", "colour contrast c", (0.0, 2.0), 0.01, rho_prior=True),
)
"""Every latent variable, in the order of the renderer's dict and the optimiser."""

VARIABLE: dict[str, Variable] = {v.name: v for v in VARIABLES}
""":data:`VARIABLES` by name."""

VARIABLE_KEYS: tuple[str, ...] = tuple(v.name for v in VARIABLES)
"""The names, in table order."""

SCENE_KEYS: frozenset[str] = frozenset(v.name for v in VARIABLES if v.written)
"""The variables written into the scene (the others act on the render)."""


def _table_rst() -> str:
    """:data:`VARIABLES` as a reStructuredText table (for the module docstring)."""
    rows = [("key", "size", "unit", "meaning")] + [(f"``{v.name}``", v.size, v.unit, v.meaning) for v in VARIABLES]
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    rule = "  ".join("=" * w for w in widths)
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    return "\n".join([rule, lines[0], rule, *lines[1:], rule, ""])


__doc__ = (__doc__ or "") + _table_rst()


def pad(v: np.ndarray, k: int) -> np.ndarray:
    """Pad with zeros or truncate the last axis to length k."""
    v = np.asarray(v, np.float32)
    if v.shape[-1] >= k:
        return v[..., :k]
    widths = [(0, 0)] * (v.ndim - 1) + [(0, k - v.shape[-1])]
    return np.pad(v, widths)


def to_variables(p: RenderParameters, sizes: dict[str, int], n_segments: int = 0,
                 camera: Camera | None = None) -> dict[str, mi.Float]:
    """Dr.Jit variables from parameters (one ``mi.Float`` per :data:`VARIABLES` entry, in its order).

    Args:
        sizes: ``{"shape": k_s, "color": k_c, "expression": k_e}`` as carried by the renderer.
        n_segments: > 0 for per-segment shape and colour coefficients.
        camera: the renderer's camera; ``focal`` is expressed at its resolution.
    """
    import mitsuba as mi

    c = p.coefficients

    def coeffs(v, k):
        v = np.asarray(v, np.float32)
        if n_segments:
            if v.ndim == 1:
                v = np.tile(v[None, :], (n_segments, 1))
            return mi.Float(pad(v, k).reshape(-1))
        if v.ndim == 2:
            raise ValueError("per-segment coefficients given to a renderer without segments")
        return mi.Float(pad(v, k))

    cam = camera or p.camera
    focal = p.camera.focal_px * cam.width_px / p.camera.width_px
    il, ct = p.illumination, p.color_transform
    return {
        "shape": coeffs(c.shape, sizes["shape"]),
        "color": coeffs(c.color, sizes["color"]),
        "expression": mi.Float(pad(c.expression, sizes["expression"])),
        "rotation": mi.Float([p.pose.azimuth_rad, p.pose.elevation_rad, p.pose.roll_rad]),
        "translation": mi.Float(list(p.pose.translation_mm)),
        "focal": mi.Float([focal]),
        "ambient": mi.Float(list(il.ambient_rgb)),
        "directed": mi.Float(list(il.directed_rgb)),
        "light": mi.Float([il.light_azimuth_rad, il.light_elevation_rad]),
        "gains": mi.Float(list(ct.gains)),
        "offsets": mi.Float(list(ct.offsets)),
        "contrast": mi.Float([ct.contrast]),
    }


def from_variables(v: dict[str, mi.Float], base: RenderParameters, n_segments: int = 0,
                   camera: Camera | None = None) -> RenderParameters:
    """Parameters from Dr.Jit variables; keys not in ``v`` keep ``base``'s values."""
    def arr(key):
        return np.asarray(v[key].numpy(), np.float64) if key in v else None

    c = base.coefficients
    shape, color, expr = c.shape, c.color, c.expression
    if "shape" in v:
        shape = arr("shape").astype(np.float32)
        if n_segments:
            shape = shape.reshape(n_segments, -1)
    if "color" in v:
        color = arr("color").astype(np.float32)
        if n_segments:
            color = color.reshape(n_segments, -1)
    if "expression" in v:
        expr = arr("expression").astype(np.float32)
    pose, cam, il, ct = base.pose, base.camera, base.illumination, base.color_transform
    if "rotation" in v:
        r = arr("rotation")
        pose = dataclasses.replace(pose, azimuth_rad=r[0], elevation_rad=r[1], roll_rad=r[2])
    if "translation" in v:
        pose = dataclasses.replace(pose, translation_mm=tuple(arr("translation")))
    if "focal" in v:
        rcam = camera or cam
        cam = dataclasses.replace(cam, focal_px=float(arr("focal")[0]) * cam.width_px / rcam.width_px)
    if "ambient" in v:
        il = dataclasses.replace(il, ambient_rgb=tuple(arr("ambient")))
    if "directed" in v:
        il = dataclasses.replace(il, directed_rgb=tuple(arr("directed")))
    if "light" in v:
        a = arr("light")
        il = dataclasses.replace(il, light_azimuth_rad=a[0], light_elevation_rad=a[1])
    if "gains" in v:
        ct = dataclasses.replace(ct, gains=tuple(arr("gains")))
    if "offsets" in v:
        ct = dataclasses.replace(ct, offsets=tuple(arr("offsets")))
    if "contrast" in v:
        ct = dataclasses.replace(ct, contrast=float(arr("contrast")[0]))
    return base.replace(coefficients=FaceCoefficients(shape, color, expr), pose=pose, camera=cam,
                        illumination=il, color_transform=ct)


