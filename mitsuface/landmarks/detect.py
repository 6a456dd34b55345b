"""68-point iBUG landmark detection in photographs, behind one small interface.

A detector takes an sRGB 8-bit image (H, W, 3) and returns every face it finds as a
:class:`Detection`: 68 points in the iBUG order, in internal image coordinates
(continuous pixels from the top-left *corner*, see :mod:`mitsuface.io.landmarks`).

Two implementations: :class:`MediaPipeDetector` (the default of ``"auto"``, in the
default install; below) and dlib's HOG face detector with its 68-point shape predictor
(``shape_predictor_68_face_landmarks.dat`` from the ``face-recognition-models`` package),
an optional extra: ``pip install 'mitsuface[detect]'``.  dlib's predictor was trained on the
iBUG 300-W data set, whose annotations are licensed for non-commercial research use only;
check those terms before using its output commercially (or give your own landmarks in a
``.pts`` file).

dlib's convention: its parts are integer pixel indices (pixel (i, j) is the pixel whose
centre is at internal (i + 0.5, j + 0.5)), so internal = part + 0.5.  Checked against the
ground truth of ``einstein.pts`` (internal = pts - 0.5): on Einstein's ~90 px face the
predictor's points lie 3.0 px (mean) from it, with a mean offset of (-0.65, +0.66) px,
which cannot tell half-pixel conventions apart on one face but rules out a gross error.

Choice of face: the HOG detector is run on the image and on the image upsampled 2x
(``upsample_levels``), detections of the same face merged; the *largest* face wins,
except that faces within a factor :data:`SIMILAR_AREA_RATIO` in area of it are ranked by
detector score (a round mission patch or a portrait on the wall can be as large as the
face and score much lower).  Several faces, a weak detection or a small face (often a
different person or a false positive: the call of dlib's own example,
``detector(image, 1)``, returns only the seated man in ``einstein.jpg``, a 52 px face
408 px from the ground truth, because Einstein's HOG score is below the threshold on the
upsampled image; ``detector(image, 0)`` finds only Einstein) produce warnings, logged and
returned by :func:`detect_face`.

MediaPipe (the default, installed with mitsuface): Google's FaceLandmarker bundle
(``mitsuface/data/face_landmarker.task``, Apache-2.0, see
``mitsuface/data/LICENSE-MediaPipe-FaceLandmarker.txt``) run through the PyPI package
``mediapipe``.  Its 478 mesh points are mapped to the iBUG 68 by the derived sparse affine
map of :mod:`.mediapipe_ibug68`.  Its face detector (BlazeFace short range) expects a face
that fills a good part of its 128 x 128 input, so it misses small faces in a large picture
(it finds no face in the full ``einstein.jpg``).  :class:`MediaPipeDetector` therefore
searches a fixed pyramid of overlapping square tiles when the whole image gives no face
(each level's tile side is 1/sqrt(2) of the previous one, half-tile stride, down to
:data:`MP_MIN_TILE_PX`), merges the candidate boxes by non-maximum suppression, and
verifies each candidate by running the landmarker on a square crop
(:data:`MP_CROP_FACTOR` x the box) centred on it: a candidate counts only if the
landmarker finds a face there whose mesh lies on the box.  Everything is deterministic.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..io.errors import InputFileError
from ..io.image import to_srgb8

__all__ = ["Detection", "LandmarkDetector", "DlibDetector", "MediaPipeDetector", "MeshFace",
           "DetectorUnavailableError",
           "NoFaceError", "get_detector", "available_detectors", "detect_face",
           "detect_landmarks", "choose_detection", "to_srgb_uint8", "DETECTORS", "landmark_disagreement",
           "LandmarkMismatchError", "LANDMARK_MATCH_IOD"]

log = logging.getLogger(__name__)

DLIB_OFFSET = 0.5
"""Added to dlib's integer part coordinates (pixel indices) to get internal coordinates."""
SIMILAR_AREA_RATIO = 1.5
"""Faces whose box area is within this factor of the largest are ranked by score."""
SMALL_FACE_FRACTION = 0.08
"""A chosen face whose box side is below this fraction of the image's shorter side is
reported as small (possibly not the intended person)."""
MIN_FACE_PX = 40
"""A chosen face smaller than this many pixels is reported as too small for good landmarks."""
WEAK_SCORE = 0.3
"""dlib HOG scores below this are reported as weak detections."""
MAX_DETECT_SIDE = 1280
"""Large images are downscaled to this longer side for face *detection* (speed); the
landmarks are always predicted on the full image."""

