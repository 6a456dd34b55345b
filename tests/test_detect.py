"""Landmark detectors: the missing-package errors, the choice among faces, MediaPipe (the
default) and dlib on real photos, the shipped 478 -> 68 map and bundle, no-face errors."""
from __future__ import annotations

import sys

import numpy as np
import pytest
from conftest import shared_file

from mitsuface.data import data_path
from mitsuface.io.landmarks import read_pts
from mitsuface.landmarks.detect import (Detection, DetectorUnavailableError, LandmarkDetector, NoFaceError,
                                        choose_detection, detect_face, detect_landmarks, get_detector, to_srgb_uint8)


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
    names = ["dlib", "auto"]
    monkeypatch.setitem(sys.modules, "mediapipe", None)  # "auto" falls back to dlib only without it
    for name in names:
        with pytest.raises(DetectorUnavailableError) as err:
            get_detector(name)
        msg = str(err.value)
        assert "pip install 'mitsuface[detect]'" in msg
        assert "300-W" in msg and "non-commercial" in msg
        assert "--landmarks" in msg
    assert "pip install mediapipe" in str(pytest.raises(DetectorUnavailableError, get_detector, "auto").value)
    assert issubclass(DetectorUnavailableError, ImportError)


def test_missing_mediapipe_names_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "mediapipe", None)
    with pytest.raises(DetectorUnavailableError, match="pip install mediapipe.*--landmarks"):
        get_detector("mediapipe")


def test_unknown_detector_name():
    with pytest.raises(ValueError, match="unknown landmark detector 'opencv'.*mediapipe, dlib"):
        get_detector("opencv")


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
    with caplog.at_level("WARNING", logger="mitsuface.landmarks.detect"):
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


# ---------------------------------------------------------- MediaPipe (default install)
def _iod(points: np.ndarray) -> float:
    return float(np.linalg.norm(points[36:42].mean(0) - points[42:48].mean(0)))


@pytest.fixture(scope="module")
def mp_detector():
    from mitsuface.landmarks.detect import MediaPipeDetector

    return MediaPipeDetector()


def test_auto_prefers_mediapipe(mp_detector):
    det = get_detector("auto")
    assert det.name == "mediapipe" and isinstance(det, LandmarkDetector)
    assert isinstance(mp_detector, LandmarkDetector)


def test_mediapipe_on_the_bundled_photo_matches_the_bundled_pts(mp_detector):
    """astronaut.pts was made by dlib (not ground truth): the two detectors agree within
    about 2.4 px (5 % of the inter-ocular distance) on this 88 px face; measured 2.39 px mean,
    1.86 px on the 51 inner points."""
    img = _read_rgb8(data_path("astronaut.png"))
    det, notes = detect_face(img, mp_detector, source="astronaut.png")
    ref = read_pts(data_path("astronaut.pts"))
    err = np.linalg.norm(det.points - ref, axis=1)
    assert err.mean() < 3.2, f"mean {err.mean():.2f} px"
    assert err[17:].mean() < 2.5, f"inner mean {err[17:].mean():.2f} px"
    assert np.abs((det.points - ref)[17:].mean(axis=0)).max() < 1.5
    assert not any("faces found" in n for n in notes)      # one face (no mission patch)
    assert det.score > 0.5


def test_mediapipe_linear_float_and_grey_input(mp_detector):
    from mitsuface.io.image import read_image

    rgb8 = _read_rgb8(data_path("astronaut.png"))
    a = detect_landmarks(read_image(data_path("astronaut.png")), mp_detector)
    b = detect_landmarks(rgb8, mp_detector)
    assert np.abs(a - b).mean() < 0.5
    grey = np.round(rgb8 @ np.array([0.299, 0.587, 0.114])).astype(np.uint8)    # (H, W)
    c = detect_landmarks(grey, mp_detector)
    assert np.linalg.norm(c - b, axis=1).mean() < 2.0


