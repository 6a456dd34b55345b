"""A fit folder as a reconstruction to relight, re-pose, edit and composite (numpy only).

:func:`load_fit_dir` reads what ``mitsuface fit`` wrote (``params*.json``,
``summary.json`` for the photos and the renderer, ``landmarks*.pts``, ``albedo.exr``);
:func:`edit_coefficients` applies attribute and expression edits; :func:`composite`
puts a render back into the photo with a soft mask (and, for a relit face at the fitted
pose, Blanz & Vetter's ratio transfer that keeps the photo's own detail).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.errors import InputFileError
from ..model.morphable import FaceCoefficients, MorphableModel
from ..params import RenderParameters
from .fill import box_blur, soft_border

__all__ = ["FitDir", "load_fit_dir", "edit_coefficients", "composite", "ratio_transfer", "soft_face_mask",
           "as_photo", "EDIT_SHEET"]

EDIT_SHEET = (("original", {}, {}), ("heavier", {"fullness": 1.5}, {}), ("thinner", {"fullness": -1.5}, {}),
              ("frowning", {"frown": 1.0}, {}), ("smiling", {"smile": 1.0}, {}))
"""The paper's sequence of edits (Fig. 8): name, attributes, expressions."""


@dataclass(frozen=True, eq=False)
class FitDir:
    """What a fit folder holds.

    Attributes:
        path: the folder.
        params: fitted parameters per photo (camera at the photo's resolution).
        photos: (H, W, 3) linear photos (None where the photo file is gone).
        landmarks: (68, 2) per photo (the fitted model's, as written), or None.
        texture: (R, R, 3) linear albedo (None when the fit has none).
        renderer: ``pbr`` or ``phong``.
        extra_colors: (k, 3) linear colours of the eyes, mouth and teeth from the photo
            (``extras.exr``; None: the default colours).
    """

    path: Path
    params: tuple[RenderParameters, ...]
    photos: tuple[np.ndarray | None, ...]
    landmarks: tuple[np.ndarray | None, ...]
    texture: np.ndarray | None
    renderer: str
    extra_colors: np.ndarray | None = None


def load_fit_dir(path, model: MorphableModel, *, need_texture: bool = True, need_photo: bool = False,
                 image: str | None = None) -> FitDir:
    """Read a fit folder.

    Raises:
        InputFileError: not a folder, no ``params.json``, parameters of another model, a
            corrupt texture, or a missing photo when ``need_photo``.
    """
    from ..io.image import read_image
    from ..io.landmarks import read_pts
    from .outputs import read_extras, read_texture

    d = Path(path)
    if not d.is_dir():
        raise InputFileError(d, "a fit folder written by `mitsuface fit`", "no such folder" if not d.exists() else "a file")
    if not (d / "params.json").is_file():
        raise InputFileError(d, "a fit folder with params.json", f"files {sorted(p.name for p in d.iterdir())[:8]}")
    files = [d / "params.json"] + sorted(d.glob("params_*.json"), key=lambda p: p.stem)
    params = []
    for f in files:
        p = RenderParameters.load(f)
        if p.model_id and p.model_id != model.id:
            raise InputFileError(f, f"parameters of model {model.id}", f"parameters of model {p.model_id}")
        params.append(p)
    summary = {}
    if (d / "summary.json").is_file():
        try:
            summary = json.loads((d / "summary.json").read_text())
        except (ValueError, UnicodeDecodeError):
            raise InputFileError(d / "summary.json", "the fit's summary JSON", "invalid JSON") from None
    renderer = str(summary.get("renderer", "pbr"))
    sources = [im.get("image") for im in summary.get("images", [])] if isinstance(summary.get("images"), list) else []
    if image is not None:
        sources = [image] + sources[1:]
    photos, lms = [], []
    for i, p in enumerate(params):
        src = sources[i] if i < len(sources) else None
        ph = None
        if src and Path(src).is_file():
            ph = read_image(src, allow_grey=True)
            if ph.shape[:2] != (p.camera.height_px, p.camera.width_px):
                raise InputFileError(src, f"the fitted photo ({p.camera.width_px}x{p.camera.height_px})",
                                     f"an image of {ph.shape[1]}x{ph.shape[0]}")
        elif need_photo:
            raise InputFileError(src or d / "summary.json", "the fitted photo (named in summary.json, or --image)",
                                 "no such file" if src else "no photo named")
        photos.append(ph)
        lf = d / ("landmarks.pts" if i == 0 else f"landmarks_{i}.pts")
        lms.append(read_pts(lf, expected=68) if lf.is_file() else None)
    tex = extra = None
    if need_texture:
        tex = read_texture(d / "albedo.exr", model)
        if (d / "extras.exr").is_file():
            extra = read_extras(d / "extras.exr", model)
    return FitDir(d, tuple(params), tuple(photos), tuple(lms), tex, renderer, extra)


