"""Segmented morphable models (paper section 3, "Segmented morphable model").

The face is divided into regions (eyes, nose, mouth and the rest).  Each region has its
own shape and texture coefficients; the instance is the blend

    S(v) = sum_s w_s(v) * (mean(v) + B(v) @ (sigma * c_s))

with per-vertex weights w_s(v) >= 0 that sum to 1 and fall off smoothly in a transition
zone at each border, so no seam shows.  With the same coefficients in every segment the
blend equals the global instance exactly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Segmentation", "segmentation_from_centres", "smoothstep"]


def smoothstep(x: np.ndarray) -> np.ndarray:
    """C1 step from 0 (x <= 0) to 1 (x >= 1)."""
    t = np.clip(x, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True, eq=False)
class Segmentation:
    """Soft vertex masks of the model's regions.

    Attributes:
        names: tuple of segment names, e.g. ``("eyes", "nose", "mouth", "rest")``.
        weights: (n_segments, n_vertices) float32, >= 0, columns sum to 1.
    """

    names: tuple[str, ...]
    weights: np.ndarray

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, dtype=np.float32)
        names = tuple(str(n) for n in self.names)
        if w.ndim != 2 or w.shape[0] != len(names):
            raise ValueError(f"Segmentation: weights must be ({len(names)}, n_vertices), got {w.shape}")
        if np.any(w < -1e-6) or not np.allclose(w.sum(axis=0), 1.0, atol=1e-4):
            raise ValueError("Segmentation: weights must be >= 0 and sum to 1 at every vertex")
        object.__setattr__(self, "weights", np.ascontiguousarray(np.clip(w, 0, None)))
        object.__setattr__(self, "names", names)

    @property
    def n_segments(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no segment named {name!r}; the model has: {', '.join(self.names)}") from None

    def coordinate_weights(self) -> np.ndarray:
        """(n_segments, 3 * n_vertices) float32: the weights repeated for x, y, z."""
        return np.repeat(self.weights, 3, axis=1)

    def blend(self, mean: np.ndarray, scaled_basis: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
        """Blend per-segment instances of one linear model.

        Args:
            mean: (3n,) the model mean.
            scaled_basis: (3n, k) basis times standard deviations.
            coefficients: (n_segments, j) with j <= k, one row per segment.
        Returns:
            (3n,) float32.
        """
        c = np.asarray(coefficients, dtype=np.float32)
        if c.ndim != 2 or c.shape[0] != self.n_segments:
            raise ValueError(
                f"segment coefficients must be ({self.n_segments}, j), got shape {c.shape}")
        j = c.shape[1]
        dev = scaled_basis[:, :j] @ c.T  # (3n, n_segments)
        w = self.coordinate_weights()  # (n_segments, 3n)
        return mean + np.einsum("ds,sd->d", dev, w)


def segmentation_from_centres(
    vertices: np.ndarray,
    centres: dict[str, np.ndarray],
    *,
    radius_mm: dict[str, float],
    transition_mm: float,
    rest_name: str = "rest",
) -> Segmentation:
    """Segments as balls around region centres with smooth borders.

    Each named region is the set of vertices within ``radius_mm[name]`` of any of its
    centre points (a (p, 3) array), with weight falling from 1 to 0 across a transition
    zone of ``transition_mm``; the remaining weight goes to ``rest_name``.  Where regions
    overlap their weights are renormalised.

    Args:
        vertices: (n, 3) reference mesh (e.g. the model mean), model units (mm).
    """
    V = np.asarray(vertices, dtype=np.float64)
    names = list(centres)
    raw = []
    for name in names:
        pts = np.asarray(centres[name], dtype=np.float64).reshape(-1, 3)
        d = np.min(np.linalg.norm(V[:, None, :] - pts[None, :, :], axis=2), axis=1)
        raw.append(1.0 - smoothstep((d - radius_mm[name]) / transition_mm))
    R = np.array(raw)  # (s, n)
    total = R.sum(axis=0)
    over = total > 1.0
    R[:, over] /= total[over]
    rest = 1.0 - R.sum(axis=0)
    W = np.vstack([R, rest[None, :]]).astype(np.float32)
    return Segmentation(tuple(names) + (rest_name,), W)
