"""The morphable model evaluated in Dr.Jit, so that gradients reach the coefficients.

The crossing from numpy (``model/``) to Dr.Jit happens here and in
:mod:`mitsuface.render.variables`; nothing else in ``render/`` touches model arrays.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..model.morphable import MorphableModel

__all__ = ["DrLinear", "DrMorphableModel", "rotation_dr"]


class _LinearMap(dr.CustomOp):
    """``y = B c`` (``B`` of shape (dim, k) stored row-major, optionally blended over
    segments) with an explicit transpose for the backward pass.

    Dr.Jit's own derivative of ``block_sum(B * gather(c, col), k)`` scatter-adds all
    dim x k products into k slots (1.5 M atomic adds for the default model's shape space,
    6 ms per backward pass on two cores); ``Bᵀ g`` as a sum over contiguous rows of the
    transposed basis is a plain reduction (2.5 ms for forward and backward together).
    Index arrays are computed inside the kernels, not stored.
    """

    def eval(self, c, basis, basis_t, weights, k, dim):
        self.args = (basis, basis_t, weights, k, dim)
        return _apply(c, basis, weights, k, dim)

    def forward(self):
        basis, _, weights, k, dim = self.args
        self.set_grad_out(_apply(self.grad_in("c"), basis, weights, k, dim))

    def backward(self):
        _, basis_t, weights, k, dim = self.args
        g = self.grad_out()
        row_t = dr.arange(mi.UInt32, dim * k) % dim  # entry j * dim + d of Bᵀ belongs to row d
        if not weights:
            self.set_grad_in("c", dr.block_sum(basis_t * dr.gather(mi.Float, g, row_t), dim))
        else:
            self.set_grad_in("c", dr.concat([dr.block_sum(basis_t * dr.gather(mi.Float, w * g, row_t), dim)
                                             for w in weights]))

    def name(self):
        return "LinearMap"


def _apply(c, basis, weights, k, dim):
    idx = dr.arange(mi.UInt32, dim * k)
    col = idx % k  # entry d * k + j of B belongs to column j
    if not weights:
        eff = dr.gather(mi.Float, c, col)
    else:
        row = idx // k
        eff = dr.gather(mi.Float, weights[0], row) * dr.gather(mi.Float, c, col)
        for s in range(1, len(weights)):
            eff += dr.gather(mi.Float, weights[s], row) * dr.gather(mi.Float, c, col + s * k)
    return dr.block_sum(basis * eff, k)


class DrLinear:
    """``mean + scaled_basis @ c`` in Dr.Jit, optionally blended over segments.

    Args:
        mean: (dim,) float32 (``None`` for an expression space with zero mean).
        scaled_basis: (dim, k) float32, the basis times the standard deviations.
        segment_weights: optional (S, dim // 3) soft masks; then coefficients are (S * k,)
            row-major (segment s uses entries s*k .. s*k + k - 1).
    """

    DRJIT_STRUCT = {"mean": object, "basis": object, "basis_t": object, "_w_dim": list}

    def __init__(self, mean, scaled_basis, segment_weights=None):
        B = np.ascontiguousarray(scaled_basis, dtype=np.float32)
        self.dim, self.k = B.shape
        self.mean = mi.Float(np.zeros(self.dim, np.float32) if mean is None else np.asarray(mean, np.float32))
        self.basis = mi.Float(B.reshape(-1))  # index d * k + j
        self.basis_t = mi.Float(np.ascontiguousarray(B.T).reshape(-1))  # index j * dim + d
        self.n_segments = 0
        self._w_dim = []
        if segment_weights is not None and self.k > 0:
            W = np.repeat(np.asarray(segment_weights, np.float32), 3, axis=1)  # (S, dim)
            self.n_segments = W.shape[0]
            self._w_dim = [mi.Float(W[s]) for s in range(self.n_segments)]

    def deviation(self, coefficients: mi.Float, segmented: bool = False) -> mi.Float:
        """``scaled_basis @ c`` (dim,) for a (k,) coefficient array (or (S*k,) when segmented)."""
        if self.k == 0:
            return dr.zeros(mi.Float, self.dim)
        if segmented and self.n_segments == 0:
            raise ValueError("segmented coefficients for a space without segments")
        return dr.custom(_LinearMap, coefficients, self.basis, self.basis_t, self._w_dim if segmented else [],
                         self.k, self.dim)

    def instance(self, coefficients: mi.Float, segmented: bool = False) -> mi.Float:
        return self.mean + self.deviation(coefficients, segmented)


class DrMorphableModel:
    """Shape, colour and expression spaces of a :class:`MorphableModel` on the device.

    Args:
        n_shape, n_color, n_expression: how many components to carry (``None``: all).
        segmented: also prepare per-segment evaluation (needs ``model.segments``).
    """

    DRJIT_STRUCT = {"shape": object, "color": object, "expression": object, "_vid": object}

    def __init__(self, model: MorphableModel, *, n_shape=None, n_color=None, n_expression=None,
                 segmented: bool = False):
        ks = model.shape.n_components if n_shape is None else min(n_shape, model.shape.n_components)
        kc = model.color.n_components if n_color is None else min(n_color, model.color.n_components)
        ke = model.n_expressions if n_expression is None else min(n_expression, model.n_expressions)
        segw = model.segments.weights if (segmented and model.segments is not None) else None
        self.n_vertices = model.n_vertices
        self.shape = DrLinear(model.shape.mean, model.shape.scaled_basis[:, :ks], segw)
        self.color = DrLinear(model.color.mean, model.color.scaled_basis[:, :kc], segw)
        eb = (model.expressions.scaled_basis[:, :ke] if ke > 0
              else np.zeros((model.shape.dim, 0), np.float32))
        self.expression = DrLinear(None, eb)
        self.n_segments = model.segments.n_segments if segw is not None else 0
        self._vid = dr.arange(mi.UInt32, self.n_vertices)

    @property
    def sizes(self) -> dict[str, int]:
        return {"shape": self.shape.k, "color": self.color.k, "expression": self.expression.k}

    def points_mm(self, shape: mi.Float, expression: mi.Float, segmented: bool = False) -> mi.Point3f:
        """Model-frame vertex positions, (n,) Point3f, millimetres."""
        flat = self.shape.instance(shape, segmented)
        if self.expression.k > 0:
            flat = flat + self.expression.deviation(expression)
        i = self._vid * 3
        return mi.Point3f(dr.gather(mi.Float, flat, i), dr.gather(mi.Float, flat, i + 1),
                          dr.gather(mi.Float, flat, i + 2))

    def albedo(self, color: mi.Float, segmented: bool = False) -> mi.Float:
        """Flat (3n,) linear RGB albedo clamped to [0, 1]."""
        return dr.clip(self.color.instance(color, segmented), 0.0, 1.0)


def rotation_dr(az: mi.Float, el: mi.Float, roll: mi.Float) -> mi.Matrix3f:
    """``Rz(roll) @ Rx(el) @ Ry(az)`` (see :mod:`mitsuface.params`) as a Dr.Jit matrix."""
    ca, sa = dr.cos(az), dr.sin(az)
    ce, se = dr.cos(el), dr.sin(el)
    cr, sr = dr.cos(roll), dr.sin(roll)
    Ry = mi.Matrix3f(ca, 0, sa, 0, 1, 0, -sa, 0, ca)
    Rx = mi.Matrix3f(1, 0, 0, 0, ce, -se, 0, se, ce)
    Rz = mi.Matrix3f(cr, -sr, 0, sr, cr, 0, 0, 0, 1)
    return Rz @ Rx @ Ry