def test_mediapipe_follows_an_in_plane_rotation(mp_detector):
    """The demo photo turned by 25 degrees: the upright re-crop gives the same points, turned."""
    from PIL import Image

    img = _read_rgb8(data_path("astronaut.png"))
    ref = detect_landmarks(img, mp_detector)
    ang = np.radians(25.0)
    turned = np.asarray(Image.fromarray(img).rotate(25.0, resample=Image.BICUBIC, center=(256, 256),
                                                    fillcolor=(127, 127, 127)))
    # PIL turns counter-clockwise on screen: image point p -> c + R(-ang) (p - c), y down
    R = np.array([[np.cos(ang), np.sin(ang)], [-np.sin(ang), np.cos(ang)]])
    expected = (ref - 256.0) @ R.T + 256.0
    got = detect_landmarks(turned, mp_detector)
    err = np.linalg.norm(got - expected, axis=1)
    assert err[17:].mean() < 2.0, f"inner mean {err[17:].mean():.2f} px"


def test_mediapipe_finds_a_small_face_in_a_large_picture(mp_detector):
    """The demo photo shrunk to 160 px inside a 1024 x 768 noisy canvas: the whole picture
    gives MediaPipe no face, the tile search does; the points match the shrunk .pts."""
    from PIL import Image

    with Image.open(data_path("astronaut.png")) as im:
        small = np.asarray(im.convert("RGB").resize((160, 160), Image.LANCZOS))
    rng = np.random.default_rng(1)
    canvas = np.clip(rng.normal(120, 20, (768, 1024, 3)), 0, 255).astype(np.uint8)
    canvas[420:580, 700:860] = small
    expected = read_pts(data_path("astronaut.pts")) * (160 / 512) + np.array([700.0, 420.0])
    pts = detect_landmarks(canvas, mp_detector)
    err = np.linalg.norm(pts - expected, axis=1)
    assert err.mean() < 1.5, f"mean {err.mean():.2f} px"


def test_mediapipe_on_einstein_against_ground_truth(mp_detector):
    """The whole image gives MediaPipe no face (small grey face); the tile search finds
    Einstein and the seated man, the largest-face rule takes Einstein.  Measured: 3.63 px
    mean (11.0 % of the inter-ocular distance), 2.45 px on the 51 inner points (dlib: 3.01
    and 2.95); the jaw points (7.1 px) lie along the outline, where the model's jaw vertices
    and the annotators' convention differ, and the fit slides them."""
    path = shared_file("images/einstein.jpg")
    gt = read_pts(shared_file("images/einstein.pts"))
    det, notes = detect_face(_read_rgb8(path), mp_detector, source=path)
    err = np.linalg.norm(det.points - gt, axis=1)
    assert err.mean() < 4.5, f"mean error {err.mean():.2f} px"
    assert err[17:].mean() < 3.2, f"inner mean {err[17:].mean():.2f} px"
    assert 100 * err.mean() / _iod(gt) < 14.0
    assert any("faces found" in n for n in notes)


def test_no_face_in_a_real_picture_is_an_input_error(mp_detector, tmp_path):
    """A gradient with noise, written and read back as a PNG: no face -> NoFaceError naming
    the file; and the CLI exits 2 with that message, writing nothing."""
    import subprocess

    from PIL import Image

    from mitsuface.fit.photos import load_photo
    from mitsuface.io.errors import InputFileError

    rng = np.random.default_rng(3)
    h, w = 360, 480
    grad = np.linspace(30, 220, w)[None, :, None] * np.ones((h, 1, 3))
    pic = np.clip(0.75 * grad + rng.normal(0, 25, (h, w, 3)), 0, 255).astype(np.uint8)
    path = tmp_path / "wall.png"
    Image.fromarray(pic).save(path)
    assert mp_detector.detect(_read_rgb8(path)) == []
    with pytest.raises(NoFaceError) as err:
        load_photo(path, None)
    assert isinstance(err.value, InputFileError) and err.value.path == path
    assert f"no face found in {path} (detector mediapipe)" in str(err.value)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "mitsuface.cli", "fit", str(path), "--landmarks", "auto",
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr
    assert "no face found in" in r.stderr and "wall.png" in r.stderr and "--landmarks" in r.stderr
    assert not out.exists()


