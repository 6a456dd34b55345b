"""Landmark detectors: the missing-extra error, the choice among faces, dlib on real photos."""
from __future__ import annotations

import sys

import numpy as np
import pytest

from conftest import shared_file
from mitsuface.data import data_path
from mitsuface.fit.detect import (Detection, DetectorUnavailableError, LandmarkDetector, NoFaceError,
                                  choose_detection, detect_face, detect_landmarks, get_detector,
                                  to_srgb_uint8)
from mitsuface.io.landmarks import read_pts


def _has_dlib() -> bool:
    try:
        import dlib  # noqa: F401
        import face_recognition_models  # noqa: F401
    except ImportError:
        return False
    return True


needs_dlib = pytest.mark.skipif(not _has_dlib(), reason="dlib detector extra (mitsuface[detect]) not installed")


@pytest.fixture(scope="module")
def dlib_detector():
    if not _has_dlib():
        pytest.skip("dlib detector extra (mitsuface[detect]) not installed")
    return get_detector("dlib")


def _read_rgb8(path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def _fake(points_centre, size, score) -> Detection:
    cx, cy = points_centre
    pts = np.stack([np.linspace(cx - size / 3, cx + size / 3, 68), np.full(68, cy)], 1)
    pts[::2, 1] += size / 4      # not collinear
    return Detection(pts, (cx - size / 2, cy - size / 2, cx + size / 2, cy + size / 2), score)


class _FixedDetector:
    name = "fixed"

    def __init__(self, detections):
        self.detections = detections

    def detect(self, image_srgb_uint8):
        assert image_srgb_uint8.dtype == np.uint8 and image_srgb_uint8.ndim == 3
        return list(self.detections)


# ----------------------------------------------------------- without dlib
@pytest.mark.parametrize("missing", ["dlib", "face_recognition_models"])
def test_missing_extra_names_the_install_command_and_the_terms(monkeypatch, missing):
    monkeypatch.setitem(sys.modules, missing, None)      # makes "import <missing>" fail
    for name in ("dlib", "auto"):
        with pytest.raises(DetectorUnavailableError) as err:
            get_detector(name)
        msg = str(err.value)
        assert "pip install 'mitsuface[detect]'" in msg
        assert "300-W" in msg and "non-commercial" in msg
        assert "--landmarks" in msg
    assert issubclass(DetectorUnavailableError, ImportError)


def test_unknown_detector_name():
    with pytest.raises(ValueError, match="unknown landmark detector 'mediapipe'.*dlib"):
        get_detector("mediapipe")


def test_no_face_error_tells_how_to_give_landmarks():
    img = np.zeros((64, 80, 3), np.uint8)
    with pytest.raises(NoFaceError) as err:
        detect_landmarks(img, _FixedDetector([]), source="photos/me.jpg")
    assert str(err.value) == ("no face found in photos/me.jpg (detector fixed): give landmarks "
                              "with --landmarks photos/me.pts")
    assert isinstance(err.value, ValueError)


def test_the_largest_face_is_chosen_and_the_others_reported(caplog):
    big, small = _fake((300, 200), 120, 0.4), _fake((80, 80), 40, 2.0)
    img = np.zeros((400, 600, 3), np.uint8)
    with caplog.at_level("WARNING", logger="mitsuface.fit.detect"):
        det, notes = detect_face(img, _FixedDetector([small, big]), source="group.jpg")
    assert det is big
    assert any("2 faces found" in n for n in notes)
    assert "2 faces found" in caplog.text and "group.jpg" in caplog.text
    np.testing.assert_array_equal(detect_landmarks(img, _FixedDetector([small, big])), big.points)


def test_similar_sizes_are_ranked_by_score():
    """A round badge as large as the face but with a low score loses (astronaut.png)."""
    face, badge = _fake((220, 125), 88, 1.5), _fake((170, 380), 90, 0.12)
    det, _ = choose_detection([badge, face], (512, 512))
    assert det is face


def test_small_and_weak_faces_are_flagged():
    det, notes = choose_detection([_fake((160, 650), 53, 0.9)], (1024, 817))
    assert any("small" in n and "different person" in n for n in notes)
    _, notes = choose_detection([_fake((400, 330), 87, 0.07)], (1024, 817))
    assert any("weak" in n for n in notes) and not any("small" in n for n in notes)
    _, notes = choose_detection([_fake((30, 30), 30, 1.0)], (100, 100))
    assert any("only 30 px" in n for n in notes)


def test_images_are_converted_to_srgb8():
    lin = np.full((4, 5, 3), 0.2140, np.float32)             # sRGB 0.5
    out = to_srgb_uint8(lin)
    assert out.dtype == np.uint8 and out.shape == (4, 5, 3)
    assert abs(int(out[0, 0, 0]) - 128) <= 1
    grey = to_srgb_uint8(np.full((4, 5), 7, np.uint8))
    assert grey.shape == (4, 5, 3) and np.all(grey == 7)
    with pytest.raises(ValueError, match="dtype"):
        to_srgb_uint8(np.zeros((4, 5, 3), np.int64))


def test_detection_checks_its_points():
    with pytest.raises(ValueError, match=r"\(68, 2\)"):
        Detection(np.zeros((5, 2)), (0, 0, 1, 1), 1.0)


# -------------------------------------------------------------- with dlib
@needs_dlib
def test_dlib_on_the_bundled_photo_matches_the_bundled_pts(dlib_detector):
    assert isinstance(dlib_detector, LandmarkDetector)
    img = _read_rgb8(data_path("astronaut.png"))
    assert img.shape == (512, 512, 3)
    pts = detect_landmarks(img, dlib_detector, source="astronaut.png")
    ref = read_pts(data_path("astronaut.pts"))
    err = np.linalg.norm(pts - ref, axis=1)
    assert err.mean() < 3.0
    # the face, not the round mission patch that dlib also reports
    assert 170 < pts[:, 0].mean() < 270 and 80 < pts[:, 1].mean() < 180


@needs_dlib
def test_dlib_linear_float_input_gives_the_same_points(dlib_detector):
    from mitsuface.io.image import read_image

    lin = read_image(data_path("astronaut.png"))
    a = detect_landmarks(lin, dlib_detector)
    b = detect_landmarks(_read_rgb8(data_path("astronaut.png")), dlib_detector)
    assert np.abs(a - b).max() < 1.5


@needs_dlib
def test_dlib_on_einstein_against_ground_truth(dlib_detector):
    """dlib's default single-scale call finds only the seated man (52 px) in this photo;
    the multi-scale search and the largest-face rule find Einstein, within ~3 px of the
    ground truth (internal = pts - 0.5, dlib parts + 0.5)."""
    path = shared_file("images/einstein.jpg")
    gt = read_pts(shared_file("images/einstein.pts"))
    det, notes = detect_face(_read_rgb8(path), dlib_detector, source=path)
    err = np.linalg.norm(det.points - gt, axis=1)
    assert err.mean() < 4.0, f"mean error {err.mean():.2f} px"
    assert np.abs((det.points - gt).mean(axis=0)).max() < 1.5    # no systematic offset
    assert any("faces found" in n for n in notes)
