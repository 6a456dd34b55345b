"""Hostile but realistic use of every command: bad files, bad numbers, bad places, signals.

Every bad file is built here.  Each case asserts the exit status (2), that the message
names the culprit (argument or file), that there is no traceback, and that nothing that
existed before (earlier outputs, the inputs) changed by a byte -- nor was anything new
written.  Most cases fail before Mitsuba loads, so they run in batches: one child process
calls ``mitsuface.cli.main`` for many command lines (``_batch``).  The fits (earlier
result, stale files, signals, ``--deterministic``) are real ``mitsuface fit`` runs with a
tiny schedule.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mitsuface.data import data_path, default_model_path

pytestmark = pytest.mark.skipif(not default_model_path().exists(), reason="default model not built")

PHOTO = data_path("astronaut.png")
PTS = data_path("astronaut.pts")

TINY_SCHEDULE = """
[[stage]]
name = "coarse"
iterations = 4
resolution = 32
spp = 1
free = ["shape", "expression", "rotation", "translation", "ambient", "directed"]
n_shape = 5
[[stage]]
name = "fine"
iterations = 2
resolution = 48
spp = 1
free = ["shape", "color"]
"""

LONG_SCHEDULE = """
[[stage]]
name = "coarse"
iterations = 5000
resolution = 32
spp = 1
free = ["shape", "rotation", "translation"]
n_shape = 5
"""

_RUNNER = r"""
import contextlib, io, json, sys
prelude = sys.argv[1]
exec(prelude)
from mitsuface.cli import main
results = []
for argv in json.loads(sys.stdin.read()):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse
            rc = e.code if isinstance(e.code, int) else 1
        except BaseException as e:
            import traceback
            traceback.print_exc()
            rc = -999
    results.append({"rc": rc, "stderr": err.getvalue(), "stdout": out.getvalue()})
