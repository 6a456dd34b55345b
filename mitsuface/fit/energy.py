"""The fit's energy: its terms as plain Dr.Jit functions (paper section 4, eqs. 5-6), and
the plan that puts them together for a stage.

    E = n_eff/σ_I² · E_I + Σ α² + Σ β² + E_γ + Σ (ρ − ρ̄)²/σ_ρ² + E_F/σ_F²

with E_I a robust (Cauchy) mean error over the face's pixels (:func:`robust_image_error`),
E_γ the :class:`~mitsuface.model.expressions.ExpressionPrior` (:class:`ExpressionEnergy`)
and E_F the landmark error (:func:`landmark_error`).  Each term function takes Dr.Jit
arrays and returns a Dr.Jit Float of width 1.

A stage's :class:`EnergyPlan` (built once per stage, :meth:`EnergyPlan.of`) lists its
terms as :class:`EnergyTerm` values, in order and by name; :func:`assemble_energy`
evaluates the plan, and the names the loop reports are the plan's.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import drjit as dr
import numpy as np

from ..model.expressions import Blendshapes, symmetric_pairs
from ..model.morphable import MorphableModel
from .schedule import Stage
from .variables import RHO_KEYS, FitVariables, masked_renderer_dict

__all__ = ["image_error", "robust_image_error", "landmark_error", "sum_of_squares", "rho_prior",
           "light_chroma_prior", "ExpressionEnergy", "expression_energy", "EnergyTerm", "EnergyPlan",
           "assemble_energy", "energy_and_backward"]


def image_error(rgb, target, weight):
    """Mean squared RGB error over the weighted pixels (E_I per pixel).

    Args:
        rgb: Array3f (N pixels), the rendered and colour-transformed image, linear.
        target: Array3f (N), the input photograph at the same resolution, linear.
        weight: Float (N), >= 0: the face's coverage times the valid-image mask (detached).
    Returns:
        Float: Σ_p w_p |I_p − T_p|² / Σ_p w_p.
    """
    d = rgb - target
    sq = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    return dr.sum(weight * sq) / dr.maximum(dr.sum(weight), 1.0)


def robust_image_error(rgb, target, weight, scale):
    """Mean Cauchy error over the weighted pixels (a robust E_I per pixel).

    ρ(r) = c² log(1 + |I_p − T_p|² / c²): |I_p − T_p|² for residuals well below ``scale``
    (= c, linear RGB units; a number or a Dr.Jit Float of width 1), growing only
    logarithmically beyond it, so that pixels the model cannot explain (occluders, hair,
    highlights) pull on the fit with bounded force.

    Returns:
        Float: Σ_p w_p ρ(r_p) / Σ_p w_p.
    """
    d = rgb - target
    sq = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    c2 = float(scale) ** 2 if isinstance(scale, (int, float)) else dr.square(scale)
    return dr.sum(weight * dr.log(1.0 + sq / c2)) * c2 / dr.maximum(dr.sum(weight), 1.0)


def landmark_error(u, v, target_u, target_v, weights):
    """Σ_j w_j |proj_j − l_j|² in pixels² (E_F)."""
    du, dv = u - target_u, v - target_v
    return dr.sum(weights * (du * du + dv * dv))


def sum_of_squares(x):
    """Σ x² (the prior of coefficients in standard-deviation units)."""
    return dr.sum(x * x)


def rho_prior(x, mean, sigma: float):
    """Σ (x − ρ̄)² / σ² for a rendering variable."""
    d = x - mean
    return dr.sum(d * d) / (sigma * sigma)


def light_chroma_prior(ambient, directed, sigma: float):
    """Σ_c (a_c − ā d_c / d̄)² / (σ max(ā, 0.002 d̄))²: the ambient light's chromaticity
    drawn towards the directed light's (ā, d̄ the channel means), weaker in proportion for
    an ambient light below 0.2 % of the directed one, whose colour hardly shows (a flash
    photo).  The term is symmetric, but the directed light's colour is pinned by the lit
    skin, so in practice the ambient's colour moves.

    One illuminant lights most photographs, and the camera's white balance is in the colour
    transform; a free ambient colour instead soaks up what the colour model cannot hold in
    the shadows (hair, stubble): on the bundled photo the fit's ambient came out
    (0.015, 0.093, 0.024), a green that every relit shadow then showed.
    """
    d_mean = dr.sum(directed) / 3.0
    cd = directed / dr.maximum(d_mean, 1e-6)
    a_mean = dr.sum(ambient) / 3.0
    d = (ambient - a_mean * cd) / dr.maximum(a_mean, 0.002 * d_mean)
    return dr.sum(d * d) / (sigma * sigma)


# ------------------------------------------------------------------ a stage's energy
@dataclass(frozen=True, eq=False)
class ExpressionEnergy:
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


def expression_energy(model: MorphableModel, k: int, stage: Stage, UInt) -> ExpressionEnergy:
    """The stage's expression prior over the first ``k`` expressions (``UInt``: Dr.Jit's index type)."""
    w = stage.weights
    if not isinstance(model.expressions, Blendshapes):
        return ExpressionEnergy(1.0, 0.0, None, None, 0.0, w.expression_prior)
    ep = w.expression
    pairs = symmetric_pairs(model.expressions.names[:k])
    left = right = None
    if len(pairs) and ep.symmetry > 0:
        left, right = UInt(pairs[:, 0].astype(np.uint32)), UInt(pairs[:, 1].astype(np.uint32))
    return ExpressionEnergy(1.0 / ep.std ** 2, ep.symmetry, left, right, ep.sparsity / ep.std,
                            w.expression_prior)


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


class _Iteration:
    """What the terms of one iteration read: the inputs of :func:`assemble_energy` and each
    image's masked variables, made at its first term (its image term, which renders)."""

    def __init__(self, views, x: FitVariables, points, config: _EnergyConfig, masks: dict,
                 expr_energy: ExpressionEnergy, seeds):
        self.views, self.x, self.points, self.config = views, x, points, config
        self.masks, self.expr_energy, self.seeds = masks, expr_energy, seeds
        self._variables: dict[int, dict] = {}

    def variables(self, ti: int) -> dict:
        if ti not in self._variables:
            self._variables[ti] = masked_renderer_dict(self.x, ti, self.masks)
        return self._variables[ti]