INSTALL_HINT = ("pip install 'mitsuface[detect]' (dlib + face-recognition-models); note that its "
                "68-point predictor was trained on iBUG 300-W, whose annotations are for "
                "non-commercial research use only. Or give the landmarks yourself with "
                "--landmarks FILE.pts")


class DetectorUnavailableError(ImportError):
    """The detector's optional dependencies are not installed."""


class NoFaceError(InputFileError):
    """No face was found in an image."""

    def __init__(self, source, detector: str = "") -> None:
        super().__init__(source, "a face the landmark detector can find", "no face")
        pts = Path(str(source)).with_suffix(".pts")
        by = f" (detector {detector})" if detector else ""
        self.args = (f"no face found in {source}{by}: give landmarks with --landmarks {pts}",)

    def __str__(self) -> str:
        return self.args[0]


@dataclass(frozen=True)
class Detection:
    """One detected face.

    Attributes:
        points: (68, 2) float64 iBUG landmarks, internal image coordinates (pixels from
            the top-left corner, x right, y down).
        box: (left, top, right, bottom) of the face box, internal image coordinates.
        score: the detector's confidence (dlib HOG: > 0 accepted, ~1 or more is sure).
    """

    points: np.ndarray
    box: tuple[float, float, float, float]
    score: float

    def __post_init__(self) -> None:
        p = np.array(self.points, dtype=np.float64)
        if p.shape != (68, 2):
            raise ValueError(f"Detection.points must be (68, 2), got {p.shape}")
        p.setflags(write=False)
        object.__setattr__(self, "points", p)
        object.__setattr__(self, "box", tuple(float(v) for v in self.box))
        object.__setattr__(self, "score", float(self.score))

    @property
    def size_px(self) -> float:
        """Side of the (square-ish) box: the geometric mean of its width and height."""
        l, t, r, b = self.box
        return float(np.sqrt(max(r - l, 0.0) * max(b - t, 0.0)))

    @property
    def area_px(self) -> float:
        l, t, r, b = self.box
        return max(r - l, 0.0) * max(b - t, 0.0)


@runtime_checkable
class LandmarkDetector(Protocol):
    """What a landmark detector provides."""

    name: str

    def detect(self, image_srgb_uint8: np.ndarray) -> list[Detection]:
        """All faces in an sRGB uint8 image (H, W, 3), best first; [] when none."""
        ...


def _detection_image(img: np.ndarray) -> tuple[np.ndarray, float]:
    """The image downscaled to :data:`MAX_DETECT_SIDE` for face detection, and the scale."""
    h, w = img.shape[:2]
    if max(h, w) <= MAX_DETECT_SIDE:
        return img, 1.0
    from PIL import Image

    scale = MAX_DETECT_SIDE / max(h, w)
    return np.asarray(Image.fromarray(img).resize(
        (max(1, round(w * scale)), max(1, round(h * scale))), Image.BILINEAR)), scale


def to_srgb_uint8(image: np.ndarray) -> np.ndarray:
    """An image as sRGB uint8 (H, W, 3).

    uint8 input is taken as already sRGB-encoded; float input as the program's *linear*
    RGB (``read_image``) and encoded to sRGB.  Grey (H, W) images are repeated to 3 channels.
    """
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"image must be (H, W, 3), got shape {a.shape}")
    a = a[:, :, :3]
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    if np.issubdtype(a.dtype, np.floating):
        return np.ascontiguousarray(to_srgb8(a))
    raise ValueError(f"image must be uint8 sRGB or float linear RGB, got dtype {a.dtype}")


def _iou(a, b) -> float:
    l, t = max(a[0], b[0]), max(a[1], b[1])
    r, bt = min(a[2], b[2]), min(a[3], b[3])
    inter = max(r - l, 0.0) * max(bt - t, 0.0)
    ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / ua if ua > 0 else 0.0


