"""Expression spaces: named blendshapes (ICT, eos) or an expression PCA.

Blendshape weights are unit-less, 0 = neutral and 1 = the full expression; their prior is
a zero-mean Gaussian with standard deviation ``prior_std`` per weight.  An expression PCA is
simply a :class:`~mitsuface.model.pca.PcaModel` whose mean is zero.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Blendshapes"]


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