def _image_term(it: _Iteration, term: "EnergyTerm"):
    """n_eff/σ_I² · E_I of image ``term.image``: its one render of the iteration."""
    vw, cfg = it.views[term.image], it.config
    img = vw.renderer.render_written(it.variables(term.image), seed=it.seeds[term.image], spp_grad=cfg.spp_grad)
    weight = img.interior * vw.valid
    return (robust_image_error(img.rgb, vw.target, weight, vw.sigma_image * cfg.robust_scale)
            * cfg.image_pixels / dr.square(vw.sigma_image))


def _landmark_term(it: _Iteration, term: "EnergyTerm"):
    """E_F/σ_F² of image ``term.image`` (px²/px²)."""
    vw = it.views[term.image]
    lu, lv, lw, ids = vw.landmarks
    u, vv = vw.renderer.projected_vertices(it.variables(term.image), ids, points=it.points[term.image])
    return landmark_error(u, vv, lu, lv, lw) / dr.square(vw.sigma_landmark_px)


def _expression_term(it: _Iteration, term: "EnergyTerm"):
    return it.expr_energy(it.variables(term.image)["expression"])


def _rho_term(it: _Iteration, term: "EnergyTerm"):
    return rho_prior(it.variables(term.image)[term.key], it.views[term.image].start[term.key], term.sigma)


def _light_chroma_term(it: _Iteration, term: "EnergyTerm"):
    v = it.variables(term.image)
    return light_chroma_prior(v["ambient"], v["directed"], term.sigma)


def _segment_norm(it: _Iteration) -> float:
    # per-segment coefficients: the prior is averaged over the segments, so that equal
    # coefficients in every segment cost what the global face costs
    return 1.0 / max(it.views[0].renderer.n_segments, 1)