class DlibDetector:
    """dlib's HOG face detector + 68-point shape predictor (iBUG 300-W; non-commercial).

    Args:
        upsample_levels: the HOG detector is run once per level (0 = the image as is,
            1 = upsampled 2x, finds faces down to ~40 px); detections are merged.
        min_score: detections below this HOG score are dropped (dlib's default is 0).
    Raises:
        DetectorUnavailableError: dlib or face-recognition-models is not installed.
    """

    name = "dlib"

    def __init__(self, upsample_levels: tuple[int, ...] = (0, 1), min_score: float = 0.0) -> None:
        try:
            import dlib
            import face_recognition_models
        except ImportError as e:
            raise DetectorUnavailableError(
                f"the dlib landmark detector is not installed ({e}): {INSTALL_HINT}") from None
        self._dlib = dlib
        self._face_detector = dlib.get_frontal_face_detector()
        self._predictor = dlib.shape_predictor(face_recognition_models.pose_predictor_model_location())
        self.upsample_levels = tuple(int(u) for u in upsample_levels)
        self.min_score = float(min_score)

    def detect(self, image_srgb_uint8: np.ndarray) -> list[Detection]:
        img = to_srgb_uint8(image_srgb_uint8)
        h, w = img.shape[:2]
        small, scale = _detection_image(img)
        boxes: list[tuple[tuple[float, float, float, float], float]] = []
        for up in self.upsample_levels:
            rects, scores, _ = self._face_detector.run(small, up, self.min_score)
            for r, s in zip(rects, scores):
                if s < self.min_score:
                    continue
                # dlib rectangles are inclusive pixel indices: the box covers [left, right + 1)
                box = (r.left() / scale, r.top() / scale, (r.right() + 1) / scale, (r.bottom() + 1) / scale)
                dup = [i for i, (b, _) in enumerate(boxes) if _iou(b, box) > 0.5]
                if dup:
                    i = dup[0]
                    if s > boxes[i][1]:
                        boxes[i] = (box, float(s))
                else:
                    boxes.append((box, float(s)))
        out = []
        for box, s in boxes:
            rect = self._dlib.rectangle(int(round(box[0])), int(round(box[1])),
                                        int(round(box[2])) - 1, int(round(box[3])) - 1)
            shape = self._predictor(img, rect)
            pts = np.array([[p.x, p.y] for p in shape.parts()], np.float64) + DLIB_OFFSET
            out.append(Detection(pts, box, s))
        out.sort(key=lambda d: -d.score)
        return out


MP_BUNDLE = "face_landmarker.task"
"""The MediaPipe FaceLandmarker bundle shipped in ``mitsuface/data``."""
MP_MIN_SCORE = 0.5
"""Face detector score needed for a candidate (MediaPipe's own default)."""
MP_MIN_TILE_PX = 160
"""Smallest tile of the search pyramid (finds faces down to about a third of it)."""
MP_CROP_FACTOR = 3.0
"""Side of the verification / landmark crop, in face-box sides."""
MP_CROP_MIN_PX = 256
"""Crops smaller than this are resampled up to it (bicubic) before MediaPipe sees them."""
MP_REFINE_PASSES = 1
"""Re-crops centred on the last mesh and turned upright (see ``_landmarks_at``)."""
MP_MAX_CANDIDATES = 8
"""At most this many candidate boxes (best scores first) are verified by the landmarker."""

MP_INSTALL_HINT = ("pip install mediapipe (a dependency of mitsuface; its FaceLandmarker bundle "
                   "ships in mitsuface/data), or use --detector dlib, or give the landmarks "
                   "yourself with --landmarks FILE.pts")


@dataclass(frozen=True)
class MeshFace:
    """One face as MediaPipe's 478 points (internal image coordinates; z in pixels, scaled
    like x, towards the camera negative), its detector box and score."""

    points: np.ndarray
    box: tuple[float, float, float, float]
    score: float


