"""From photographs to a fitted face: inputs, initialisation, the photometric fit.

1. Each photo is read as linear RGB (grey photos only with ``allow_grey``: the colour
   contrast then starts at 0, the paper's way of fitting black-and-white images).
2. Its 68 iBUG landmarks come from a ``.pts`` file or a detector (:mod:`.detect`).
3. Pose and scale in closed form, then a landmark-only fit of shape and expression
   (:mod:`.landmark_fit`), before any rendering.
4. The fit runs on a square crop around the face (:func:`face_crop`), so a stage's
   resolution is the face's; the camera's principal point is shifted accordingly and
   shifted back in the result.
5. The illumination starts as a light at the camera, scaled so that the mean brightness
   of the face matches the photo.
6. A photo whose face region shows too little lit skin (:mod:`.skin`: a face in shadow,
   under a mask or paint) cannot tell the shape: the fit then keeps the landmark fit's
   shape and expression (``PhotoFit.shape_from``), warns, and fits the rest.
7. Analysis by synthesis over the schedule (:func:`.loop.fit`).
"""
from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..imaging import crop_square, face_crop, face_region_mask, resize_image
from ..io.errors import InputFileError
from ..io.image import read_image
from ..io.landmarks import read_pts
from ..model.morphable import FaceCoefficients, MorphableModel
from ..params import ColorTransform, Illumination, RenderParameters
from .landmark_fit import DEFAULT_N_SHAPE, LandmarkFit, default_camera_for_image, fit_landmarks
from .loop import FitEvent, FitResult, FitTarget, StageEnd, fit
from .schedule import Schedule, default_schedule
from .skin import SKIN_MIN_FRACTION, skin_fraction

__all__ = ["Photo", "load_photo", "initial_parameters", "PhotoFit", "fit_photos"]


@dataclass(frozen=True, eq=False)
class Photo:
    """One input photograph: linear RGB, its landmarks, whether it was grey."""

    image: np.ndarray
    landmarks: np.ndarray
    name: str
    grey: bool = False
    source: str = ""
    landmark_check_iod: float | None = None
    """Given landmarks: their distance from the detector's face (:func:`mitsuface.landmarks.detect.landmark_disagreement`;
    None: detected landmarks, no face found, no detector installed, or not checked)."""


def load_photo(path, landmarks: str | Path | None = None, *, allow_grey: bool = False,
               detector_name: str = "auto", force: bool = False) -> Photo:
    """Read a photo and its landmarks (``landmarks``: a .pts path, or None/"auto" to detect).

    Given landmarks are checked against the detector's face (when a detector is installed
    and finds one): landmarks of another photo stop the fit unless ``force``.

    Raises:
        InputFileError: bad image or landmark file, no face found, or
            :class:`~mitsuface.landmarks.detect.LandmarkMismatchError`.
    """
    path = Path(path)
    img = read_image(path, allow_grey=allow_grey)
    grey = bool(np.allclose(img[..., 0], img[..., 1]) and np.allclose(img[..., 1], img[..., 2]))
    if landmarks is None or str(landmarks) == "auto":
        from ..landmarks.detect import detect_landmarks, get_detector

        lm = detect_landmarks(img, get_detector(detector_name), source=path)
    else:
        lm = read_pts(landmarks, expected=68)
        h, w = img.shape[:2]
        inside = (lm[:, 0] > -w) & (lm[:, 0] < 2 * w) & (lm[:, 1] > -h) & (lm[:, 1] < 2 * h)
        if not np.all(inside):
            raise InputFileError(landmarks, f"landmarks inside the {w}x{h} image {path.name}",
                                 f"{int((~inside).sum())} points far outside it")
        check = _landmark_check(img, lm, landmarks, path, detector_name, force)
        return Photo(img, np.asarray(lm, np.float64), path.stem, grey, str(path), check)
    return Photo(img, np.asarray(lm, np.float64), path.stem, grey, str(path))


def _landmark_check(img, lm, landmarks, path: Path, detector_name: str, force: bool) -> float | None:
    """The given landmarks' distance from the detector's face; raises when they belong to
    another photo (unless ``force``)."""
    from ..landmarks.detect import (LANDMARK_MATCH_IOD, DetectorUnavailableError, LandmarkMismatchError,
                                    get_detector, landmark_disagreement)

    try:
        d = landmark_disagreement(img, lm, get_detector(detector_name))
    except DetectorUnavailableError:
        return None
    if d is not None and d > LANDMARK_MATCH_IOD and not force:
        raise LandmarkMismatchError(landmarks, f"the landmarks of {path.name} (the detector's face within "
                                               f"{LANDMARK_MATCH_IOD} inter-ocular distances of them)",
                                    f"the nearest face {d:.1f} inter-ocular distances away: landmarks of another "
                                    "photo? (--force fits them anyway)")
    return d


def initial_parameters(model: MorphableModel, photo: Photo, *, n_shape: int = DEFAULT_N_SHAPE,
                       renderer: str = "pbr") -> tuple[RenderParameters, LandmarkFit]:
    """Landmark-only fit, then the illumination scaled to the photo's face brightness."""
    h, w = photo.image.shape[:2]
    camera = default_camera_for_image(w, h)
    lf = fit_landmarks(model, photo.landmarks, camera, n_shape=n_shape)
    coeffs = FaceCoefficients(lf.coefficients.shape, np.zeros(model.color.n_components, np.float32),
                              lf.coefficients.expression)
    ct = ColorTransform(contrast=0.0 if photo.grey else 1.0)
    p = RenderParameters(coeffs, lf.pose, lf.camera, Illumination((0.6, 0.6, 0.6), (1.5, 1.5, 1.5), 0.0, 0.2),
                         color_transform=ct, model_id=model.id)
    return _match_brightness(model, p, photo, renderer), lf


