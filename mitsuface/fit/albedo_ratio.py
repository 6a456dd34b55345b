"""The smooth albedo the colour model cannot hold, divided out of the photo for the shape.

The residual of a real face has two parts: the photo's albedo differs from the colour
model's (stubble darkening the chin and the upper lip, brows, blotches, the capture's own
shading), and its shading differs from the fit's (what the shape, pose and light still
have wrong).  Only the second says anything about the shape.  Fitted against both, the
image term bends the shape to explain a darker chin as a chin turned away from the light
(measured on the real scan, ``scripts/bench_real.py``'s ``now_by_region``: the mouth and
chin and the forehead got worse where the stubble and the hairline are).

In the log ratio of photo and render, L = log T − log R = log(A_photo / A_model) +
log(S_photo / S_fit), :func:`smooth_log_albedo_ratio` takes the part that varies slowly
over the face (a Gaussian over the face's pixels) for albedo; the shape stages fit the
photo with it divided out, T · exp(−L_smooth), estimated once at each stage's start.  What
stays is the fine structure: where the shading of the nose, the eye sockets, the lips and
the cheekbones differs from the fit's.  The slow part of a shading error stays with the
landmarks and the light stage (it is fixed within a stage: a stage that moved the face's
overall shading would see the change).  The image term keeps its σ_I, estimated before
the division.

Measured on the real scan, NoW median over the four views, seeds 0 and 1 (mean of the
views; the landmark-only start 1.004 mm), dividing in the coarse, medium and fine stages:
without the division 1.005 and 1.012 mm, with σ = 24 px at 256² 0.969 and 0.969 (σ = 12:
0.977 and 0.988; σ = 48: 0.984 on seed 0); the default schedule divides in the medium and
fine stages only (0.959 and 0.971, :data:`~mitsuface.fit.schedule._SHAPE_WEIGHTS`).  A
Retinex separation (the ratio's large pixel-to-pixel differences taken for albedo and
integrated by a Poisson solve) made it worse (1.2-1.5 mm frontal): the skin's texture is
all large differences at the pixel scale, and the integration of a thresholded gradient
field makes smooth fields of its own that the shape then fits.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["smooth_log_albedo_ratio", "masked_blur"]

_FLOOR = 1e-3
"""Linear RGB below which a pixel's log is clamped (a black level)."""


def masked_blur(x: np.ndarray, mask: np.ndarray, sigma_px: float) -> np.ndarray:
    """``x`` smoothed by a Gaussian over ``mask``'s pixels only (normalised convolution:
    pixels outside the mask do not bleed in).

    Args:
        x: (H, W, C) float.
        mask: (H, W) bool.
        sigma_px: the Gaussian's σ in pixels.

    Returns:
        (H, W, C) float64; outside the mask, the nearby mask pixels' weighted mean (or 0
        far from it).
    """
    m = mask.astype(np.float64)
    norm = np.maximum(ndimage.gaussian_filter(m, sigma_px, mode="constant"), 1e-9)
    return np.stack([ndimage.gaussian_filter(x[..., c] * m, sigma_px, mode="constant") / norm
                     for c in range(x.shape[2])], axis=-1)


def smooth_log_albedo_ratio(target: np.ndarray, render: np.ndarray, mask: np.ndarray,
                            sigma_px: float) -> np.ndarray:
    """The slowly varying part of log(T / R) over ``mask``, taken for albedo.

    Args:
        target: (H, W, 3) the photo, linear RGB.
        render: (H, W, 3) the fit's render of the same pixels, linear RGB (with enough
            samples that its noise does not matter after the smoothing).
        mask: (H, W) bool, the face's pixels (occluders left out).
        sigma_px: σ of the Gaussian, in pixels of these images.

    Returns:
        (H, W, 3) float32: 0 outside ``mask``; inside it the smoothed log ratio less its
        median over the mask, so that the skin the colour model does hold keeps its
        brightness and the overall colour stays the colour model's and the light's to fit.
    """
    out = np.zeros(target.shape, np.float32)
    if mask.sum() < 10:
        return out
    log_ratio = np.log(np.maximum(target, _FLOOR)) - np.log(np.maximum(render, _FLOOR))
    smooth = masked_blur(log_ratio, mask, sigma_px)
    smooth -= np.median(smooth[mask], axis=0)
    out[mask] = smooth[mask]
    return out