class _NativeStderrToLog:
    """Send what native code writes to file descriptor 2 (MediaPipe's glog/TFLite start-up
    chatter) to this module's DEBUG log instead of the terminal."""

    def __enter__(self):
        import sys
        import tempfile

        try:
            sys.stderr.flush()
            self._saved = os.dup(2)
        except (OSError, ValueError):
            self._saved = None
            return self
        self._tmp = tempfile.TemporaryFile()
        os.dup2(self._tmp.fileno(), 2)
        return self

    def __exit__(self, *exc):
        if self._saved is None:
            return False
        os.dup2(self._saved, 2)
        os.close(self._saved)
        self._tmp.seek(0)
        text = self._tmp.read().decode("utf-8", "replace").strip()
        self._tmp.close()
        if text:
            log.debug("mediapipe: %s", text)
        return False


def _square_tiles(h: int, w: int, side: int) -> list[tuple[int, int]]:
    """Top-left corners of square tiles of ``side`` covering (h, w) with about half-tile overlap."""
    def starts(n):
        if side >= n:
            return [0]
        k = int(np.ceil((n - side) / (side / 2))) + 1
        return sorted({int(round(v)) for v in np.linspace(0, n - side, k)})
    return [(x, y) for y in starts(h) for x in starts(w)]


def _bbox(p: np.ndarray) -> tuple[float, float, float, float]:
    return (float(p[:, 0].min()), float(p[:, 1].min()), float(p[:, 0].max()), float(p[:, 1].max()))


def _square_frame(centre, side: float, angle: float, out: int) -> tuple[np.ndarray, np.ndarray]:
    """(A, c) with image point = A @ crop point + c for an ``out`` x ``out`` crop of a square
    of ``side`` pixels centred on ``centre``, turned by ``angle`` (continuous coordinates)."""
    s = side / out
    ca, sa = np.cos(angle), np.sin(angle)
    A = s * np.array([[ca, -sa], [sa, ca]])
    c = np.asarray(centre, np.float64) - A @ np.array([out / 2.0, out / 2.0])
    return A, c


def _warp(img: np.ndarray, A: np.ndarray, c: np.ndarray, out: int) -> np.ndarray:
    """The ``out`` x ``out`` image whose point x is ``img`` at ``A @ x + c`` (bicubic; mid-grey
    outside).  Pillow's affine transform maps output pixel centres in the same continuous
    convention, so an integer shift with A = I is an exact crop (tested)."""
    from PIL import Image

    data = (A[0, 0], A[0, 1], c[0], A[1, 0], A[1, 1], c[1])
    im = Image.fromarray(img).transform((out, out), Image.AFFINE, data, resample=Image.BICUBIC,
                                        fillcolor=(127, 127, 127))
    return np.asarray(im)


def _nms(boxes: list[tuple[tuple[float, float, float, float], float]], iou: float = 0.3):
    """Greedy non-maximum suppression: best score first, drop boxes overlapping a kept one."""
    kept: list[tuple[tuple[float, float, float, float], float]] = []
    for box, s in sorted(boxes, key=lambda bs: -bs[1]):
        if all(_iou(box, k) <= iou for k, _ in kept):
            kept.append((box, s))
    return kept


