"""Making new faces from coefficients (Blanz & Vetter 1999, sections 3 and 6).

Plain functions over :class:`~mitsuface.model.morphable.FaceCoefficients`; none of them
changes its input.  Coefficient vectors of different lengths are padded with zeros (a
missing trailing coefficient means "at the average") and, where a model is given,
truncated to the model's number of components.

* :func:`random_face` — a face drawn from the model's prior (paper eq. 2);
* :func:`at_distance` — the same face moved along its ray from the average to a chosen
  Mahalanobis distance (plausibility);
* :func:`average_face` — the mean face;
* :func:`morph` — linear interpolation (and extrapolation) between two faces;
* :func:`caricature` / :func:`anti_face` — the deviation from the average scaled
  (paper: "caricatures" and "anti-faces" across the average);
* :func:`apply_attribute` — add a learned attribute (paper: "facial attributes"),
  optionally orthogonalised against the model's other attributes.
"""
from __future__ import annotations

import numpy as np

from .attributes import Attribute, orthogonalised
from .expressions import Blendshapes
from .morphable import FaceCoefficients, MorphableModel

__all__ = ["random_face", "at_distance", "average_face", "morph", "caricature", "anti_face",
           "apply_attribute", "edit_coefficients", "fit_length", "EXPRESSION_ACTIVE_PROBABILITY"]

EXPRESSION_ACTIVE_PROBABILITY = 0.2
"""Chance that one blendshape is active in a random expression (see random_face)."""


def fit_length(v: np.ndarray, k: int) -> np.ndarray:
    """Pad with zeros or truncate the last axis of ``v`` to length ``k`` (float32 copy)."""
    v = np.asarray(v, np.float32)
    if v.shape[-1] >= k:
        return v[..., :k].copy()
    pad = [(0, 0)] * (v.ndim - 1) + [(0, k - v.shape[-1])]
    return np.pad(v, pad)