print(json.dumps(results))
"""

NO_EXTRAS = ("import sys\n"
             "for m in ('scipy', 'h5py', 'mediapipe', 'dlib', 'face_recognition_models'):\n"
             "    sys.modules[m] = None  # as if the package were not installed: find_spec -> None, import fails\n")


def _batch(cases: list[list[str]], *, prelude: str = "", env: dict | None = None) -> list[dict]:
    """Run ``mitsuface.cli.main(argv)`` for each argv in one child process."""
    r = subprocess.run([sys.executable, "-c", _RUNNER, prelude], input=json.dumps(cases), capture_output=True,
                       text=True, timeout=600, env={**os.environ, **(env or {})})
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _cli(*args, env=None, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mitsuface.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})})


def _snapshot(root: Path) -> dict[str, str]:
    """Every file and folder under ``root``: path -> sha256 (or 'dir')."""
    snap = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_dir():
            snap[rel] = "dir"
        elif p.is_file():
            snap[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return snap


def _assert_one_line_error(res: dict, culprits, rc: int = 2) -> None:
    err = res["stderr"]
    assert res["rc"] == rc, f"exit status {res['rc']} (wanted {rc}):\n{err}"
    assert "Traceback" not in err, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert lines and (lines[-1].startswith("mitsuface: error:") or lines[-1].startswith("usage:")
                      or "error:" in lines[-1]), err
    if rc == 2 and lines[-1].startswith("mitsuface: error:") and not lines[0].startswith("usage:"):
        assert len(lines) == 1, f"more than one line:\n{err}"
    for c in ([culprits] if isinstance(culprits, str) else culprits):
        assert str(c) in err, f"message does not name {c!r}:\n{err}"


# ------------------------------------------------------------------ the workspace
def _write_pts(path: Path, pts) -> Path:
    from mitsuface.io.landmarks import write_pts

    return write_pts(path, np.asarray(pts, float))


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    """A workspace with earlier outputs (a real sample, a real fit) and every bad file."""
    w = tmp_path_factory.mktemp("hostile")
    shutil.copy(PHOTO, w / "photo.png")
    shutil.copy(PTS, w / "photo.pts")
    (w / "tiny.toml").write_text(TINY_SCHEDULE)
    r = _cli("sample", "-n", 2, "--seed", 1, "--out", w / "earlier_faces")
    assert r.returncode == 0, r.stderr
    good = json.loads((w / "earlier_faces" / "face_000.json").read_text())
    # ---- JSON
    def js(name, d):
        (w / name).write_text(json.dumps(d) if not isinstance(d, str) else d)

    d = json.loads(json.dumps(good)); d["pose"]["yaw_rad"] = None; js("null_yaw.json", d)
    d = json.loads(json.dumps(good)); d["coefficients"] = None; js("null_coeffs.json", d)
    d = json.loads(json.dumps(good)); d["format_version"] = None; js("null_version.json", d)
    d = json.loads(json.dumps(good)); d["coefficients"]["shape"] = d["coefficients"]["shape"] * 4
    js("too_many.json", d)
    d = json.loads(json.dumps(good)); d["model_id"] = "some-other-model"; js("other_model.json", d)
    d = json.loads(json.dumps(good)); d["pose"] = [1, 2, 3]; js("pose_list.json", d)
    d = json.loads(json.dumps(good)); d["coefficients"]["shape"][3] = "big"; js("string_coeff.json", d)
    js("truncated.json", json.dumps(good)[:200])
    js("list.json", "[1, 2, 3]")
    (w / "binary.json").write_bytes(b"\xff\xfe\x00garbage\x9c")
    # ---- images
    (w / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really a png")
    src = np.asarray(Image.open(PHOTO).convert("RGB"))
    Image.fromarray(src[..., 0]).save(w / "grey.png")
    Image.fromarray(np.dstack([src, np.full(src.shape[:2], 255, np.uint8)])).save(w / "rgba.png")
    Image.fromarray(src[:20, :20]).save(w / "tiny.png")
    Image.fromarray(np.full((64, 64), 30000, np.uint16)).save(w / "deep16.png")
    Image.fromarray(src[::-1].copy()).save(w / "other_photo.png")  # a different photo
    (w / "a_folder.png").mkdir()
    (w / "empty.jpg").write_bytes(b"")
    from mitsuface.io.image import write_exr

    lin = np.full((64, 64, 3), 0.2, np.float32)
    lin[10, 10] = np.nan
    write_exr(w / "nan_pixel.exr", lin)
    # ---- landmarks
    gt = np.loadtxt(PTS, skiprows=3, max_rows=68)
    _write_pts(w / "few.pts", gt[:10] - 0.5)
    _write_pts(w / "same_point.pts", np.full((68, 2), 100.0))
    i = np.arange(68.0)
    _write_pts(w / "on_a_line.pts", np.stack([3 * i, 2 * i + 5], 1))
    _write_pts(w / "far_away.pts", gt - 0.5 + 1e5)
    _write_pts(w / "copy_of_photo.pts", gt - 0.5)
    _write_pts(w / "elsewhere.pts", gt - 0.5 + np.array([220.0, 200.0]))  # a face where the photo has none
    (w / "nan.pts").write_text("version: 1\nn_points: 68\n{\n" + "nan nan\n" * 68 + "}\n")
    (w / "binary.pts").write_bytes(bytes(range(256)))
    # ---- schedules
    (w / "stage_list.toml").write_text("stage = [1, 2]\n")
    (w / "string_iters.toml").write_text('[[stage]]\nname = "a"\niterations = "5"\nresolution = 32\n')
    (w / "huge_res.toml").write_text('[[stage]]\nname = "a"\niterations = 5\nresolution = 100000\n')
    (w / "bad_syntax.toml").write_text("[[stage]\nname = \n")
    (w / "nan_rate.toml").write_text('[[stage]]\nname = "a"\niterations = 5\nresolution = 32\n'
                                     '[stage.learning_rates]\nshape = nan\n')
    (w / "unknown_key.toml").write_text('[[stage]]\nname = "a"\niterations = 5\nresolution = 32\nbogus = 1\n')
    # ---- model files
    model = default_model_path().read_bytes()
    zf = zipfile.ZipFile(default_model_path())
    info = zf.infolist()[2]
    dam = bytearray(model)
    dam[info.header_offset:info.header_offset + 4] = b"XXXX"  # a damaged member header
    (w / "damaged_header.npz").write_bytes(bytes(dam))
    big = max(zf.infolist(), key=lambda x: x.compress_size)
    dam = bytearray(model)
    off = big.header_offset + 30 + len(big.filename) + 500
    dam[off:off + 64] = bytes(64)  # damaged compressed data
    (w / "damaged_data.npz").write_bytes(bytes(dam))
    (w / "truncated.npz").write_bytes(model[: len(model) // 3])
    arrays = dict(np.load(default_model_path()))
    arrays["shape/mean"] = arrays["shape/mean"] * np.nan
    np.savez_compressed(w / "nan_mean.npz", **arrays)
    arrays = dict(np.load(default_model_path()))
    arrays["triangles"] = arrays["triangles"] + 10 ** 7
    np.savez_compressed(w / "bad_triangles.npz", **arrays)
    shutil.copy(PHOTO, w / "photo_named.npz")
    (w / "bfm.mat").write_bytes(b"MATLAB 5.0 MAT-file, Platform: GLNXA64" + bytes(200))
    (w / "bfm.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(600))
    # ---- places
    (w / "a_file").write_text("I am a file, not a folder")
    (w / "not_a_result").mkdir()
    (w / "not_a_result" / "holiday.jpg").write_bytes(b"precious")
    (w / "scans").mkdir()
    (w / "one_scan").mkdir()
    shutil.copy(w / "earlier_faces" / "face_000.ply", w / "one_scan" / "face_000.ply")
    (w / "two_scans").mkdir()
    for k in (0, 1):
        shutil.copy(w / "earlier_faces" / f"face_00{k}.ply", w / "two_scans" / f"face_00{k}.ply")
    (w / "existing_dir.png").mkdir()
    (w / "scene.xml").write_text((Path(__file__).resolve().parents[1] / "scenes" / "studio.xml").read_text()
                                 if (Path(__file__).resolve().parents[1] / "scenes" / "studio.xml").exists()
                                 else "<scene version='3.0.0'/>")
    return w


@pytest.fixture(scope="module")
def earlier_fit(ws) -> Path:
    """A real earlier fit result (tiny schedule, Phong), from an EXIF-rotated photo."""
    src = Image.open(PHOTO).convert("RGB")
    # store the pixels rotated and tag them "rotate 90 CW to display": a viewer shows the upright photo
    exif = Image.Exif()
    exif[0x0112] = 6
    src.transpose(Image.Transpose.ROTATE_90).save(ws / "phone.png", exif=exif)
    out = ws / "earlier_fit"
    r = subprocess.run([sys.executable, "-m", "mitsuface.cli", "fit", "phone.png", "--landmarks", "photo.pts",
                        "--schedule", "tiny.toml", "--renderer", "phong", "--spp", "1", "--out", "earlier_fit"],
                       capture_output=True, text=True, timeout=600, cwd=ws)  # relative paths, from ws
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr and "coarse: started" in r.stderr, r.stderr  # a log, not terminal frames
    summary = json.loads((out / "summary.json").read_text())
    assert summary["images"][0]["image"] == str(ws / "phone.png")  # absolute: the folder means the same anywhere
    return out


# ------------------------------------------------------------------ the cases
def _cases(w: Path) -> list[tuple[str, list, object]]:
    """(id, argv, culprit(s) the message must name)."""
    F = str(w / "earlier_faces" / "face_000.json")
    G = str(w / "earlier_faces" / "face_001.json")
    photo, pts, sched = str(w / "photo.png"), str(w / "photo.pts"), str(w / "tiny.toml")
    out = str(w / "new_out")
    fit = ["fit", photo, "--landmarks", pts, "--schedule", sched, "--quiet", "--renderer", "phong"]
    render = ["render", F, "--scene", str(w / "scene.xml")]
    return [
        # sample
        ("sample-n-negative", ["sample", "-n", "-1", "--out", out], "-n"),
        ("sample-n-zero", ["sample", "-n", "0", "--out", out], "-n"),
        ("sample-n-huge", ["sample", "-n", "1000000000", "--out", out], ["-n", "--no-limits"]),
        ("sample-seed-negative", ["sample", "--seed", "-1", "--out", out], "--seed"),
        ("sample-seed-too-big", ["sample", "--seed", str(2 ** 31), "--out", out], "--seed"),
        ("sample-scale-nan", ["sample", "--scale", "nan", "--out", out], "--scale"),
        ("sample-distance-inf", ["sample", "--distance", "inf", "--out", out], "--distance"),
        ("sample-expression-negative", ["sample", "--expression-scale", "-1", "--out", out], "--expression-scale"),
        ("sample-out-is-file", ["sample", "--out", str(w / "a_file")], ["--out", "a_file"]),
        ("sample-out-under-file", ["sample", "--out", str(w / "a_file" / "sub")], ["--out", "a_file"]),
        ("sample-out-proc", ["sample", "--out", "/proc/mitsuface_out"], ["--out", "/proc"]),
        ("sample-out-sys", ["sample", "--out", "/sys/mitsuface_out"], ["--out", "/sys"]),
        ("sample-model-missing", ["sample", "--model", str(w / "missing.npz"), "--out", out], "missing.npz"),
        ("sample-model-png-named-npz", ["sample", "--model", str(w / "photo_named.npz"), "--out", out],
         "photo_named.npz"),
        ("sample-model-damaged-header", ["sample", "--model", str(w / "damaged_header.npz"), "--out", out],
         "damaged_header.npz"),
        ("sample-model-damaged-data", ["sample", "--model", str(w / "damaged_data.npz"), "--out", out],
         "damaged_data.npz"),
        ("sample-model-truncated", ["sample", "--model", str(w / "truncated.npz"), "--out", out], "truncated.npz"),
        ("sample-model-nan-mean", ["sample", "--model", str(w / "nan_mean.npz"), "--out", out],
         ["nan_mean.npz", "shape/mean"]),
        ("sample-model-bad-triangles", ["sample", "--model", str(w / "bad_triangles.npz"), "--out", out],
         ["bad_triangles.npz", "triangle"]),
        # info
        ("info-missing", ["info", str(w / "missing.npz")], "missing.npz"),
        ("info-damaged", ["info", str(w / "damaged_header.npz")], "damaged_header.npz"),
        ("info-folder", ["info", str(w / "scans")], "scans"),
        # edit
        ("edit-null-field", ["edit", str(w / "null_yaw.json"), "--attribute", "smile=1", "--out", out],
         ["null_yaw.json", "pose.yaw_rad"]),
        ("edit-null-coefficients", ["edit", str(w / "null_coeffs.json"), "--attribute", "smile=1", "--out", out],
         ["null_coeffs.json", "coefficients"]),
        ("edit-null-version", ["edit", str(w / "null_version.json"), "--attribute", "smile=1", "--out", out],
         ["null_version.json", "format_version"]),
        ("edit-too-many-coefficients", ["edit", str(w / "too_many.json"), "--attribute", "smile=1", "--out", out],
         ["too_many.json", "coefficients.shape"]),
        ("edit-other-model", ["edit", str(w / "other_model.json"), "--attribute", "smile=1", "--out", out],
         ["other_model.json", "some-other-model"]),
        ("edit-pose-list", ["edit", str(w / "pose_list.json"), "--attribute", "smile=1", "--out", out],
         ["pose_list.json", "pose"]),
        ("edit-string-coefficient", ["edit", str(w / "string_coeff.json"), "--attribute", "smile=1", "--out", out],
         "string_coeff.json"),
        ("edit-truncated-json", ["edit", str(w / "truncated.json"), "--attribute", "smile=1", "--out", out],
         "truncated.json"),
        ("edit-json-list", ["edit", str(w / "list.json"), "--attribute", "smile=1", "--out", out], "list.json"),
        ("edit-binary-json", ["edit", str(w / "binary.json"), "--attribute", "smile=1", "--out", out], "binary.json"),
        ("edit-strength-word", ["edit", F, "--attribute", "smile=lots", "--out", out], ["--attribute", "smile=lots"]),
        ("edit-strength-nan", ["edit", F, "--attribute", "smile=nan", "--out", out], "--attribute smile"),
        ("edit-unknown-attribute", ["edit", F, "--attribute", "wings=1", "--out", out], "wings"),
        ("edit-name-with-folder", ["edit", F, "--attribute", "smile=1", "--name", "../escape", "--out", out],
         "--name"),
        ("edit-face-missing", ["edit", str(w / "absent.json"), "--attribute", "smile=1", "--out", out], "absent.json"),
        # morph, caricature
        ("morph-one-step", ["morph", F, G, "--steps", "1", "--out", out], "--steps"),
        ("morph-steps-huge", ["morph", F, G, "--steps", "100000000", "--out", out], ["--steps", "--no-limits"]),
        ("morph-b-missing", ["morph", F, str(w / "gone.json"), "--out", out], "gone.json"),
        ("caricature-factor-nan", ["caricature", F, "--factor", "nan", "--out", out], "--factor"),
        ("caricature-factor-huge", ["caricature", F, "--factor", "1e9", "--out", out], ["--factor", "--no-limits"]),
        # render (all fail before Mitsuba is loaded)
        ("render-spp-zero", render + ["--spp", "0", "--out", str(w / "r.png")], "--spp"),
        ("render-spp-negative", render + ["--spp", "-4", "--out", str(w / "r.png")], "--spp"),
        ("render-spp-huge", render + ["--spp", "100000000", "--out", str(w / "r.png")], ["--spp", "--no-limits"]),
        ("render-width-zero", render + ["--width", "0", "--out", str(w / "r.png")], "--width"),
        ("render-height-huge", render + ["--height", "1000000", "--out", str(w / "r.png")], "--height"),
        ("render-turntable-negative", render + ["--turntable", "-1", "--out", str(w / "turn")], "--turntable"),
        ("render-turntable-huge", render + ["--turntable", "1000000", "--out", str(w / "turn")],
         ["--turntable", "--no-limits"]),
        ("render-out-jpg", render + ["--out", str(w / "r.jpg")], ["--out", "r.jpg"]),
        ("render-out-is-folder", render + ["--out", str(w / "existing_dir.png")], ["--out", "existing_dir.png"]),
        ("render-turntable-out-is-file", render + ["--turntable", "3", "--out", str(w / "a_file")],
         ["--out", "a_file"]),
        ("render-out-sys", render + ["--out", "/sys/kernel/x.png"], ["--out", "/sys"]),
        ("render-scene-missing", ["render", F, "--scene", str(w / "nope.xml"), "--out", str(w / "r.png")],
         "nope.xml"),
        ("render-params-null", ["render", str(w / "null_yaw.json"), "--scene", str(w / "scene.xml"),
                                "--out", str(w / "r.png")], ["null_yaw.json", "pose.yaw_rad"]),
        # build-model, convert-model
        ("build-folder-missing", ["build-model", str(w / "no_scans"), "--out", str(w / "m.npz")], "no_scans"),
        ("build-components-zero", ["build-model", str(w / "scans"), "--components", "0", "--out", str(w / "m.npz")],
         "--components"),
        ("build-variance-above-one", ["build-model", str(w / "scans"), "--variance", "1.5", "--out",
                                      str(w / "m.npz")], "--variance"),
        ("build-empty-folder", ["build-model", str(w / "scans"), "--out", str(w / "m.npz")], ["scans", "found 0"]),
        ("build-one-exemplar", ["build-model", str(w / "one_scan"), "--out", str(w / "m.npz")],
         ["one_scan", "found 1"]),
        ("build-out-txt", ["build-model", str(w / "two_scans"), "--out", str(w / "m.txt")], ["--out", "m.txt"]),
        ("convert-input-missing", ["convert-model", str(w / "bfm_absent.mat"), str(w / "c.npz")], "bfm_absent.mat"),
        ("convert-output-txt", ["convert-model", str(default_model_path()), str(w / "c.txt")], ["output", "c.txt"]),
        ("convert-damaged", ["convert-model", str(w / "damaged_data.npz"), str(w / "c.npz")], "damaged_data.npz"),
        # fit: images
        ("fit-image-missing", ["fit", str(w / "nope.jpg"), "--landmarks", pts, "--out", out], "nope.jpg"),
        ("fit-image-broken", ["fit", str(w / "broken.png"), "--landmarks", pts, "--out", out], "broken.png"),
        ("fit-image-empty", ["fit", str(w / "empty.jpg"), "--landmarks", pts, "--out", out], "empty.jpg"),
        ("fit-image-folder", ["fit", str(w / "a_folder.png"), "--landmarks", pts, "--out", out], "a_folder.png"),
        ("fit-image-grey", ["fit", str(w / "grey.png"), "--landmarks", pts, "--out", out],
         ["grey.png", "--allow-grey"]),
        ("fit-image-rgba", ["fit", str(w / "rgba.png"), "--landmarks", pts, "--out", out], "rgba.png"),
        ("fit-image-tiny", ["fit", str(w / "tiny.png"), "--landmarks", pts, "--out", out], "tiny.png"),
        ("fit-image-exr-nan", ["fit", str(w / "nan_pixel.exr"), "--landmarks", pts, "--out", out],
         ["nan_pixel.exr", "NaN"]),
        ("fit-image-16bit", ["fit", str(w / "deep16.png"), "--landmarks", pts, "--out", out], "deep16.png"),
        # fit: landmarks
        ("fit-pts-missing", ["fit", photo, "--landmarks", str(w / "nope.pts"), "--out", out], "nope.pts"),
        ("fit-pts-few", ["fit", photo, "--landmarks", str(w / "few.pts"), "--out", out], "few.pts"),
        ("fit-pts-one-spot", ["fit", photo, "--landmarks", str(w / "same_point.pts"), "--out", out],
         "same_point.pts"),
        ("fit-pts-on-a-line", ["fit", photo, "--landmarks", str(w / "on_a_line.pts"), "--out", out],
         "on_a_line.pts"),
        ("fit-pts-far-away", ["fit", photo, "--landmarks", str(w / "far_away.pts"), "--out", out], "far_away.pts"),
        ("fit-pts-nan", ["fit", photo, "--landmarks", str(w / "nan.pts"), "--out", out], "nan.pts"),
        ("fit-pts-binary", ["fit", photo, "--landmarks", str(w / "binary.pts"), "--out", out], "binary.pts"),
        ("fit-landmark-count-mismatch", ["fit", photo, "--landmarks", pts, pts, "--out", out], "--landmarks"),
        ("fit-one-pts-two-photos", ["fit", photo, str(w / "other_photo.png"), "--landmarks", pts, "--out", out],
         ["--landmarks", "photo.pts", "other_photo.png"]),
        ("fit-identical-pts-two-photos", ["fit", photo, str(w / "other_photo.png"), "--landmarks", pts,
                                          str(w / "copy_of_photo.pts"), "--out", out],
         ["--landmarks", "copy_of_photo.pts"]),
        # fit: schedules and numbers
        ("fit-schedule-stage-list", fit[:4] + ["--schedule", str(w / "stage_list.toml"), "--out", out],
         ["stage_list.toml", "[[stage]]"]),
        ("fit-schedule-string", fit[:4] + ["--schedule", str(w / "string_iters.toml"), "--out", out],
         ["string_iters.toml", "iterations"]),
        ("fit-schedule-huge-res", fit[:4] + ["--schedule", str(w / "huge_res.toml"), "--out", out],
         ["huge_res.toml", "resolution"]),
        ("fit-schedule-syntax", fit[:4] + ["--schedule", str(w / "bad_syntax.toml"), "--out", out],
         "bad_syntax.toml"),
        ("fit-schedule-nan-rate", fit[:4] + ["--schedule", str(w / "nan_rate.toml"), "--out", out],
         ["nan_rate.toml", "learning_rates.shape"]),
        ("fit-schedule-unknown-key", fit[:4] + ["--schedule", str(w / "unknown_key.toml"), "--out", out],
         ["unknown_key.toml", "bogus"]),
        ("fit-schedule-missing", fit[:4] + ["--schedule", str(w / "absent.toml"), "--out", out], "absent.toml"),
        ("fit-iterations-scale-nan", fit + ["--iterations-scale", "nan", "--out", out], "--iterations-scale"),
        ("fit-iterations-scale-zero", fit + ["--iterations-scale", "0", "--out", out], "--iterations-scale"),
        ("fit-iterations-scale-huge", fit + ["--iterations-scale", "1e6", "--out", out], "--iterations-scale"),
        ("fit-resolution-zero", fit + ["--resolution", "0", "--out", out], "--resolution"),
        ("fit-resolution-huge", fit + ["--resolution", "100000", "--out", out], ["--resolution", "--no-limits"]),
        ("fit-seed-negative", fit + ["--seed", "-3", "--out", out], "--seed"),
        ("fit-seed-huge", fit + ["--seed", str(2 ** 40), "--out", out], "--seed"),
        ("fit-spp-zero", fit + ["--spp", "0", "--out", out], "--spp"),
        ("fit-renderer-unknown", fit[:-2] + ["--renderer", "raytrace", "--out", out], "--renderer"),
        ("fit-model-damaged", fit + ["--model", str(w / "damaged_header.npz"), "--out", out], "damaged_header.npz"),
        # fit: output locations
        ("fit-out-is-file", fit + ["--out", str(w / "a_file")], ["--out", "a_file"]),
        ("fit-out-other-files", fit + ["--out", str(w / "not_a_result")], ["--out", "holiday.jpg"]),
        ("fit-out-proc", fit + ["--out", "/proc/self/fit"], ["--out", "/proc"]),
        ("fit-out-under-file", fit + ["--out", str(w / "a_file" / "fit")], ["--out", "a_file"]),
        # texture, relight, register, edit FITDIR
        ("texture-fitdir-missing", ["texture", str(w / "no_fit")], ["no_fit", "no such folder"]),
        ("texture-fitdir-without-params", ["texture", str(w / "not_a_result")], ["not_a_result", "params.json"]),
        ("texture-fitdir-is-file", ["texture", str(w / "a_file")], ["a_file", "fit result folder"]),
        ("texture-size-zero", ["texture", str(w / "earlier_fit"), "--texture-size", "0"], "--texture-size"),
        ("texture-size-huge", ["texture", str(w / "earlier_fit"), "--texture-size", "100000"],
         ["--texture-size", "--no-limits"]),
        ("texture-ambient-spp-zero", ["texture", str(w / "earlier_fit"), "--ambient-spp", "0"], "--ambient-spp"),
        ("texture-refine-negative", ["texture", str(w / "earlier_fit"), "--refine", "-3"], ["--refine", ">= 0"]),
        ("texture-image-missing", ["texture", str(w / "earlier_fit"), "--image", str(w / "gone.png")], "gone.png"),
        ("relight-fitdir-missing", ["relight", str(w / "no_fit"), "--out", out], "no_fit"),
        ("relight-env-missing", ["relight", str(w / "earlier_fit"), "--env", str(w / "sky.exr"), "--out", out],
         ["sky.exr", "--env"]),
        ("relight-spp-zero", ["relight", str(w / "earlier_fit"), "--spp", "0", "--out", out], "--spp"),
        ("relight-turntable-huge", ["relight", str(w / "earlier_fit"), "--turntable", "100000", "--out", out],
         ["--turntable", "--no-limits"]),
        ("relight-out-other-files", ["relight", str(w / "earlier_fit"), "--out", str(w / "not_a_result")],
         ["--out", "holiday.jpg"]),
        ("register-scan-missing", ["register", str(w / "no_scan.obj"), "--landmarks", "auto", "--out", out],
         "no_scan.obj"),
        ("register-texture-size-negative", ["register", str(w / "two_scans" / "face_000.ply"), "--landmarks",
                                            "auto", "--texture-size", "-1", "--out", out], "--texture-size"),
        ("edit-fitdir-without-params", ["edit", str(w / "not_a_result"), "--attribute", "smile=1", "--out", out],
         ["not_a_result", "params.json"]),
        ("edit-expression-nan", ["edit", str(w / "earlier_fit"), "--expression", "smile=nan", "--out", out],
         "--expression smile"),
        # an output never replaces an input (issue 29)
        ("relight-out-is-the-fit", ["relight", str(w / "earlier_fit"), "--out", str(w / "earlier_fit")],
         ["--out", "earlier_fit", "input"]),
        ("edit-fitdir-out-is-the-fit", ["edit", str(w / "earlier_fit"), "--attribute", "smile=1", "--name", "face",
                                        "--out", str(w / "earlier_fit")], ["--out", "earlier_fit", "input"]),
        ("edit-json-overwrites-its-input", ["edit", F, "--attribute", "smile=1", "--name", "face_000",
                                            "--out", str(w / "earlier_faces")], ["--out", "face_000.json"]),
        ("morph-overwrites-an-input", ["morph", F, G, "--name", "face", "--steps", "2",
                                       "--out", str(w / "earlier_faces")], ["--out", "face_000.json"]),
        ("build-model-out-is-input", ["build-model", str(w / "two_scans"), "--out", str(w / "two_scans")],
         ["--out"]),
        # checks that come before the work (issue 29)
        ("build-register-two-scans", ["build-model", str(w / "two_scans"), "--register", "--out", str(w / "b.npz")],
         ["two_scans", "at least 3 scans"]),
        ("register-out-existing-file", ["register", str(w / "two_scans" / "face_000.ply"), "--landmarks", "auto",
                                        "--out", str(w / "a_file")], ["--out", "a_file"]),
        ("fit-landmarks-of-another-photo", fit[:2] + ["--landmarks", str(w / "elsewhere.pts"), "--out", out],
         ["elsewhere.pts", "inter-ocular", "--force"]),
        ("fit-abbreviated-flag", ["fit", photo, "--landmark", pts, "--out", out], "--landmark"),
        ("relight-out-image-with-turntable", ["relight", str(w / "earlier_fit"), "--turntable", "3",
                                              "--out", str(w / "relit.png")], ["--out", "folder"]),
        ("render-scene-unknown-name", ["render", F, "--scene", "no_such_scene", "--out", str(w / "r.png")],
         ["no_such_scene", "studio"]),
        ("convert-landmarks-for-npz", ["convert-model", str(default_model_path()), str(w / "c.npz"),
                                       "--landmarks", pts], "landmark mapping"),
        # demo
        ("demo-out-is-file", ["demo", "--out", str(w / "a_file")], ["--out", "a_file"]),
        ("demo-seed-negative", ["demo", "--seed", "-1", "--out", out], "--seed"),
        ("demo-spp-zero", ["demo", "--spp", "0", "--out", out], "--spp"),
    ]


def _case_ids():
    return [c[0] for c in _cases(Path("/x"))]


@pytest.fixture(scope="module")
def batch(ws, earlier_fit):
    """Run every case in one process; snapshot the workspace before and after."""
    cases = _cases(ws)
    before = _snapshot(ws)
    t = time.perf_counter()
    results = _batch([c[1] for c in cases])
    seconds = time.perf_counter() - t
    after = _snapshot(ws)
    return {c[0]: (c, r) for c, r in zip(cases, results)}, before, after, seconds


@pytest.mark.parametrize("case_id", _case_ids())
def test_hostile_case(batch, case_id):
    results, before, after, _ = batch
    (cid, argv, culprits), res = results[case_id]
    print(f"{case_id}: exit {res['rc']}: {res['stderr'].strip()}")
    _assert_one_line_error(res, culprits)


def test_no_failing_run_changed_or_wrote_anything(batch, ws):
    results, before, after, seconds = batch
    assert len(results) >= 50
    changed = sorted(k for k in before if after.get(k) != before[k])
    added = sorted(k for k in after if k not in before)
    assert not changed, f"earlier files changed: {changed}"
    assert not added, f"failing runs wrote: {added}"
    assert not Path("/proc/mitsuface_out").exists()
    assert seconds < 120, f"the batch of failing runs took {seconds:.0f} s: do they fail before the work?"


# ------------------------------------------------------------------ extras and environment
def test_missing_extras_are_named_before_work(ws):
    """A plain install (scipy, h5py and the detectors absent) asked for BFM or auto landmarks."""
    out = str(ws / "new_out")
    cases = [
        (["info", str(ws / "bfm.mat")], ["bfm.mat", "scipy", "mitsuface[bfm]"]),
        (["convert-model", str(ws / "bfm.h5"), str(ws / "c.npz")], ["bfm.h5", "h5py", "mitsuface[bfm]"]),
        (["sample", "--model", str(ws / "bfm.mat"), "--out", out], ["--model", "mitsuface[bfm]"]),
        (["fit", str(ws / "photo.png"), "--landmarks", "auto", "--out", out], ["--landmarks", "auto", "detect"]),
        (["fit", str(ws / "photo.png"), "--out", out], ["--landmarks", "detect"]),  # auto is the default
    ]
    before = _snapshot(ws)
    res = _batch([c[0] for c in cases], prelude=NO_EXTRAS)
    for (argv, culprits), r in zip(cases, res):
        _assert_one_line_error(r, culprits)
    assert _snapshot(ws) == before


def test_llvm_15_named_plain_libllvm_is_refused(ws, tmp_path):
    old = [p for p in ("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1", "/usr/lib/x86_64-linux-gnu/libLLVM-14.so.1")
           if Path(p).is_file()]
    plain = tmp_path / "libLLVM.so"
    if old:
        try:
            os.link(old[0], plain)
        except OSError:
            shutil.copyfile(old[0], plain)
    else:
        plain.write_bytes(b"\x7fELF not really")
    F = ws / "earlier_faces" / "face_000.json"
    before = _snapshot(ws)
    res = _batch([["render", str(F), "--scene", str(ws / "scene.xml"), "--out", str(ws / "r.png"), "--spp", "1"],
                  ["fit", str(ws / "photo.png"), "--landmarks", str(ws / "photo.pts"), "--out", str(ws / "nf")]],
                 env={"DRJIT_LIBLLVM_PATH": str(plain), "MITSUFACE_NO_CUDA": "1"})
    for r in res:
        _assert_one_line_error(r, ["DRJIT_LIBLLVM_PATH", "libllvm19"] + (["LLVM 1"] if old else []))
    assert _snapshot(ws) == before


def _mount_tmpfs(path: Path, options: str) -> bool:
    if os.geteuid() != 0 or not shutil.which("mount"):
        return False
    path.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_full_and_read_only_disks_are_found_before_the_fit(ws, tmp_path):
    full, ro = tmp_path / "full", tmp_path / "ro"
    if not _mount_tmpfs(full, "size=64k"):
        pytest.skip("needs root and tmpfs mounts to make a small or read-only file system")
    try:
        mounted_ro = _mount_tmpfs(ro, "ro,size=64k")
        cases = [(["fit", str(ws / "photo.png"), "--landmarks", str(ws / "photo.pts"), "--out", str(full / "fit")],
                  ["--out", "MB free"]),
                 (["sample", "-n", "5", "--out", str(full / "faces")], ["--out", "MB free"])]
        if mounted_ro:
            cases.append((["sample", "-n", "1", "--out", str(ro / "faces")], ["--out", "read-only"]))
        t = time.perf_counter()
        res = _batch([c[0] for c in cases])
        for (argv, culprits), r in zip(cases, res):
            _assert_one_line_error(r, culprits)
        assert time.perf_counter() - t < 60  # found before the fit, not after it
        assert list(full.iterdir()) == []
    finally:
        for p in (full, ro):
            subprocess.run(["umount", str(p)], capture_output=True)


def test_unexpected_error_is_one_line_with_debug_hint(ws):
    """A fault inside the library (injected: the face sampler divides by zero) is one line with
    a --debug hint, exit 1, nothing written; --debug shows the traceback."""
    fault = ("import mitsuface.model.synthesis as s\n"
             "def broken(*a, **k):\n    return 1 / 0\n"
             "s.random_face = broken\n")
    out = ws / "faulty_out"
    r1, r2 = _batch([["sample", "-n", "1", "--out", str(out)], ["sample", "-n", "1", "--out", str(out), "--debug"]],
                    prelude=fault)
    assert r1["rc"] == 1 and "Traceback" not in r1["stderr"], r1["stderr"]
    lines = [ln for ln in r1["stderr"].strip().splitlines() if ln.strip()]
    assert lines == ["mitsuface: error: unexpected ZeroDivisionError: division by zero "
                     "(rerun with --debug for the traceback)"], r1["stderr"]
    assert r2["rc"] == 1 and "Traceback" in r2["stderr"] and "ZeroDivisionError" in r2["stderr"]
    assert not any(out.glob("*.ply"))


def test_scene_mitsuba_cannot_load_is_named(ws):
    bad = ws / "broken_scene.xml"
    bad.write_text("<scene version='3.0.0'><shape type='ply' id='face'><string name='filename' value='$face'/>"
                   "<bsdf type='no_such_bsdf'/></shape></scene>")
    F = ws / "earlier_faces" / "face_000.json"
    try:
        (r,) = _batch([["render", str(F), "--scene", str(bad), "--out", str(ws / "r.png"), "--spp", "1"]])
    finally:
        bad.unlink()
    _assert_one_line_error(r, "broken_scene.xml")
    assert not (ws / "r.png").exists()


# ------------------------------------------------------------------ EXIF, result sets
def test_exif_orientation_applied_and_recorded(ws, earlier_fit):
    from mitsuface.io.image import exif_orientation, read_image
    from mitsuface.io.landmarks import read_pts

    assert exif_orientation(ws / "phone.png") == 6 and exif_orientation(PHOTO) == 1
    np.testing.assert_array_equal(read_image(ws / "phone.png"), read_image(PHOTO))  # upright, as displayed
    summary = json.loads((earlier_fit / "summary.json").read_text())
    assert summary["images"][0]["exif_orientation"] == 6
    # fitted upright against the upright landmarks (sideways it would be off by ~100 px)
    err = np.linalg.norm(read_pts(earlier_fit / "landmarks.pts") - read_pts(PTS), axis=1).mean()
    assert err < 25.0


@pytest.mark.slow
def test_rerun_replaces_the_result_as_a_set(ws, earlier_fit, tmp_path):
    out = tmp_path / "fit"
    shutil.copytree(earlier_fit, out)
    # an earlier *two*-photo fit left the second photo's files
    for name in ("params_1.json", "landmarks_1.pts", "fit_1.png", "fit_1.exr", "render_1.png", "residual_1.png",
                 "novel_views_1.png", "report_1.png"):
        (out / name).write_bytes(b"stale result of an earlier two-photo fit")
    r = _cli("fit", ws / "photo.png", "--landmarks", ws / "photo.pts", "--schedule", ws / "tiny.toml",
             "--renderer", "phong", "--spp", 1, "--seed", 3, "--quiet", "--out", out)
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in out.iterdir())
    assert not [n for n in names if "_1" in n], names
    assert "summary.json" in names and "params.json" in names
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit"]  # no temporary or old folder beside it
    summary = json.loads((out / "summary.json").read_text())
    assert summary["images"][0]["image"].endswith("photo.png") and summary["seed"] == 3
    # the set is the new fit's (another seed gives other parameters), none carried over
    old = _snapshot(earlier_fit)
    assert all(_snapshot(out)[k] != old[k] for k in ("params.json", "summary.json"))
    assert set(names) == set(old), "the new set should hold exactly the files a one-photo fit writes"


# ------------------------------------------------------------------ signals
def _start_fit(ws, out, schedule, env=None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-u", "-m", "mitsuface.cli", "fit", str(ws / "photo.png"), "--landmarks",
                             str(ws / "photo.pts"), "--schedule", str(schedule), "--renderer", "phong",
                             "--spp", "1", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, **(env or {})})


class _Stderr:
    """Reads a child's stderr in a thread; waits for a marker; gives all the text at the end."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.buf = ""
        self.changed = threading.Condition()
        self.thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self.thread.start()

    def _read(self, proc) -> None:
        while True:
            chunk = proc.stderr.read1(4096) if hasattr(proc.stderr, "read1") else proc.stderr.read(1)
            with self.changed:
                if chunk:
                    self.buf += chunk.decode("utf-8", "replace")
                self.changed.notify_all()
            if not chunk:
                return

    def wait_for(self, marker: str, timeout: float = 300.0) -> None:
        with self.changed:
            ok = self.changed.wait_for(lambda: marker in self.buf or not self.thread.is_alive(), timeout)
        assert ok and marker in self.buf, f"{marker!r} did not appear within {timeout} s:\n{self.buf[-2000:]}"

    def text(self) -> str:
        self.thread.join(30)
        return self.buf