# ------------------------------------------------------ the shipped map and bundle
def test_the_shipped_map_is_complete_affine_and_matches_the_bundle():
    import hashlib

    from mitsuface.data import load_default_model
    from mitsuface.landmarks.mediapipe_ibug68 import N_MEDIAPIPE, default_mapping

    m = default_mapping()
    assert m.indices.shape[0] == 68 and m.weights.shape == m.indices.shape
    assert m.indices.min() >= 0 and m.indices.max() < N_MEDIAPIPE
    assert m.weights.min() >= 0.0 and np.allclose(m.weights.sum(1), 1.0)
    assert len(np.unique(m.indices)) > 100                   # spread over the mesh, not a few points
    bundle = data_path("face_landmarker.task")
    assert m.metadata["bundle_sha256"] == hashlib.sha256(bundle.read_bytes()).hexdigest()
    assert m.metadata["model_id"] == load_default_model().id
    assert m.metadata["source"] == "scripts/derive_mediapipe_ibug68.py"
    # affine weights: mapping commutes with any affine map of the image
    rng = np.random.default_rng(0)
    P = rng.uniform(0, 500, (N_MEDIAPIPE, 2))
    A, t = np.array([[0.8, -0.3], [0.4, 1.1]]), np.array([12.0, -7.0])
    np.testing.assert_allclose(m.apply(P @ A.T + t), m.apply(P) @ A.T + t, atol=1e-9)


def test_a_corrupt_map_file_is_an_input_error(tmp_path):
    import json

    from mitsuface.io.errors import InputFileError
    from mitsuface.landmarks.mediapipe_ibug68 import load_mapping

    d = json.loads(data_path("mediapipe_ibug68.json").read_text())
    bad = dict(d, format_version=99)
    (tmp_path / "v.json").write_text(json.dumps(bad))
    with pytest.raises(InputFileError, match="version"):
        load_mapping(tmp_path / "v.json")
    bad = dict(d, indices=[row[:-1] for row in d["indices"]])
    (tmp_path / "s.json").write_text(json.dumps(bad))
    with pytest.raises(InputFileError, match=r"\(68, K\)"):
        load_mapping(tmp_path / "s.json")
    (tmp_path / "t.json").write_text("{not json")
    with pytest.raises(InputFileError):
        load_mapping(tmp_path / "t.json")


def test_the_bundle_ships_with_its_licence():
    import zipfile

    text = data_path("LICENSE-MediaPipe-FaceLandmarker.txt").read_text()
    assert "Apache License" in text and "Version 2.0, January 2004" in text
    assert "TERMS AND CONDITIONS FOR USE, REPRODUCTION, AND DISTRIBUTION" in text
    with zipfile.ZipFile(data_path("face_landmarker.task")) as z:
        names = set(z.namelist())
    assert {"face_detector.tflite", "face_landmarks_detector.tflite"} <= names


def test_crop_warp_is_an_exact_crop_for_a_shift():
    from mitsuface.landmarks.detect import _square_frame, _warp

    img = np.random.default_rng(0).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    A, c = _square_frame((40.0, 30.0), 20.0, 0.0, 20)
    np.testing.assert_array_equal(_warp(img, A, c, 20), img[20:40, 30:50])
    A, c = _square_frame((40.0, 30.0), 20.0, np.pi / 2, 20)     # a quarter turn
    np.testing.assert_array_equal(_warp(img, A, c, 20), np.rot90(img[20:40, 30:50], k=1))


def test_landmarks_of_another_photo_are_told_apart(mp_detector):
    """The check behind ``fit``'s refusal of landmarks that belong to no face of the photo."""
    from mitsuface.io.image import read_image
    from mitsuface.landmarks.detect import LANDMARK_MATCH_IOD, landmark_disagreement

    img = read_image(data_path("astronaut.png"))
    own = read_pts(data_path("astronaut.pts"))
    assert landmark_disagreement(img, own, mp_detector) < 0.25 * LANDMARK_MATCH_IOD
    assert landmark_disagreement(img, own + np.array([220.0, 200.0]), mp_detector) > 4 * LANDMARK_MATCH_IOD
    assert landmark_disagreement(np.full((256, 256, 3), 0.3, np.float32), own * 0.5, mp_detector) is None