def _common(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bring two coefficient arrays (1-D or per-segment 2-D) to one shape."""
    k = max(a.shape[-1], b.shape[-1])
    a, b = fit_length(a, k), fit_length(b, k)
    if a.ndim != b.ndim:  # one global, one per segment: repeat the global row
        if a.ndim == 1:
            a = np.broadcast_to(a, b.shape).copy()
        else:
            b = np.broadcast_to(b, a.shape).copy()
    elif a.ndim == 2 and a.shape[0] != b.shape[0]:
        raise ValueError(f"faces have {a.shape[0]} and {b.shape[0]} segment rows")
    return a, b


def random_face(model: MorphableModel, rng: np.random.Generator, *, scale: float = 1.0,
                n_shape: int | None = None, n_color: int | None = None,
                expression_scale: float = 0.0) -> FaceCoefficients:
    """A face drawn from the model's prior.

    Shape and colour coefficients are N(0, scale^2) in standard deviations for the first
    ``n_shape`` / ``n_color`` components (all by default) and 0 beyond.

    Expressions (only when ``expression_scale > 0``): for blendshapes, each weight is
    active with probability :data:`EXPRESSION_ACTIVE_PROBABILITY` and then
    ``|N(0, prior_std^2)| * expression_scale``, clipped to [0, 1] (blendshape weights are
    meaningful in [0, 1]; a random *sparse* mix looks like an expression, a dense one like
    a grimace); for an expression PCA, N(0, expression_scale^2) per component.

    Args:
        model: the morphable model.
        rng: a numpy Generator (seed it for reproducible faces).
        scale: standard deviation of the identity coefficients (1 = the prior).
        n_shape, n_color: how many leading components to draw (None: all).
        expression_scale: 0 keeps the neutral expression.
    Returns:
        FaceCoefficients with full-length shape (k_s,), colour (k_c,) and expression (k_e,).
    """
    if scale < 0 or expression_scale < 0:
        raise ValueError(f"scales must be >= 0, got scale={scale}, expression_scale={expression_scale}")
    shape = model.shape.sample(rng, n_shape, scale)
    color = model.color.sample(rng, n_color, scale)
    k_e = model.n_expressions
    expr = np.zeros(k_e, np.float32)
    if expression_scale > 0 and k_e:
        ex = model.expressions
        if isinstance(ex, Blendshapes):
            active = rng.uniform(size=k_e) < EXPRESSION_ACTIVE_PROBABILITY
            w = np.abs(rng.standard_normal(k_e)) * ex.prior_std * expression_scale
            expr = np.clip(np.where(active, w, 0.0), 0.0, 1.0).astype(np.float32)
        else:
            expr = (rng.standard_normal(k_e) * expression_scale).astype(np.float32)
    return FaceCoefficients(shape, color, expr)


def at_distance(c: FaceCoefficients, mahalanobis: float) -> FaceCoefficients:
    """The face on the ray from the average through ``c`` at a given Mahalanobis distance.

    Scales the shape and colour coefficients together so that
    ``sqrt(|shape|^2 + |color|^2) == mahalanobis`` (the distance
    :meth:`MorphableModel.mahalanobis` measures; the expression is unchanged).  Under the
    prior, |c| of k coefficients is about sqrt(k): typical faces lie near that radius.

    Raises:
        ValueError: for a negative distance, or for the average face (no direction).
    """
    if mahalanobis < 0:
        raise ValueError(f"Mahalanobis distance must be >= 0, got {mahalanobis}")
    r = float(np.sqrt(np.sum(c.shape.astype(np.float64) ** 2) + np.sum(c.color.astype(np.float64) ** 2)))
    if r == 0:
        if mahalanobis == 0:
            return c
        raise ValueError("the average face has no direction to move along")
    f = mahalanobis / r
    return c.replace(shape=c.shape * f, color=c.color * f)


def average_face(model: MorphableModel) -> FaceCoefficients:
    """The mean face: all coefficients 0 (neutral expression)."""
    return model.mean_coefficients()


def morph(a: FaceCoefficients, b: FaceCoefficients, t: float) -> FaceCoefficients:
    """Linear interpolation ``(1 - t) a + t b`` of all coefficients (paper section 3).

    ``t`` = 0 gives ``a``, 1 gives ``b``; values outside [0, 1] extrapolate (t = 2 is
    ``b`` exaggerated away from ``a``).  Shorter vectors are zero-padded; a global face is
    repeated per segment when the other is segmented.
    """
    t = float(t)
    out = {}
    for key in ("shape", "color", "expression"):
        x, y = _common(getattr(a, key), getattr(b, key))
        out[key] = (1.0 - t) * x + t * y
    return FaceCoefficients(**out)


def caricature(c: FaceCoefficients, factor: float, *, include_expression: bool = False) -> FaceCoefficients:
    """The deviation from the average face multiplied by ``factor``.

    Because coefficients measure the deviation from the mean, this is ``factor * c``:
    factor > 1 exaggerates the face's distinctive features (a caricature), 0 gives the
    average, -1 the anti-face (on the other side of the average at the same distance).
    The expression is kept unless ``include_expression``.
    """
    f = float(factor)
    expr = c.expression * f if include_expression else c.expression
    return c.replace(shape=c.shape * f, color=c.color * f, expression=expr)


def anti_face(c: FaceCoefficients) -> FaceCoefficients:
    """The anti-face: ``caricature(c, -1)`` (identity only; the expression is kept)."""
    return caricature(c, -1.0)


def _direction(model: MorphableModel, name: str, keep_others: bool) -> Attribute:
    a = model.attribute(name)
    if keep_others:
        others = [o for o in model.attributes if o.name != name]
        if others:
            a = orthogonalised(a, others)
    return a


def apply_attribute(model: MorphableModel, c: FaceCoefficients, name: str, strength: float,
                    keep_others: bool = True) -> FaceCoefficients:
    """Add ``strength`` times the model's attribute ``name`` to a face.

    Args:
        model: holds the attribute (``model.attribute(name)``).
        c: the face (global or per segment: the change is added to every segment row).
        strength: in the attribute's unit (for attributes learned from labels, 1 = one
            standard deviation of the label; for expression attributes, 1 = the full
            blendshape weights).  Negative strengths remove the attribute.
        keep_others: remove from the direction its components along the model's other
            attributes (Gram–Schmidt in coefficient space, the prior's metric), so that
            their values stay as constant as possible (paper: "keeping all other
            parameters constant").
    Returns:
        New coefficients, truncated to the model's component counts.
    """
    a = _direction(model, name, keep_others)
    s = float(strength)
    sizes = {"shape": model.shape.n_components, "color": model.color.n_components,
             "expression": model.n_expressions}
    out = {}
    for key, k in sizes.items():
        cur = getattr(c, key)
        d = getattr(a, key)
        if d.size == 0 or not np.any(d):
            out[key] = cur
            continue
        m = min(max(cur.shape[-1], d.shape[0]), k)
        out[key] = fit_length(cur, m) + s * fit_length(d, m)
    return FaceCoefficients(**out)


def edit_coefficients(model: MorphableModel, c: FaceCoefficients, attributes: dict[str, float] | None = None,
                      expressions: dict[str, float] | None = None, *, keep_others: bool = True) -> FaceCoefficients:
    """Attribute edits (added, :func:`mitsuface.model.synthesis.apply_attribute`) and
    expression edits: a blendshape name (``jawOpen``) or a left/right pair by its base name
    (``mouthSmile`` = ``mouthSmile_L`` + ``_R``) is *set* to the weight; an expression
    attribute of the model (``smile``, ``frown``, ``mouth_open``) is added.

    Raises:
        ValueError: an unknown name (the message lists the known ones).
    """
    for name, s in (attributes or {}).items():
        c = apply_attribute(model, c, name, float(s), keep_others=keep_others)
    names = list(model.expressions.names) if model.expressions is not None else []
    attrs = [a.name for a in model.attributes]
    for name, w in (expressions or {}).items():
        ids = [i for i, n in enumerate(names) if n == name or n in (f"{name}_L", f"{name}_R")]
        if ids:
            e = np.array(c.expression, np.float32, copy=True)
            if e.shape[0] < len(names):
                e = np.pad(e, (0, len(names) - e.shape[0]))
            e[ids] = float(w)
            c = c.replace(expression=e)
        elif name in attrs:
            c = apply_attribute(model, c, name, float(w), keep_others=keep_others)
        else:
            raise ValueError(f"--expression {name!r}: not a blendshape or expression attribute of the model "
                             f"(attributes {attrs}; blendshapes e.g. {names[:6]})")
    return c
