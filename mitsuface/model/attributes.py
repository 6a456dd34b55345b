"""Facial attributes as directions in coefficient space (paper section 3, "Facial attributes").

From labelled exemplars the paper forms ΔS = Σ μ_i (S_i − S̄) (and ΔT likewise), μ_i the
(centred) label of face i.  Because every S_i − S̄ lies in the span of the model, ΔS is a
vector of coefficient changes, and so are the directions learned here.  Adding
``strength * direction`` to a face's coefficients adds (or subtracts) the attribute.

To keep the other attributes as constant as possible (paper: "keeping all other
parameters constant"), :func:`apply_attribute` can remove from the direction its
components along the others (Gram-Schmidt in coefficient space, which is the Mahalanobis
metric of the prior).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Attribute", "attribute_from_labels", "attribute_from_pairs", "orthogonalised"]


@dataclass(frozen=True, eq=False)
class Attribute:
    """An attribute direction.

    Attributes:
        name: e.g. ``"fullness"``, ``"smile"``.
        shape: (k_shape,) change of shape coefficients for strength 1 (std units).
        color: (k_color,) change of colour coefficients for strength 1.
        expression: (k_expr,) change of expression weights for strength 1.
        description: how the attribute was defined (labels, source).
        unit: what strength 1 means (e.g. "one standard deviation of the label").
    """

    name: str
    shape: np.ndarray
    color: np.ndarray
    expression: np.ndarray
    description: str = ""
    unit: str = ""

    def __post_init__(self) -> None:
        for key in ("shape", "color", "expression"):
            v = np.asarray(getattr(self, key), dtype=np.float32).reshape(-1)
            if not np.all(np.isfinite(v)):
                raise ValueError(f"attribute {self.name!r}: {key} direction has NaN/inf")
            object.__setattr__(self, key, v)

    def stacked(self) -> np.ndarray:
        return np.concatenate([self.shape, self.color, self.expression])


def _centred_labels(labels) -> np.ndarray:
    mu = np.asarray(labels, dtype=np.float64).reshape(-1)
    if mu.shape[0] < 2:
        raise ValueError("an attribute needs at least two labelled exemplars")
    mu = mu - mu.mean()
    sd = mu.std()
    if sd == 0:
        raise ValueError("all labels are equal: the attribute is undefined")
    return mu / sd


def attribute_from_labels(
    name: str,
    labels,
    shape_coefficients,
    color_coefficients=None,
    expression_coefficients=None,
    *,
    description: str = "",
) -> Attribute:
    """Learn an attribute from labelled exemplars (paper: ΔS = Σ μ_i (S_i − S̄)).

    The exemplars are given by their model coefficients (m, k) (project meshes with
    ``MorphableModel.project`` first).  Labels are centred and scaled to unit standard
    deviation; the result is the regression direction in coefficient space
    ``Δc = Σ μ_i (c_i − c̄) / Σ μ_i²`` — the paper's weighted sum, normalised so that
    strength 1 moves the expected label by one standard deviation.
    """
    mu = _centred_labels(labels)

    def direction(C):
        if C is None:
            return np.zeros(0, np.float32)
        C = np.asarray(C, dtype=np.float64)
        if C.shape[0] != mu.shape[0]:
            raise ValueError(f"{C.shape[0]} coefficient rows for {mu.shape[0]} labels")
        return ((mu @ (C - C.mean(axis=0))) / (mu @ mu)).astype(np.float32)

    return Attribute(name, direction(shape_coefficients), direction(color_coefficients),
                     direction(expression_coefficients), description,
                     "one standard deviation of the label over the exemplars")


def attribute_from_pairs(
    name: str,
    before,
    after,
    *,
    space: str = "shape",
    n_shape: int = 0,
    n_color: int = 0,
    n_expression: int = 0,
    description: str = "",
) -> Attribute:
    """Learn an attribute from pairs of one person (e.g. neutral and smiling scans).

    ``before`` and ``after`` are (m, k) coefficient rows of the same people in the given
    ``space`` ("shape", "color" or "expression"); the direction is the mean difference.
    """
    B = np.asarray(before, dtype=np.float64)
    A = np.asarray(after, dtype=np.float64)
    if A.shape != B.shape or A.ndim != 2:
        raise ValueError(f"pairs must be two (m, k) arrays of equal shape, got {B.shape} and {A.shape}")
    d = (A - B).mean(axis=0).astype(np.float32)
    parts = {"shape": np.zeros(n_shape, np.float32), "color": np.zeros(n_color, np.float32),
             "expression": np.zeros(n_expression, np.float32)}
    if space not in parts:
        raise ValueError(f"space must be shape, color or expression, got {space!r}")
    parts[space] = d
    return Attribute(name, parts["shape"], parts["color"], parts["expression"], description,
                     "the mean change between the pairs")


def orthogonalised(attribute: Attribute, others: list[Attribute]) -> Attribute:
    """The attribute's direction with its components along ``others`` removed.

    Applying the result changes the others' linear predictions as little as possible
    (not at all for attributes learned by regression with uncorrelated coefficients).
    """
    def pad(a: Attribute, sizes):
        parts = [a.shape, a.color, a.expression]
        return np.concatenate([np.pad(p, (0, s - p.shape[0])) for p, s in zip(parts, sizes)])

    sizes = [max([attribute.shape.shape[0]] + [o.shape.shape[0] for o in others]),
             max([attribute.color.shape[0]] + [o.color.shape[0] for o in others]),
             max([attribute.expression.shape[0]] + [o.expression.shape[0] for o in others])]
    v = pad(attribute, sizes).astype(np.float64)
    basis = []
    for o in others:
        u = pad(o, sizes).astype(np.float64)
        for b in basis:
            u -= (u @ b) * b
        n = np.linalg.norm(u)
        if n > 1e-9:
            basis.append(u / n)
    for b in basis:
        v -= (v @ b) * b
    s0, s1 = sizes[0], sizes[0] + sizes[1]
    return Attribute(attribute.name, v[:s0], v[s0:s1], v[s1:], attribute.description, attribute.unit)
