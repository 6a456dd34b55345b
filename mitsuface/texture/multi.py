"""The texture of a fit to several photos: extracted from each and blended by confidence.

The fit's photos, their fitted parameters and landmarks go in as plain sequences;
:func:`extract_from_fit` gives the illumination-corrected albedo (:mod:`.extract`),
:func:`extras_from_fit` the eyes', mouth's and teeth's colours (:mod:`.extras`), and
:func:`refine_from_fit` an optional refinement of the albedo by differentiable rendering
against the photos (:mod:`mitsuface.render.texture_refine`).
"""
from __future__ import annotations

import numpy as np

from ..imaging import face_region_mask, resize_image
from ..model.morphable import MorphableModel
from ..params import project_landmarks
from .extract import ExtractionSettings, TextureExtraction, blend_extractions, extract_texture
from .extras import ExtrasAlbedo, blend_extras, extract_extras

__all__ = ["extract_from_fit", "extras_from_fit", "refine_from_fit", "REFINE_MAX_PX"]


def extract_from_fit(model: MorphableModel, images, params, landmarks, *, renderer: str = "pbr",
                     settings: ExtractionSettings = ExtractionSettings()) -> TextureExtraction:
    """Extract from each (photo, fitted parameters, landmarks) and blend by confidence."""
    items = [extract_texture(model, img, p, landmarks=lm, renderer=renderer, settings=settings, seed=i)
             for i, (img, p, lm) in enumerate(zip(images, params, landmarks))]
    return blend_extractions(items, model, settings)


REFINE_MAX_PX = 256
"""Longer side of the renders the refinement compares with the photos (photos are resized)."""


def refine_from_fit(model: MorphableModel, images, params, landmarks, texture: np.ndarray, *,
                    renderer: str = "pbr", iterations: int = 8, seed: int = 0) -> tuple[np.ndarray, list[float]]:
    """Refine ``texture`` by differentiable rendering against the photos
    (:func:`mitsuface.render.texture_refine.refine_texture`) inside each photo's landmark
    face region, the photos at up to REFINE_MAX_PX."""
    from ..render.texture_refine import RefineSettings, refine_texture

    imgs, ps, masks = [], [], []
    for img, p, lm in zip(images, params, landmarks):
        H, W = img.shape[:2]
        cam = p.camera.at_most(REFINE_MAX_PX)
        w, h = cam.width_px, cam.height_px
        imgs.append(resize_image(np.asarray(img, np.float32), w, h))
        ps.append(p.replace(camera=cam))
        if lm is None:
            lm = project_landmarks(model, p)
        masks.append((face_region_mask(np.asarray(lm) * (w / W), w, h) > 0.5).astype(np.float32))
    return refine_texture(model, imgs, ps, masks, texture, renderer=renderer,
                          settings=RefineSettings(iterations=int(iterations)), seed=seed)


def extras_from_fit(model: MorphableModel, images, params, landmarks, *, renderer: str = "pbr",
                    settings: ExtractionSettings = ExtractionSettings(),
                    texture: np.ndarray | None = None) -> ExtrasAlbedo:
    """The eyes', mouth's and teeth's colours from each photo (corrected against a render
    with the face's ``texture`` when given), blended by confidence."""
    return blend_extras([extract_extras(model, img, p, landmarks=lm, renderer=renderer, settings=settings,
                                        texture=texture, seed=i)
                         for i, (img, p, lm) in enumerate(zip(images, params, landmarks))])
