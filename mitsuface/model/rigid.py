"""Similarity transforms between point sets (Umeyama 1991).

A :class:`Similarity` maps points ``p`` to ``s R p + t`` (scale ``s`` > 0, rotation ``R``
with det +1, translation ``t``).  Registration uses it to bring a scan (its own frame and
units) into the model frame and back.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Similarity", "umeyama", "skew", "rodrigues"]


@dataclass(frozen=True, eq=False)
class Similarity:
    """``p -> scale * rotation @ p + translation``.

    Attributes:
        scale: > 0, unit-less.
        rotation: (3, 3) float64, orthonormal, det +1.
        translation: (3,) float64, in the destination frame's units.
    """

    scale: float = 1.0
    rotation: np.ndarray = None  # type: ignore[assignment]
    translation: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        R = np.eye(3) if self.rotation is None else np.asarray(self.rotation, np.float64)
        t = np.zeros(3) if self.translation is None else np.asarray(self.translation, np.float64).reshape(3)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("Similarity.rotation must be a proper rotation (3, 3)")
        if not (np.isfinite(self.scale) and self.scale > 0) or not np.all(np.isfinite(t)):
            raise ValueError(f"Similarity: scale must be > 0 and translation finite, got {self.scale}, {t}")
        object.__setattr__(self, "scale", float(self.scale))
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "translation", t)

    def apply(self, points) -> np.ndarray:
        """(n, 3) points -> (n, 3) float64 transformed points."""
        P = np.asarray(points, np.float64).reshape(-1, 3)
        return self.scale * P @ self.rotation.T + self.translation

    def apply_vectors(self, vectors) -> np.ndarray:
        """Rotate directions (normals): (n, 3) -> (n, 3), no scale or translation."""
        return np.asarray(vectors, np.float64).reshape(-1, 3) @ self.rotation.T

    def inverse(self) -> "Similarity":
        Rt = self.rotation.T
        return Similarity(1.0 / self.scale, Rt, -(Rt @ self.translation) / self.scale)

    def compose(self, first: "Similarity") -> "Similarity":
        """``self ∘ first``: apply ``first``, then ``self``."""
        return Similarity(self.scale * first.scale, self.rotation @ first.rotation,
                          self.scale * self.rotation @ first.translation + self.translation)

    def to_dict(self) -> dict:
        return {"scale": self.scale, "rotation": self.rotation.tolist(), "translation": self.translation.tolist()}

    @staticmethod
    def from_dict(d: dict) -> "Similarity":
        return Similarity(float(d["scale"]), np.asarray(d["rotation"]), np.asarray(d["translation"]))


def umeyama(source, target, weights=None, *, with_scale: bool = True) -> Similarity:
    """Least-squares similarity with ``target ≈ s R source + t`` (Umeyama 1991, eqs. 34-42).

    Args:
        source, target: (n, 3) corresponding points, n >= 3, not all collinear.
        weights: optional (n,) non-negative weights.
        with_scale: estimate the scale (otherwise s = 1: a rigid transform).
    Returns:
        The :class:`Similarity` minimising ``sum w_i |s R x_i + t - y_i|^2``.
    """
    X = np.asarray(source, np.float64).reshape(-1, 3)
    Y = np.asarray(target, np.float64).reshape(-1, 3)
    if X.shape != Y.shape or X.shape[0] < 3:
        raise ValueError(f"umeyama: need matching (n >= 3, 3) point sets, got {X.shape} and {Y.shape}")
    w = np.ones(X.shape[0]) if weights is None else np.asarray(weights, np.float64).reshape(-1)
    if w.shape[0] != X.shape[0] or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("umeyama: weights must be (n,) non-negative with a positive sum")
    w = w / w.sum()
    mx, my = w @ X, w @ Y
    Xc, Yc = X - mx, Y - my
    cov = (Yc * w[:, None]).T @ Xc
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_x = float(np.sum(w * np.sum(Xc ** 2, axis=1)))
    if var_x <= 1e-12:
        raise ValueError("umeyama: the source points coincide")
    s = float(np.trace(np.diag(D) @ S) / var_x) if with_scale else 1.0
    return Similarity(s, R, my - s * R @ mx)


def skew(v) -> np.ndarray:
    """Cross-product matrices of (..., 3) vectors, (..., 3, 3): ``skew(v) @ x == v x x``."""
    v = np.asarray(v, np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def rodrigues(w) -> np.ndarray:
    """The (3, 3) rotation by angle |w| about w (Rodrigues' formula)."""
    w = np.asarray(w, np.float64)
    th = float(np.linalg.norm(w))
    K = skew(w)
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th ** 2 * (K @ K)