@pytest.mark.parametrize("when", ["fitting", "writing"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.slow
def test_interrupted_fit_keeps_the_earlier_result(ws, earlier_fit, tmp_path, sig, when):
    out = tmp_path / "fit"
    shutil.copytree(earlier_fit, out)
    before = _snapshot(out)
    if when == "fitting":
        (tmp_path / "long.toml").write_text(LONG_SCHEDULE)
        proc = _start_fit(ws, out, tmp_path / "long.toml")
        err = _Stderr(proc)
        err.wait_for("coarse: started")  # the first stage's progress line (stderr is no terminal): it is fitting
        time.sleep(1.0)
    else:
        proc = _start_fit(ws, out, ws / "tiny.toml", env={"MITSUFACE_TEST_PAUSE_BEFORE_SWAP": "120"})
        err = _Stderr(proc)
        err.wait_for(f"test hook: pausing before replacing {out}\n")  # every new file is written, not yet swapped
    proc.send_signal(sig)
    try:
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    err = err.text()
    assert proc.returncode == 128 + sig, (proc.returncode, err)
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith(f"mitsuface: stopped by {sig.name}"), err[-500:]
    assert _snapshot(out) == before  # the earlier result, byte for byte
    leftovers = sorted(p.name for p in tmp_path.iterdir() if p.name not in ("fit", "long.toml"))
    assert leftovers == [], f"temporary files left: {leftovers}"


# ------------------------------------------------------------------ reproducibility
@pytest.mark.slow
def test_deterministic_fits_are_bitwise_identical(ws, tmp_path):
    outs = []
    for i in range(2):
        out = tmp_path / f"det{i}"
        r = _cli("fit", ws / "photo.png", "--landmarks", ws / "photo.pts", "--schedule", ws / "tiny.toml",
                 "--renderer", "pbr", "--spp", 1, "--seed", 2 ** 31 - 1, "--deterministic", "--quiet", "--out", out)
        assert r.returncode == 0, r.stderr
        outs.append(out)
    a, b = ((o / "params.json").read_bytes() for o in outs)
    assert a == b
    assert (outs[0] / "landmarks.pts").read_bytes() == (outs[1] / "landmarks.pts").read_bytes()
    assert json.loads((outs[0] / "summary.json").read_text())["deterministic"] is True


@pytest.mark.slow
def test_texture_keeps_the_recorded_settings_and_redraws_the_report(ws, earlier_fit, tmp_path):
    """``texture`` starts from the settings texture.json records (issue 29: a 2048 --symmetric
    texture stayed neither after --refine), and the report and novel views show the new texture."""
    out = tmp_path / "fit"
    shutil.copytree(earlier_fit, out)
    r = _cli("texture", out, "--texture-size", 64, "--symmetric", "--ambient-spp", 2)
    assert r.returncode == 0, r.stderr
    before = {n: (out / n).read_bytes() for n in ("report.png", "novel_views.png")}
    r = _cli("texture", out, "--ambient-spp", 4)  # no size, no --symmetric: as recorded
    assert r.returncode == 0, r.stderr
    meta = json.loads((out / "texture.json").read_text())
    assert meta["resolution"] == 64 and meta["settings"]["symmetric_fill"] and meta["settings"]["ambient_spp"] == 4
    r = _cli("texture", out, "--no-symmetric", "--ambient-spp", 4)
    assert r.returncode == 0 and not json.loads((out / "texture.json").read_text())["settings"]["symmetric_fill"]
    for n, b in before.items():
        assert (out / n).read_bytes() != b, f"{n} still shows the old texture"
    from mitsuface.io.image import read_image

    rep, old = read_image(out / "report.png"), read_image(earlier_fit / "report.png")
    assert rep.shape == old.shape
    np.testing.assert_array_equal(rep[:256, :256], old[:256, :256])  # the photo tile stays
    np.testing.assert_array_equal(rep[256:, 768:], old[256:, 768:])  # and the energy curves


@pytest.mark.slow
def test_relight_from_another_folder_finds_the_photo(ws, earlier_fit, tmp_path):
    """The fit ran in ws with a relative photo path; relit from elsewhere, the composite is made."""
    r = subprocess.run([sys.executable, "-m", "mitsuface.cli", "relight", str(earlier_fit), "--spp", "2",
                        "--out", "relit"], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "relit" / "composite.png").is_file()
