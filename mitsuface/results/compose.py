"""A reconstruction put back into its photo: soft face masks, the camera's colour transform,
and Blanz & Vetter's ratio transfer for relighting in the photo (numpy only)."""
from __future__ import annotations

import numpy as np

from ..imaging import box_blur, composite, face_region_mask, soft_border
from ..params import LUMINANCE_WEIGHTS, ColorTransform, RenderParameters, apply_color_transform

__all__ = ["soft_face_mask", "as_photo", "ratio_transfer"]


def soft_face_mask(alpha: np.ndarray, landmarks: np.ndarray | None, *, feather_fraction: float = 0.04,
                   forehead: float = 0.25) -> np.ndarray:
    """(H, W) soft mask of the face: the render's coverage inside the landmarks' face
    region (hair and background stay the photo's), feathered over ``feather_fraction`` x
    the face size."""
    a = np.asarray(alpha, np.float64) > 0.5
    H, W = a.shape
    if landmarks is not None:
        region = face_region_mask(landmarks, W, H, forehead=forehead) > 0.5
        a &= region
        size = float(max(np.ptp(landmarks[:, 0]), np.ptp(landmarks[:, 1])))
    else:
        ys, xs = np.nonzero(a)
        size = float(max(np.ptp(xs), np.ptp(ys))) if xs.size else 1.0
    r = max(1, int(round(feather_fraction * size)))
    return np.clip(box_blur(soft_border(a, r), max(1, r // 2)), 0.0, 1.0).astype(np.float32)


def as_photo(rgb: np.ndarray, p: RenderParameters) -> np.ndarray:
    """A render as the camera saw the fit: the colour transform's offsets and contrast
    applied (its gains are already in the lights of
    :func:`mitsuface.render.relight.render_textured`), so a face shown with a grey photo is
    grey."""
    ct = p.color_transform
    return apply_color_transform(rgb, ColorTransform((1.0, 1.0, 1.0), ct.offsets, ct.contrast))


def ratio_transfer(photo: np.ndarray, relit: np.ndarray, as_fitted: np.ndarray, mask: np.ndarray,
                   p: RenderParameters, *, floor: float = 0.02, max_ratio: float = 4.0,
                   max_chroma: float = 1.5, smooth_px: int = 1) -> np.ndarray:
    """Blanz & Vetter's relighting in the photo: ``photo * relit / as_fitted`` inside the
    mask (both linear renders of the same textured face at the fitted pose, the second
    under the fitted light, before the colour transform of ``p``), so the photo's own
    detail -- hair strands, pores the texture lost -- stays and only the lighting changes.

    The ratio multiplies the photo as it is (for a grey photo, contrast ~ 0, the luminance
    ratio, so it stays grey).  Taking the fitted offsets off first, ``(photo - o) * ratio +
    o``, would be exact for a right offset, but the offsets are one number per channel for
    the whole photo and, where the photo is darker than they imply (dark hair), the ratio
    amplified their error into colour (a blue patch on the demo's fringe); as it is, the
    error is o (ratio - 1), |o| <= 0.03 on the demo.  It is taken of
    the renders box-filtered over ``smooth_px`` (their Monte Carlo noise would otherwise
    multiply the photo), its luminance clipped to ``max_ratio`` and each channel's change
    of colour to ``max_chroma`` (where the photo is not what the render shows -- hair at
    the mask's edge -- a per-channel ratio paints colours); where the fitted render is darker
    than ``floor`` to ``4 floor`` (inside the mouth, in the fitted light's shadows) a ratio
    says nothing and the relit render itself is blended in.
    """
    ct = p.color_transform
    rel = box_blur(np.asarray(relit, np.float64), smooth_px)
    fit = box_blur(np.asarray(as_fitted, np.float64), smooth_px)
    L = np.asarray(LUMINANCE_WEIGHTS)
    lum_ratio = np.clip((rel @ L) / np.maximum(fit @ L, floor), 0.0, max_ratio)[..., None]
    if ct.contrast < 0.05:
        ratio = np.repeat(lum_ratio, 3, -1)
    else:  # per channel, its colour change relative to the luminance's held to [1/1.5, 1.5]
        chroma = (rel / np.maximum(fit, floor)) / np.maximum(lum_ratio, 1e-6)
        ratio = lum_ratio * np.clip(chroma, 1.0 / max_chroma, max_chroma)
    lum = fit.mean(axis=-1, keepdims=True)
    w = np.clip((lum - floor) / (3.0 * floor), 0.0, 1.0)
    out = w * np.asarray(photo, np.float64) * ratio + (1.0 - w) * as_photo(relit, p)
    return composite(photo, out.astype(np.float32), mask)