def _match_brightness(model, p: RenderParameters, photo: Photo, renderer: str) -> RenderParameters:
    from ..render.face_renderer import FaceRenderer, RenderSettings

    cam = p.camera.at_longer_side(64)
    r = FaceRenderer(model, cam, RenderSettings(renderer=renderer, spp=4))
    rgb, alpha = r.render_numpy(p.replace(camera=p.camera))
    target = resize_image(photo.image, cam.width_px, cam.height_px)
    region = face_region_mask(photo.landmarks * cam.width_px / p.camera.width_px, cam.width_px, cam.height_px)
    m = (alpha > 0.99) & (region > 0.5)
    if m.sum() < 10:
        return p
    # the median of per-pixel ratios: a small occluder or a highlight does not set the light
    ratio = np.median(target[m] / np.maximum(rgb[m], 1e-4), axis=0)
    lum = float(np.clip(ratio.mean(), 0.05, 20.0))
    il = p.illumination
    gains = tuple(np.clip(ratio / lum, 0.3, 3.0)) if not photo.grey else (1.0, 1.0, 1.0)
    return p.replace(illumination=Illumination(tuple(np.array(il.ambient_rgb) * lum),
                                               tuple(np.array(il.directed_rgb) * lum),
                                               il.light_azimuth_rad, il.light_elevation_rad),
                     color_transform=ColorTransform(gains, (0, 0, 0), p.color_transform.contrast))


@dataclass(frozen=True)
class PhotoFit:
    """A fit to photographs with what it started from."""

    result: FitResult
    photos: tuple[Photo, ...]
    landmark_fits: tuple[LandmarkFit, ...]
    initial: tuple[RenderParameters, ...]
    skin: tuple[float, ...] = ()
    """Per photo, the share of its face region that shows lit skin (:func:`.skin.skin_fraction`)."""
    shape_from: str = "image"
    """``"image"``, or ``"landmarks"`` when a photo showed too little skin and the shape and
    expression stayed the landmark fit's."""


GEOMETRY_VARIABLES = ("shape", "expression")
"""What a photo without skin leaves at the landmark fit."""


def without_geometry(schedule: Schedule) -> Schedule:
    """The schedule with shape and expression fixed in every stage (and so no shape gate)."""
    return Schedule(tuple(dataclasses.replace(s, free=tuple(v for v in s.free if v not in GEOMETRY_VARIABLES),
                                              shape_gate=None) for s in schedule.stages))


def fit_photos(model: MorphableModel, photos: Sequence[Photo], *, renderer: str = "pbr",
               schedule: Schedule | None = None, seed: int = 0,
               callback: Callable[[FitEvent], None] | None = None,
               on_stage_end: Callable[[StageEnd], None] | None = None,
               freeze: bool | None = None) -> PhotoFit:
    """Fit the model to one or more photos of the same person (shared identity).

    ``on_stage_end`` receives each stage's :class:`~mitsuface.fit.loop.StageEnd`, its
    parameters in the frame of the fit's face crops (``PhotoFit.crops`` says where they lie).
    ``freeze``: see :func:`~mitsuface.fit.loop.fit`.
    """
    schedule = schedule or default_schedule(256)
    inits, lfs = [], []
    for ph in photos:
        p, lf = initial_parameters(model, ph, renderer=renderer)
        inits.append(p)
        lfs.append(lf)
    if len(inits) > 1:  # one identity: start from the mean of the per-image landmark fits
        shape = np.mean([p.coefficients.shape for p in inits], axis=0)
        inits = [p.replace(coefficients=p.coefficients.replace(shape=shape)) for p in inits]
    skin = tuple(skin_fraction(ph.image, ph.landmarks, face_region_mask(ph.landmarks, ph.image.shape[1],
                                                                           ph.image.shape[0]), grey=ph.grey)
                 for ph in photos)
    shape_from = "image"
    if min(skin) < SKIN_MIN_FRACTION:
        bad = ", ".join(f"{ph.name} ({f:.0%})" for ph, f in zip(photos, skin) if f < SKIN_MIN_FRACTION)
        warnings.warn(f"too little lit skin in the face region of {bad}; at least {SKIN_MIN_FRACTION:.0%} needed "
                      f"(a face in shadow, a mask, paint?): the shape and expression stay the landmark fit's")
        schedule, shape_from = without_geometry(schedule), "landmarks"
    targets, crop_inits, boxes = [], [], []
    for ph, p, lf in zip(photos, inits, lfs):
        x0, y0, size = face_crop(ph.landmarks, ph.image.shape[1], ph.image.shape[0])
        img, inside = crop_square(ph.image, x0, y0, size)
        lm = ph.landmarks - np.array([x0, y0], np.float64)
        valid = face_region_mask(lm, size, size) * inside
        cam = p.camera.window(x0, y0, size, size)
        targets.append(FitTarget(img, lm, cam, valid, ph.name, lf.landmark_vertices))
        crop_inits.append(p.replace(camera=cam))
        boxes.append((x0, y0))
    res = fit(model, targets, crop_inits, schedule, renderer=renderer, seed=seed, callback=callback,
              on_stage_end=on_stage_end, freeze=freeze)
    params = tuple(p.replace(camera=p.camera.window(-x0, -y0, ph.image.shape[1], ph.image.shape[0]))
                   for p, ph, (x0, y0) in zip(res.params, photos, boxes))
    res = dataclasses.replace(res, params=params)
    return PhotoFit(res, tuple(photos), tuple(lfs), tuple(inits), skin, shape_from)