class MediaPipeDetector:
    """Google MediaPipe FaceLandmarker (Apache-2.0), 478 points mapped to the iBUG 68.

    Args:
        bundle: the ``.task`` file (default: the one shipped in ``mitsuface/data``).
        min_score: face detector score needed for a candidate.
        mapping: a :class:`~.mediapipe_ibug68.LandmarkMapping` (default: the shipped one).
    Raises:
        DetectorUnavailableError: ``mediapipe`` is not installed.
    """

    name = "mediapipe"

    def __init__(self, bundle: str | Path | None = None, min_score: float = MP_MIN_SCORE,
                 mapping=None) -> None:
        try:
            with _NativeStderrToLog():
                import mediapipe
                from mediapipe.tasks.python import BaseOptions, vision
        except ImportError as e:
            raise DetectorUnavailableError(
                f"the MediaPipe landmark detector is not installed ({e}): {MP_INSTALL_HINT}") from None
        import zipfile

        from ..data import data_path

        self._mp, self._vision, self._base = mediapipe, vision, BaseOptions
        self.bundle = Path(bundle) if bundle is not None else data_path(MP_BUNDLE)
        try:
            self._bundle_bytes = self.bundle.read_bytes()
            with zipfile.ZipFile(self.bundle) as z:
                self._detector_bytes = z.read("face_detector.tflite")
        except (OSError, KeyError, zipfile.BadZipFile) as e:
            raise InputFileError(self.bundle, "a MediaPipe FaceLandmarker .task bundle "
                                 "(zip with face_detector.tflite)", str(e)) from None
        self.min_score = float(min_score)
        self._mapping = mapping

    @property
    def mapping(self):
        """The 478 -> 68 map (the shipped one unless given)."""
        if self._mapping is None:
            from .mediapipe_ibug68 import default_mapping

            self._mapping = default_mapping()
        return self._mapping

    # ------------------------------------------------------------------ parts
    def _mp_image(self, rgb8: np.ndarray):
        return self._mp.Image(image_format=self._mp.ImageFormat.SRGB, data=np.ascontiguousarray(rgb8))

    def _open(self):
        v, B = self._vision, self._base
        det = v.FaceDetector.create_from_options(v.FaceDetectorOptions(
            base_options=B(model_asset_buffer=self._detector_bytes),
            min_detection_confidence=self.min_score))
        lmk = v.FaceLandmarker.create_from_options(v.FaceLandmarkerOptions(
            base_options=B(model_asset_buffer=self._bundle_bytes), num_faces=3,
            min_face_detection_confidence=self.min_score, min_face_presence_confidence=self.min_score))
        return det, lmk

    def _candidates(self, det, img: np.ndarray, sides: list[int | None]):
        """Detector boxes (full-image coordinates) over the tiles of the given levels."""
        h, w = img.shape[:2]
        small, scale = _detection_image(img)
        sh, sw = small.shape[:2]
        boxes = []
        for side in sides:
            tiles = [(0, 0, sw, sh)] if side is None else [(x, y, side, side)
                                                        for x, y in _square_tiles(sh, sw, side)]
            for x, y, tw, th in tiles:
                res = det.detect(self._mp_image(small[y:y + th, x:x + tw]))
                for d in res.detections:
                    b = d.bounding_box
                    s = float(d.categories[0].score) if d.categories else 0.0
                    box = ((x + b.origin_x) / scale, (y + b.origin_y) / scale,
                           (x + b.origin_x + b.width) / scale, (y + b.origin_y + b.height) / scale)
                    boxes.append((box, s))
        return boxes

    def _mesh_in_square(self, lmk, img: np.ndarray, centre, side: float, angle: float):
        """The landmarker on a square of ``side`` pixels centred on ``centre`` and turned by
        ``angle`` (radians, image coordinates: x right, y down), resampled to at least
        :data:`MP_CROP_MIN_PX` pixels; every face found, as (478, 3) image-coordinate points."""
        out = int(max(MP_CROP_MIN_PX, np.ceil(side)))
        A, c = _square_frame(centre, side, angle, out)
        crop = _warp(img, A, c, out)
        res = lmk.detect(self._mp_image(crop))
        faces = []
        for face in res.face_landmarks:
            q = np.array([[f.x * out, f.y * out, f.z * out] for f in face], np.float64)
            p = np.empty_like(q)
            p[:, :2] = q[:, :2] @ A.T + c
            p[:, 2] = q[:, 2] * (side / out)
            faces.append(p)
        return faces

    def _landmarks_at(self, lmk, img: np.ndarray, box) -> np.ndarray | None:
        """The face on a candidate ``box``: the landmarker on a square crop
        (:data:`MP_CROP_FACTOR` x the box) centred on it, then once more on the same size of
        square centred on that mesh and turned upright (the line between its iris centres
        horizontal), as MediaPipe's own tracking re-crops from the last landmarks; the face
        whose mesh centre lies in the box, or ``None``."""
        l, t, r, b = box
        side = MP_CROP_FACTOR * max(r - l, b - t)
        best = None
        for p in self._mesh_in_square(lmk, img, ((l + r) / 2, (t + b) / 2), side, 0.0):
            mbox = _bbox(p)
            cx, cy = (mbox[0] + mbox[2]) / 2, (mbox[1] + mbox[3]) / 2
            o = _iou(mbox, box)
            if l <= cx <= r and t <= cy <= b and o > 0.2 and (best is None or o > best[1]):
                best = (p, o)
        if best is None:
            return None
        p = best[0]
        for _ in range(MP_REFINE_PASSES):
            d = p[473:478, :2].mean(0) - p[468:473, :2].mean(0)
            angle = float(np.arctan2(d[1], d[0]))
            if d[0] < 0:                       # keep the face upright whichever iris is first
                angle -= np.pi
            mbox = _bbox(p)
            centre = ((mbox[0] + mbox[2]) / 2, (mbox[1] + mbox[3]) / 2)
            again = [q for q in self._mesh_in_square(lmk, img, centre, side, angle)
                     if _iou(_bbox(q), mbox) > 0.5]
            if not again:
                break
            p = max(again, key=lambda q: _iou(_bbox(q), mbox))
        return p

    # ------------------------------------------------------------------ API
    def detect_mesh(self, image_srgb_uint8: np.ndarray) -> list[MeshFace]:
        """All verified faces as 478 MediaPipe points, best score first."""
        img = to_srgb_uint8(image_srgb_uint8)
        h, w = img.shape[:2]
        s = min(h, w) * (min(1.0, MAX_DETECT_SIDE / max(h, w)))
        levels: list[int] = []
        side = s / np.sqrt(2.0)
        while side >= MP_MIN_TILE_PX:
            levels.append(int(round(side)))
            side /= np.sqrt(2.0)
        with _NativeStderrToLog():
            det, lmk = self._open()
            try:
                faces: list[MeshFace] = []
                for sides in ([None], levels):
                    if not sides:
                        continue
                    for box, score in _nms(self._candidates(det, img, sides))[:MP_MAX_CANDIDATES]:
                        pts = self._landmarks_at(lmk, img, box)
                        if pts is None:
                            continue
                        if any(_iou(_bbox(pts), _bbox(f.points)) > 0.5 for f in faces):
                            continue
                        faces.append(MeshFace(pts, box, score))
                    if faces:          # the whole image found a face: no tile search
                        break
            finally:
                lmk.close()
                det.close()
        faces.sort(key=lambda f: -f.score)
        return faces

    def detect(self, image_srgb_uint8: np.ndarray) -> list[Detection]:
        off = np.asarray(self.mapping.metadata.get("offset_px", (0.0, 0.0)), np.float64)
        return [Detection(self.mapping.apply(f.points[:, :2]) + off, f.box, f.score)
                for f in self.detect_mesh(image_srgb_uint8)]