def edit_coefficients(model: MorphableModel, c: FaceCoefficients, attributes: dict[str, float] | None = None,
                      expressions: dict[str, float] | None = None, *, keep_others: bool = True) -> FaceCoefficients:
    """Attribute edits (added, :func:`mitsuface.model.synthesis.apply_attribute`) and
    expression edits: a blendshape name (``jawOpen``) or a left/right pair by its base name
    (``mouthSmile`` = ``mouthSmile_L`` + ``_R``) is *set* to the weight; an expression
    attribute of the model (``smile``, ``frown``, ``mouth_open``) is added.

    Raises:
        ValueError: an unknown name (the message lists the known ones).
    """
    from ..model.synthesis import apply_attribute

    for name, s in (attributes or {}).items():
        c = apply_attribute(model, c, name, float(s), keep_others=keep_others)
    names = list(model.expressions.names) if model.expressions is not None else []
    attrs = [a.name for a in model.attributes]
    for name, w in (expressions or {}).items():
        ids = [i for i, n in enumerate(names) if n == name or n in (f"{name}_L", f"{name}_R")]
        if ids:
            e = np.array(c.expression, np.float32, copy=True)
            if e.shape[0] < len(names):
                e = np.pad(e, (0, len(names) - e.shape[0]))
            e[ids] = float(w)
            c = c.replace(expression=e)
        elif name in attrs:
            c = apply_attribute(model, c, name, float(w), keep_others=keep_others)
        else:
            raise ValueError(f"--expression {name!r}: not a blendshape or expression attribute of the model "
                             f"(attributes {attrs}; blendshapes e.g. {names[:6]})")
    return c


def soft_face_mask(alpha: np.ndarray, landmarks: np.ndarray | None, *, feather_fraction: float = 0.04,
                   forehead: float = 0.25) -> np.ndarray:
    """(H, W) soft mask of the face: the render's coverage inside the landmarks' face
    region (hair and background stay the photo's), feathered over ``feather_fraction`` x
    the face size."""
    a = np.asarray(alpha, np.float64) > 0.5
    H, W = a.shape
    if landmarks is not None:
        from ..fit.pipeline import face_region_mask

        region = face_region_mask(landmarks, W, H, forehead=forehead) > 0.5
        a &= region
        size = float(max(np.ptp(landmarks[:, 0]), np.ptp(landmarks[:, 1])))
    else:
        ys, xs = np.nonzero(a)
        size = float(max(np.ptp(xs), np.ptp(ys))) if xs.size else 1.0
    r = max(1, int(round(feather_fraction * size)))
    return np.clip(box_blur(soft_border(a, r), max(1, r // 2)), 0.0, 1.0).astype(np.float32)


def composite(photo: np.ndarray, render: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Soft-mask blend: ``mask * render + (1 - mask) * photo``, (H, W, 3) linear."""
    m = np.asarray(mask, np.float32)[..., None]
    return (m * np.asarray(render, np.float32) + (1 - m) * np.asarray(photo, np.float32)).astype(np.float32)


def as_photo(rgb: np.ndarray, p: RenderParameters) -> np.ndarray:
    """A render as the camera saw the fit: the colour transform's offsets and contrast
    applied (its gains are already in the lights of
    :func:`mitsuface.render.relight.render_textured`), so a face shown with a grey photo is
    grey."""
    from ..params import ColorTransform, apply_color_transform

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
    from ..params import LUMINANCE_WEIGHTS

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
