"""Expression spaces: named blendshapes (ICT, eos) or an expression PCA.

Blendshape weights are unit-less, 0 = neutral and 1 = the full expression; their prior is
a zero-mean Gaussian with standard deviation ``prior_std`` per weight.  An expression PCA is
simply a :class:`~mitsuface.model.pca.PcaModel` whose mean is zero.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Blendshapes", "ExpressionPrior", "symmetric_pairs", "EXPRESSION_BOUNDS"]

EXPRESSION_BOUNDS = (0.0, 1.0)
"""Bounds of blendshape weights shared by every fit (0 neutral, 1 the full expression;
negative weights are not expressions, weights above 1 caricature them)."""


def symmetric_pairs(names) -> np.ndarray:
    """(P, 2) int index pairs of left/right blendshapes (``xxx_L``/``xxx_R``, ``xxxLeft``/``xxxRight``)."""
    names = list(names)
    pos = {n: i for i, n in enumerate(names)}
    pairs = []
    for i, n in enumerate(names):
        for a, b in (("_L", "_R"), ("Left", "Right")):
            if n.endswith(a) and n[: -len(a)] + b in pos:
                pairs.append((i, pos[n[: -len(a)] + b]))
    return np.array(pairs, np.int64).reshape(-1, 2)


@dataclass(frozen=True)
class ExpressionPrior:
    """The prior of blendshape weights e, shared by the landmark fit and the photometric fit.

        E(e) = sum_j (e_j / std)^2 + symmetry * sum_(l,r) ((e_l - e_r) / std)^2
               + sparsity * sum_j e_j / std,        lo <= e_j <= hi

    a Gaussian of standard deviation ``std`` per weight (the paper's prior), a Gaussian on
    the difference of the left and right halves of a paired expression (faces are mostly
    symmetric: a one-sided squint or sneer must be paid for by the data), and an L1 term
    (for weights >= 0 a linear one) that makes the weights sparse, so that a neutral face
    stays neutral rather than a sum of many small expressions.  The bounds are
    :data:`EXPRESSION_BOUNDS`.  Measured on a neutral real scan (``scripts/bench_real.py``):
    with the old prior (std 0.5 alone) the landmark-only fit set one-sided expressions up to
    0.86; see the defaults' values there.

    Attributes:
        std: prior standard deviation of each weight.
        symmetry: weight of the left/right difference term (0: none).
        sparsity: weight of the L1 term (0: none).
        bounds: (lo, hi) of every weight.
    """

    std: float = 0.2
    symmetry: float = 2.0
    sparsity: float = 1.0
    bounds: tuple[float, float] = EXPRESSION_BOUNDS

    def __post_init__(self) -> None:
        if not (self.std > 0 and self.symmetry >= 0 and self.sparsity >= 0):
            raise ValueError(f"ExpressionPrior: std must be > 0, symmetry and sparsity >= 0, got {self}")
        lo, hi = (float(b) for b in self.bounds)
        if not lo < hi:
            raise ValueError(f"ExpressionPrior: bounds must be lo < hi, got {self.bounds}")
        object.__setattr__(self, "bounds", (lo, hi))

    def quadratic(self, names) -> tuple[np.ndarray, np.ndarray]:
        """(Q, q) with E(e) = e' Q e + q' e for e inside the bounds ((k, k), (k,) float64)."""
        k = len(tuple(names))
        Q = np.eye(k) / self.std ** 2
        for l, r in symmetric_pairs(names):
            d = np.zeros(k)
            d[l], d[r] = 1.0, -1.0
            Q += self.symmetry * np.outer(d, d) / self.std ** 2
        q = np.full(k, self.sparsity / self.std)
        return Q, q

    def energy(self, weights, names) -> float:
        e = np.asarray(weights, np.float64).reshape(-1)
        Q, q = self.quadratic(tuple(names)[: e.shape[0]])
        return float(e @ Q @ e + q @ np.abs(e))


@dataclass(frozen=True, eq=False)
class Blendshapes:
    """Named additive vertex displacements.

    Attributes:
        names: tuple of k names (e.g. ARKit-style ``mouthSmile_L``).
        deltas: (dim, k) float32, displacement of every coordinate per unit weight
            (the same layout as a shape vector: x1, y1, z1, x2, ...), model units.
        prior_std: standard deviation of each weight under the prior.
    """

    names: tuple[str, ...]
    deltas: np.ndarray
    prior_std: float = 0.5

    def __post_init__(self) -> None:
        d = np.asarray(self.deltas, dtype=np.float32)
        if d.ndim != 2:
            raise ValueError(f"Blendshapes: deltas must be (dim, k), got shape {d.shape}")
        names = tuple(str(n) for n in self.names)
        if len(names) != d.shape[1]:
            raise ValueError(f"Blendshapes: {len(names)} names for {d.shape[1]} blendshapes")
        if len(set(names)) != len(names):
            raise ValueError("Blendshapes: names must be unique")
        if not self.prior_std > 0:
            raise ValueError("Blendshapes: prior_std must be > 0")
        object.__setattr__(self, "deltas", np.asfortranarray(d))
        object.__setattr__(self, "names", names)

    @property
    def dim(self) -> int:
        return int(self.deltas.shape[0])

    @property
    def n_components(self) -> int:
        return int(self.deltas.shape[1])

    @property
    def scaled_basis(self) -> np.ndarray:
        """(dim, k): the displacement per unit weight (same role as PcaModel.scaled_basis)."""
        return self.deltas

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no blendshape named {name!r}; the model has: {', '.join(self.names)}") from None

    def weights(self, **named: float) -> np.ndarray:
        """A weight vector from keyword names, e.g. ``weights(jawOpen=0.5)``; (k,) float32."""
        w = np.zeros(self.n_components, np.float32)
        for name, value in named.items():
            w[self.index(name)] = value
        return w

    def deviation(self, weights=None) -> np.ndarray:
        """Displacement ``deltas @ w``; (dim,) float32."""
        if weights is None:
            return np.zeros(self.dim, np.float32)
        w = np.asarray(weights, dtype=np.float32).reshape(-1)
        if w.shape[0] > self.n_components:
            raise ValueError(f"{w.shape[0]} expression weights for {self.n_components} blendshapes")
        return self.deltas[:, : w.shape[0]] @ w

    def log_prior(self, weights) -> float:
        w = np.asarray(weights, dtype=np.float64).reshape(-1) / self.prior_std
        return float(-0.5 * np.sum(w * w) - w.shape[0] * np.log(self.prior_std * np.sqrt(2 * np.pi)))

    def truncated(self, n_components: int) -> "Blendshapes":
        k = max(0, min(int(n_components), self.n_components))
        return Blendshapes(self.names[:k], self.deltas[:, :k], self.prior_std)