DETECTORS = {"mediapipe": MediaPipeDetector, "dlib": DlibDetector}
"""Detector name -> class; "auto" picks the first that is installed, in this order."""


def available_detectors() -> list[str]:
    """Names of the detectors whose dependencies are installed."""
    names = []
    for name, cls in DETECTORS.items():
        try:
            cls()
        except DetectorUnavailableError:
            continue
        names.append(name)
    return names


def get_detector(name: str = "auto") -> LandmarkDetector:
    """A landmark detector by name: "auto" (MediaPipe, else dlib: the first installed one in
    :data:`DETECTORS` order), "mediapipe" or "dlib".

    Raises:
        ValueError: unknown name.
        DetectorUnavailableError: the detector's extra is not installed.
    """
    if name == "auto":
        errors = []
        for cls in DETECTORS.values():
            try:
                return cls()
            except DetectorUnavailableError as e:
                errors.append(str(e))
        raise DetectorUnavailableError("no landmark detector is installed: " + "; ".join(errors))
    try:
        cls = DETECTORS[name]
    except KeyError:
        raise ValueError(f"unknown landmark detector {name!r}; choose one of: auto, "
                         f"{', '.join(DETECTORS)}") from None
    return cls()


def choose_detection(detections: list[Detection], image_shape) -> tuple[Detection, tuple[str, ...]]:
    """The face to fit among several, and warnings about the choice.

    The largest face wins; faces within :data:`SIMILAR_AREA_RATIO` in area of the largest
    are ranked by score.  Warnings: several faces, a weak score, a small face.

    Args:
        detections: non-empty list.
        image_shape: (H, W, ...) of the image.
    """
    if not detections:
        raise ValueError("no detections to choose from")
    largest = max(d.area_px for d in detections)
    contenders = [d for d in detections if d.area_px * SIMILAR_AREA_RATIO >= largest]
    best = max(contenders, key=lambda d: d.score)
    notes = []
    h, w = int(image_shape[0]), int(image_shape[1])
    if len(detections) > 1:
        others = ", ".join(f"{d.size_px:.0f} px (score {d.score:.2f})" for d in detections if d is not best)
        notes.append(f"{len(detections)} faces found; using the one at box "
                     f"({best.box[0]:.0f}, {best.box[1]:.0f})-({best.box[2]:.0f}, {best.box[3]:.0f}), "
                     f"{best.size_px:.0f} px, score {best.score:.2f}; others: {others}")
    if best.score < WEAK_SCORE:
        notes.append(f"weak face detection (score {best.score:.2f} < {WEAK_SCORE}): check the landmarks")
    if best.size_px < MIN_FACE_PX:
        notes.append(f"the face is only {best.size_px:.0f} px: landmarks will be imprecise")
    elif best.size_px < SMALL_FACE_FRACTION * min(h, w):
        notes.append(f"the face box is small ({best.size_px:.0f} px, "
                     f"{100 * best.size_px / min(h, w):.0f}% of the image's shorter side): it may be "
                     f"a different person or a false detection; check it or give --landmarks")
    return best, tuple(notes)


