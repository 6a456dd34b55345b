"""Filling texture images (numpy): push-pull over a weighted pyramid.

Push-pull (Gortler et al. 1996, "The Lumigraph"): a weighted image pyramid is built by
averaging 2x2 blocks of ``w * x`` and ``w`` (push), then each level's holes are filled from
the next coarser level (pull), so every texel gets a value that is a smooth continuation of
the confident texels around it, with no holes and no seams at the fitted region's border.
"""
from __future__ import annotations

import numpy as np

__all__ = ["push_pull", "upsample", "downsample_weighted"]


def downsample_weighted(x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """2x2 weighted average (odd sizes padded with zero weight): (x, w) at half size."""
    H, W = w.shape
    H2, W2 = (H + 1) // 2, (W + 1) // 2
    xp = np.zeros((2 * H2, 2 * W2) + x.shape[2:], np.float64)
    wp = np.zeros((2 * H2, 2 * W2), np.float64)
    xp[:H, :W] = x * w.reshape(w.shape + (1,) * (x.ndim - 2))
    wp[:H, :W] = w
    sx = xp.reshape(H2, 2, W2, 2, *x.shape[2:]).sum(axis=(1, 3))
    sw = wp.reshape(H2, 2, W2, 2).sum(axis=(1, 3))
    return sx / np.maximum(sw, 1e-12).reshape(sw.shape + (1,) * (x.ndim - 2)), sw / 4.0


def upsample(x: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear upsampling to ``shape`` (texel centres aligned), separable (rows, then columns)."""
    H, W = shape
    h, w = x.shape[:2]
    ys = np.clip((np.arange(H) + 0.5) * h / H - 0.5, 0, h - 1)
    xs = np.clip((np.arange(W) + 0.5) * w / W - 0.5, 0, w - 1)
    y0, x0 = np.floor(ys).astype(int), np.floor(xs).astype(int)
    y1, x1 = np.minimum(y0 + 1, h - 1), np.minimum(x0 + 1, w - 1)
    ext = (1,) * (x.ndim - 2)
    fy = (ys - y0).astype(x.dtype).reshape((H, 1) + ext)
    fx = (xs - x0).astype(x.dtype).reshape((1, W) + ext)
    rows = x[y0] * (1 - fy) + x[y1] * fy  # (H, w, ...)
    return rows[:, x0] * (1 - fx) + rows[:, x1] * fx


def push_pull(x: np.ndarray, w: np.ndarray, *, min_size: int = 2, coarsest: int | None = None) -> np.ndarray:
    """Fill ``x`` (H, W[, C]) where its weight ``w`` (H, W) in [0, 1] is low.

    Each level keeps ``w * x + (1 - w) * pulled`` with ``pulled`` the coarser level
    upsampled, so a texel of weight 1 keeps its value and one of weight 0 gets the smooth
    continuation.  ``coarsest`` stops the pyramid at that size (then the result is also
    low-pass: texels of weight 0 see only structure coarser than H / coarsest).
    """
    x = np.asarray(x, np.float64)
    w = np.clip(np.asarray(w, np.float64), 0.0, 1.0)
    stop = max(min_size, coarsest or min_size)
    if min(w.shape) <= stop or w.sum() <= 0:
        total = max(w.sum(), 1e-12)
        mean = (x * w.reshape(w.shape + (1,) * (x.ndim - 2))).reshape(-1, *x.shape[2:]).sum(0) / total
        return np.broadcast_to(mean, x.shape).copy() if w.sum() > 0 else x.copy()
    xs, ws = downsample_weighted(x, w)
    coarse = push_pull(xs, np.clip(ws * 4.0, 0.0, 1.0), min_size=min_size, coarsest=coarsest)
    pulled = upsample(coarse, w.shape)
    ww = w.reshape(w.shape + (1,) * (x.ndim - 2))
    return ww * x + (1.0 - ww) * pulled
