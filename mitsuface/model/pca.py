"""Principal component models (Blanz & Vetter 1999, section 3).

A :class:`PcaModel` holds the mean of a database of exemplar vectors (shape vectors
S = (x1, y1, z1, ...) or texture vectors T = (r1, g1, b1, ...)), an orthonormal basis of
principal components and their standard deviations sigma_i.  Coefficients are always in
units of standard deviations (as eos does), so that

    instance(c) = mean + basis @ (sigma * c)            (paper eq. 1 in the PCA view)
    p(c) ~ exp(-1/2 * sum_i c_i**2)                     (paper eq. 2)

and the Mahalanobis distance of a face from the average is simply ``|c|``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable, Iterable

import numpy as np

__all__ = ["PcaModel", "pca_from_data"]


@dataclass(frozen=True, eq=False)
class PcaModel:
    """A linear Gaussian model of vectors of length ``dim``.

    Attributes:
        mean: (dim,) float32, the average vector.
        basis: (dim, k) float32, orthonormal columns (the principal components).
        std: (k,) float32, standard deviation of each component, decreasing.
        total_variance: sum of all variances of the data the model was built from
            (including components that were dropped); ``None`` when unknown.
    """

    mean: np.ndarray
    basis: np.ndarray
    std: np.ndarray
    total_variance: float | None = field(default=None)

    def __post_init__(self) -> None:
        mean = np.ascontiguousarray(self.mean, dtype=np.float32).reshape(-1)
        basis = np.asarray(self.basis, dtype=np.float32)
        if basis.ndim != 2:
            raise ValueError(f"PcaModel: basis must be 2-D (dim, k), got shape {basis.shape}")
        std = np.ascontiguousarray(self.std, dtype=np.float32).reshape(-1)
        if basis.shape[0] != mean.shape[0]:
            raise ValueError(
                f"PcaModel: basis has {basis.shape[0]} rows but mean has {mean.shape[0]} entries")
        if basis.shape[1] != std.shape[0]:
            raise ValueError(
                f"PcaModel: basis has {basis.shape[1]} columns but {std.shape[0]} standard deviations")
        if np.any(~np.isfinite(std)) or np.any(std < 0):
            raise ValueError("PcaModel: standard deviations must be finite and >= 0")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "basis", np.asfortranarray(basis))
        object.__setattr__(self, "std", std)

    # ------------------------------------------------------------------ sizes
    @property
    def dim(self) -> int:
        """Length of the modelled vectors (3 x number of vertices)."""
        return int(self.mean.shape[0])

    @property
    def n_components(self) -> int:
        return int(self.std.shape[0])

    @cached_property
    def scaled_basis(self) -> np.ndarray:
        """(dim, k) float32: basis columns multiplied by their standard deviations."""
        return np.ascontiguousarray(self.basis * self.std[None, :])

    # ------------------------------------------------------------ evaluation
    def _coeffs(self, coefficients: np.ndarray | Iterable[float] | None) -> np.ndarray:
        if coefficients is None:
            return np.zeros(0, np.float32)
        c = np.asarray(coefficients, dtype=np.float32).reshape(-1)
        if c.shape[0] > self.n_components:
            raise ValueError(
                f"{c.shape[0]} coefficients given but the model has {self.n_components} components")
        if not np.all(np.isfinite(c)):
            raise ValueError("coefficients contain NaN or infinity")
        return c

    def instance(self, coefficients=None) -> np.ndarray:
        """The vector ``mean + basis @ (std * c)``; missing trailing coefficients are 0.

        Args:
            coefficients: (j,) with j <= k, in standard deviations.
        Returns:
            (dim,) float32.
        """
        c = self._coeffs(coefficients)
        j = c.shape[0]
        if j == 0:
            return self.mean.copy()
        return self.mean + self.scaled_basis[:, :j] @ c

    def deviation(self, coefficients=None) -> np.ndarray:
        """``basis @ (std * c)``: the instance minus the mean, (dim,) float32."""
        c = self._coeffs(coefficients)
        if c.shape[0] == 0:
            return np.zeros_like(self.mean)
        return self.scaled_basis[:, : c.shape[0]] @ c

    def project(self, vector: np.ndarray, n_components: int | None = None) -> np.ndarray:
        """Coefficients (in standard deviations) of the orthogonal projection of ``vector``.

        Components with zero standard deviation get coefficient 0.
        """
        v = np.asarray(vector, dtype=np.float64).reshape(-1)
        if v.shape[0] != self.dim:
            raise ValueError(f"vector has length {v.shape[0]}, the model expects {self.dim}")
        k = self.n_components if n_components is None else int(n_components)
        proj = self.basis[:, :k].T.astype(np.float64) @ (v - self.mean)
        std = self.std[:k].astype(np.float64)
        return np.divide(proj, std, out=np.zeros_like(proj), where=std > 0).astype(np.float32)

    # ------------------------------------------------------------- the prior
    @staticmethod
    def mahalanobis(coefficients) -> float:
        """Mahalanobis distance of a face from the average: ``|c|`` (c in std units)."""
        c = np.asarray(coefficients, dtype=np.float64).reshape(-1)
        return float(np.sqrt(np.sum(c * c)))

    def log_prior(self, coefficients) -> float:
        """Log of the normalised Gaussian density of the coefficients (paper eq. 2).

        The density is over the coefficient vector in standard-deviation units, so
        ``log p = -1/2 |c|^2 - j/2 log(2 pi)`` for j coefficients.
        """
        c = np.asarray(coefficients, dtype=np.float64).reshape(-1)
        return float(-0.5 * np.sum(c * c) - 0.5 * c.shape[0] * np.log(2.0 * np.pi))

    def sample(self, rng: np.random.Generator, n_components: int | None = None,
               scale: float = 1.0) -> np.ndarray:
        """Draw coefficients from the prior, N(0, scale^2 I); (k,) float32."""
        k = self.n_components if n_components is None else min(int(n_components), self.n_components)
        c = np.zeros(self.n_components, np.float32)
        c[:k] = rng.standard_normal(k) * scale
        return c

    # -------------------------------------------------------------- variance
    def variance_fraction(self, n_components: int | None = None) -> float:
        """Fraction of the database's total variance kept by the first n components."""
        k = self.n_components if n_components is None else int(n_components)
        var = self.std.astype(np.float64) ** 2
        total = self.total_variance if self.total_variance else float(var.sum())
        return float(var[:k].sum() / total) if total > 0 else 1.0

    def components_for_fraction(self, fraction: float) -> int:
        """Smallest number of components keeping at least ``fraction`` of the variance."""
        if not 0 < fraction <= 1:
            raise ValueError(f"variance fraction must be in (0, 1], got {fraction}")
        var = self.std.astype(np.float64) ** 2
        total = self.total_variance if self.total_variance else float(var.sum())
        cum = np.cumsum(var) / total
        return int(min(np.searchsorted(cum, fraction - 1e-12) + 1, self.n_components))

    def truncated(self, n_components: int) -> "PcaModel":
        """The model restricted to its first ``n_components`` components."""
        k = max(0, min(int(n_components), self.n_components))
        return PcaModel(self.mean, self.basis[:, :k], self.std[:k], self.total_variance)

    # ------------------------------------------------- the exemplar view
    def exemplar_weights(self, exemplars: np.ndarray, coefficients) -> np.ndarray:
        """Exemplar-view weights a (paper eq. 1: S = sum_i a_i S_i, sum_i a_i = 1).

        Finds the minimum-norm weights a over the m exemplar vectors (m, dim) that
        reproduce ``instance(coefficients)`` exactly when the instance lies in their
        affine span (always true for a model built from those exemplars).
        """
        X = np.asarray(exemplars, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.dim:
            raise ValueError(f"exemplars must be (m, {self.dim}), got {X.shape}")
        target = self.instance(coefficients).astype(np.float64)
        xbar = X.mean(axis=0)
        D = (X - xbar).T  # (dim, m)
        b, *_ = np.linalg.lstsq(D, target - xbar, rcond=None)
        b -= b.mean()  # the null space of D holds the all-ones vector: keep sum(b) = 0
        return (b + 1.0 / X.shape[0]).astype(np.float64)

    @staticmethod
    def from_exemplar_weights(exemplars: np.ndarray, weights) -> np.ndarray:
        """The vector ``sum_i a_i S_i`` for exemplar weights with ``sum a_i = 1``."""
        a = np.asarray(weights, dtype=np.float64).reshape(-1)
        if abs(a.sum() - 1.0) > 1e-6:
            raise ValueError(f"exemplar weights must sum to 1 (paper eq. 1), they sum to {a.sum():.6g}")
        return (a @ np.asarray(exemplars, dtype=np.float64)).astype(np.float32)


def pca_from_data(
    data: np.ndarray,
    *,
    n_components: int | None = None,
    variance_fraction: float | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> PcaModel:
    """Principal component analysis of m exemplar vectors (rows of ``data``).

    Uses the m x m Gram matrix when m is smaller than the vector length (the usual case:
    a few hundred scans of 3n ~ 10^4..10^5 numbers), so memory is O(m * dim) for the data
    and O(m^2) for the decomposition; never the dim x dim covariance.

    Args:
        data: (m, dim) exemplar vectors in correspondence.
        n_components: how many components to keep (at most m - 1).
        variance_fraction: alternatively, keep the fewest components reaching this
            fraction of the total variance.
        progress: optional callback ``progress(stage, fraction_done)``.
    Returns:
        A :class:`PcaModel` whose std are the sample standard deviations (1/(m-1)).
    """
    X = np.asarray(data, dtype=np.float32)
    if X.ndim != 2:
        raise ValueError(f"data must be (m, dim), got shape {X.shape}")
    m, dim = X.shape
    if m < 2:
        raise ValueError(f"PCA needs at least 2 exemplars, got {m}")
    if not np.all(np.isfinite(X)):
        raise ValueError("exemplar data contain NaN or infinity")
    report = progress or (lambda stage, frac: None)
    mean = X.mean(axis=0, dtype=np.float64).astype(np.float32)
    report("centring", 0.0)
    # Gram matrix in blocks of rows to bound temporary memory.
    G = np.zeros((m, m), np.float64)
    block = max(1, int(2**26 // max(dim, 1)))  # ~256 MB of float32 per block
    blocks = list(range(0, m, block))
    for bi, i0 in enumerate(blocks):
        Xi = (X[i0:i0 + block] - mean).astype(np.float64)
        for j0 in range(0, m, block):
            Xj = (X[j0:j0 + block] - mean).astype(np.float64)
            G[i0:i0 + block, j0:j0 + block] = Xi @ Xj.T
        report("gram", (bi + 1) / len(blocks))
    evals, evecs = np.linalg.eigh(G)
    order = np.argsort(evals)[::-1]
    evals = np.clip(evals[order], 0.0, None)
    evecs = evecs[:, order]
    rank = int(np.sum(evals > evals[0] * 1e-10)) if evals[0] > 0 else 0
    rank = min(rank, m - 1)
    var = evals / (m - 1)
    total = float(var.sum())
    if variance_fraction is not None:
        if not 0 < variance_fraction <= 1:
            raise ValueError(f"variance fraction must be in (0, 1], got {variance_fraction}")
        cum = np.cumsum(var[:rank]) / total
        k = int(np.searchsorted(cum, variance_fraction - 1e-12) + 1)
    else:
        k = rank if n_components is None else int(n_components)
    if k > rank:
        raise ValueError(f"asked for {k} components but the {m} exemplars span only {rank}")
    # basis = X_c^T U / s, computed block-wise over rows of X.
    s = np.sqrt(evals[:k])
    basis = np.zeros((dim, k), np.float64)
    for bi, i0 in enumerate(blocks):
        Xi = (X[i0:i0 + block] - mean).astype(np.float64)
        basis += Xi.T @ evecs[i0:i0 + block, :k]
        report("basis", (bi + 1) / len(blocks))
    basis /= s[None, :]
    # Fix the sign of each component for reproducibility: largest entry positive.
    idx = np.argmax(np.abs(basis), axis=0)
    signs = np.sign(basis[idx, np.arange(k)])
    signs[signs == 0] = 1
    basis *= signs[None, :]
    report("done", 1.0)
    return PcaModel(mean, basis.astype(np.float32), np.sqrt(var[:k]).astype(np.float32), total)