def detect_face(image: np.ndarray, detector: LandmarkDetector | None = None, *,
                source: str | Path = "<image>") -> tuple[Detection, tuple[str, ...]]:
    """Detect the face to fit: (detection, warnings).  Warnings are also logged.

    Args:
        image: sRGB uint8 (H, W, 3) or linear float (H, W, 3) as ``read_image`` gives.
        detector: a :class:`LandmarkDetector`; ``None`` = ``get_detector("auto")``.
        source: the image's file name, for messages.
    Raises:
        NoFaceError: no face found.
    """
    det = get_detector("auto") if detector is None else detector
    img = to_srgb_uint8(image)
    found = det.detect(img)
    if not found:
        raise NoFaceError(source, getattr(det, "name", ""))
    best, notes = choose_detection(found, img.shape)
    for n in notes:
        log.warning("%s: %s", source, n)
    return best, notes


LANDMARK_MATCH_IOD = 0.5
"""Given landmarks belong to a photo when the detector finds a face whose inner 51 landmarks
lie within this many inter-ocular distances of them (mean).  Measured on the real photos with
annotated landmarks (``scripts/bench_landmark_check.py``): astronaut's (dlib) 0.04 and
einstein's (ground truth) 0.07 from MediaPipe's detection; each photo's landmarks on the other
photo 6.25 and 8.36."""


def landmark_disagreement(image: np.ndarray, landmarks: np.ndarray,
                          detector: LandmarkDetector | None = None) -> float | None:
    """How far given landmarks lie from every face the detector finds in ``image``: the
    smallest mean distance of the inner 51 points (17-67, the jaw left out: a 2-D annotation
    puts it on the outline, a mesh's on the 3-D jaw), in inter-ocular distances of the given
    landmarks; None when no face is found."""
    det = get_detector("auto") if detector is None else detector
    found = det.detect(to_srgb_uint8(image))
    lm = np.asarray(landmarks, np.float64)
    iod = max(float(np.linalg.norm(lm[36:42].mean(0) - lm[42:48].mean(0))), 1e-6)
    if not found:
        return None
    return min(float(np.linalg.norm(d.points[17:] - lm[17:], axis=1).mean()) / iod for d in found)


class LandmarkMismatchError(InputFileError):
    """A landmark file that does not belong to its photo."""


def detect_landmarks(image: np.ndarray, detector: LandmarkDetector | None = None, *,
                     source: str | Path = "<image>") -> np.ndarray:
    """The 68 iBUG landmarks of the face to fit, (68, 2) float64 internal image coordinates.

    See :func:`detect_face` (which also returns the warnings).
    """
    return detect_face(image, detector, source=source)[0].points.copy()
