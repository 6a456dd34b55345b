"""Where the skin is skin: the pixels of a photo's face region that show lit skin.

The colour model holds a smooth skin albedo; the face's eyes, brows, lips and nostrils
(:func:`feature_mask`, from the 68 landmarks), pixels too dark to show shading (a face in
shadow) and pixels whose chromaticity is far from the face's own (a mask, paint, a
hand) are none of it.  :func:`skin_mask` is the rest; :func:`skin_fraction` says how
much of the face region it leaves.  A photo with less than :data:`SKIN_MIN_FRACTION` left
has nothing to tell the shape: the fit keeps the landmark fit's shape for it
(:func:`~mitsuface.fit.photos.fit_photos`).

Images are linear float32 RGB (H, W, 3) at the resolution of the landmarks' pixels.
"""
from __future__ import annotations

import numpy as np

from ..params import LUMINANCE_WEIGHTS

__all__ = ["SKIN_MIN_FRACTION", "feature_mask", "skin_mask", "skin_fraction"]

SKIN_MIN_FRACTION = 0.2
"""Below this fraction of the face region left as skin the image does not move the shape.
The real scan in the 12 conditions of ``scripts/bench_conditions.py``'s choosing half keeps
0.54-0.78 (the features take about a tenth, the side in shadow the rest); the mean face lit
from the front-side 0.80; in shadow or under blue paint 0 (``tests/test_skin.py``)."""

LUMINANCE_FLOOR = 0.004
"""Linear luminance below which a pixel shows no shading (sRGB 12 / 255)."""
LIT_FRACTION_OF_BRIGHT = 0.06
"""A pixel is lit when brighter than this fraction of the photo's bright pixels
(its 99th luminance percentile): relative, so an underexposed photo is not all shadow."""
CHROMA_TOLERANCE = 0.06
"""The largest distance in rg-chromaticity from the face's median for a pixel of skin
(lips and a tan are within it; a blue or white mask, green paint are not)."""
SKIN_RED = (0.36, 0.8)
"""The range of skin's red chromaticity r / (r + g + b) in a photo, for any skin under lights
of 3000-7500 K (linear RGB; grey is 1/3); with the green below the red.  A face whose own median
lies outside it (a white, blue or green mask or paint under a neutral light) has no skin."""


def _polygon(draw, points: np.ndarray, grow: float) -> None:
    c = points.mean(0)
    draw.polygon([tuple(p) for p in c + (points - c) * grow], fill=255)


def feature_mask(landmarks: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) float32, 1 on the eyes, brows, lips and nostrils (the albedo the colour model
    lacks), each landmark polygon enlarged about its centre; the brows a band of a sixth
    of the inter-ocular distance."""
    from PIL import Image, ImageDraw

    lm = np.asarray(landmarks, np.float64)
    im = Image.new("L", (width, height), 0)
    d = ImageDraw.Draw(im)
    iod = float(np.linalg.norm(lm[36:42].mean(0) - lm[42:48].mean(0)))
    _polygon(d, lm[36:42], 1.6)
    _polygon(d, lm[42:48], 1.6)
    _polygon(d, lm[48:60], 1.25)
    _polygon(d, lm[[30, 31, 32, 33, 34, 35]], 1.2)
    band = max(1, int(round(iod / 6)))
    for a, b in ((17, 21), (22, 26)):
        d.line([tuple(p) for p in lm[a:b + 1]], fill=255, width=band, joint="curve")
    return np.asarray(im, np.float32) / 255.0


def skin_mask(image: np.ndarray, landmarks: np.ndarray, region: np.ndarray, *, grey: bool = False) -> np.ndarray:
    """(H, W) float32 in [0, 1]: ``region`` (the face region, e.g.
    :func:`~mitsuface.imaging.face_region_mask`) without the features, the unlit pixels and
    the pixels of another colour than the face's.  A ``grey`` photo has no colour to tell
    skin by: only the features and the unlit pixels are left out."""
    img = np.asarray(image, np.float32)
    h, w = img.shape[:2]
    keep = np.asarray(region, np.float32) * (1.0 - feature_mask(landmarks, w, h))
    lum = img @ np.asarray(LUMINANCE_WEIGHTS, np.float32)
    bright = float(np.percentile(lum, 99)) if lum.size else 0.0
    lit = lum > max(LUMINANCE_FLOOR, LIT_FRACTION_OF_BRIGHT * bright)
    cand = (keep > 0.5) & lit
    if cand.sum() < 10:
        return np.zeros((h, w), np.float32)
    if grey:
        return (keep * lit).astype(np.float32)
    rg = img[..., :2] / np.maximum(img.sum(-1, keepdims=True), 1e-6)
    ref = np.median(rg[cand], axis=0)
    if not (SKIN_RED[0] <= ref[0] <= SKIN_RED[1] and ref[1] < ref[0]):
        return np.zeros((h, w), np.float32)
    near = np.linalg.norm(rg - ref, axis=-1) < CHROMA_TOLERANCE
    return (keep * (lit & near)).astype(np.float32)


def skin_fraction(image: np.ndarray, landmarks: np.ndarray, region: np.ndarray, *, grey: bool = False) -> float:
    """The share of the face region (``region`` > 0.5) that :func:`skin_mask` keeps."""
    n = float((np.asarray(region) > 0.5).sum())
    return float((skin_mask(image, landmarks, region, grey=grey) > 0.5).sum()) / n if n else 0.0