def _shape_prior_term(it: _Iteration, term: "EnergyTerm"):
    return sum_of_squares(it.x.identity.shape * it.masks["shape"]) * (it.config.shape_prior * _segment_norm(it))


def _color_prior_term(it: _Iteration, term: "EnergyTerm"):
    return sum_of_squares(it.x.identity.color * it.masks["color"]) * (it.config.color_prior * _segment_norm(it))


@dataclass(frozen=True)
class EnergyTerm:
    """One term of a stage's energy.

    Attributes:
        name: as reported (``image0``, ``landmarks0``, ``expression_prior0``, ``rho_<key>0``,
            ``light_chroma0``, ``shape_prior``, ``color_prior``).
        evaluate: ``evaluate(iteration, term)`` -> Float of width 1 (a module-level
            function: the plan is hashed into the frozen energy's key).
        image: the image the term belongs to (-1: the shared priors).
        key, sigma: the variable and σ of a ρ prior (σ also of the light chroma prior).
    """

    name: str
    evaluate: Callable
    image: int = -1
    key: str = ""
    sigma: float = 0.0


@dataclass(frozen=True)
class EnergyPlan:
    """A stage's energy as data: its constants and its terms in order (hashable)."""

    config: _EnergyConfig
    terms: tuple[EnergyTerm, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.terms)

    @staticmethod
    def of(views: Sequence, stage: Stage) -> "EnergyPlan":
        """The plan of ``stage`` over its views (:class:`~mitsuface.fit.views.StageView`):
        per image its image term, landmarks (if it has them and the stage uses them), the
        expression prior (if the expression is free), the ρ priors of the free rendering
        variables and the light chroma prior; then the shape and colour priors."""
        cfg = _EnergyConfig.of(stage)
        terms = []
        for ti, vw in enumerate(views):
            terms.append(EnergyTerm(f"image{ti}", _image_term, ti))
            if vw.landmarks is not None and cfg.landmarks:
                terms.append(EnergyTerm(f"landmarks{ti}", _landmark_term, ti))
            if "expression" in cfg.free:
                terms.append(EnergyTerm(f"expression_prior{ti}", _expression_term, ti))
            terms += [EnergyTerm(f"rho_{key}{ti}", _rho_term, ti, key, sigma) for key, sigma in cfg.sigma_rho]
            if cfg.light_chroma > 0:
                terms.append(EnergyTerm(f"light_chroma{ti}", _light_chroma_term, ti, sigma=cfg.light_chroma))
        terms += [EnergyTerm("shape_prior", _shape_prior_term), EnergyTerm("color_prior", _color_prior_term)]
        return EnergyPlan(cfg, tuple(terms))


def assemble_energy(views: Sequence, x: FitVariables, points: Sequence, plan: EnergyPlan, masks: dict,
                    expr_energy: ExpressionEnergy, seeds: Sequence):
    """The energy of one iteration (one render per image, of the scenes
    :func:`~mitsuface.fit.views.write_views` left) and its named terms, as ``plan`` lists them.

    Args:
        views: the stage's :class:`~mitsuface.fit.views.StageView` per image.
        points: per image, its vertex positions (mm, camera frame) for the landmark term.
        masks: the stage's active components (:func:`~mitsuface.fit.variables.component_masks`).
        seeds: per image, the sampler seed (``mi.UInt32`` inside a frozen function).
    Returns:
        (total, terms): Dr.Jit Floats of width 1; ``terms`` by the plan's names.
    """
    it = _Iteration(views, x, points, plan.config, masks, expr_energy, seeds)
    terms = {t.name: t.evaluate(it, t) for t in plan.terms}
    total = None
    for t in terms.values():
        total = t if total is None else total + t
    return total, terms


def energy_and_backward(views, x, points, plan, masks, expr_energy, seeds):
    """One iteration's energy, its gradient (``dr.backward``) and the terms as one array
    ``[total, term_0, term_1, ...]`` (one host read per iteration, when it is read)."""
    total, terms = assemble_energy(views, x, points, plan, masks, expr_energy, seeds)
    dr.backward(total)
    return total, dr.concat([total] + list(terms.values()))
