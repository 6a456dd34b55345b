"""Real command-line runs of the installed ``mitsuface`` entry point, and bad-input errors."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import QUICK_COARSE_STAGE, run_cli
from PIL import Image

from mitsuface.data import data_path, default_model_path

pytestmark = pytest.mark.skipif(not default_model_path().exists(), reason="default model not built")


run = run_cli


def test_info_and_sample(tmp_path):
    r = run("info")
    info = json.loads(r.stdout)
    assert info["has_ibug68"] and info["vertices"] > 1000
    out = tmp_path / "faces"
    run("sample", "-n", 3, "--seed", 0, "--out", out, "--sheet")
    plys = sorted(out.glob("face_*.ply"))
    assert len(plys) == 3 and (out / "sheet.png").stat().st_size > 1000
    from mitsuface.io.mesh import load_mesh

    meshes = [load_mesh(p) for p in plys]
    assert meshes[0].colors is not None
    assert np.abs(meshes[0].vertices - meshes[1].vertices).max() > 1.0  # distinct faces (mm)


@pytest.mark.slow
def test_edit_and_caricature(tmp_path):
    run("sample", "-n", 1, "--seed", 3, "--out", tmp_path)
    face = tmp_path / "face_000.json"
    run("edit", face, "--attribute", "fullness=2", "--attribute", "smile=1", "--out", tmp_path, "--name", "heavy")
    run("caricature", face, "--factor", -1, 2, "--out", tmp_path)
    from mitsuface.io.mesh import load_mesh

    a, b = load_mesh(tmp_path / "face_000.ply"), load_mesh(tmp_path / "heavy.ply")
    assert np.abs(a.vertices - b.vertices).max() > 1.0
    assert (tmp_path / "face_000_caricature_-1.00.ply").exists()  # named after the input
    r = run("edit", face, "--attribute", "wings=1", "--out", tmp_path, check=False)
    assert r.returncode == 2 and "wings" in r.stderr
    before = face.read_bytes()  # an output never replaces an input
    r = run("edit", face, "--attribute", "fullness=1", "--out", tmp_path, "--name", "face_000", check=False)
    assert r.returncode == 2 and "face_000.json" in r.stderr and face.read_bytes() == before


SCHEDULE = QUICK_COARSE_STAGE + """[[stage]]
name = "segments"
iterations = 3
resolution = 64
spp = 1
free = ["shape", "color"]
segmented = true
"""


@pytest.mark.slow
def test_fit_writes_all_outputs(tmp_path):
    sched = tmp_path / "s.toml"
    sched.write_text(SCHEDULE)
    out = tmp_path / "fit"
    run("fit", data_path("astronaut.png"), "--landmarks", data_path("astronaut.pts"), "--schedule", sched,
        "--spp", 2, "--renderer", "phong", "--quiet", "--out", out)
    for name in ("params.json", "landmarks.pts", "fit.png", "fit.exr", "residual.png", "novel_views.png",
                 "report.png", "face.ply", "face.obj", "summary.json", "shape_std.ply"):
        assert (out / name).exists(), name
    import json
    import trimesh

    header = (out / "shape_std.ply").read_bytes().split(b"end_header")[0]
    assert b"property float std_mm" in header
    std = trimesh.load(out / "shape_std.ply", process=False).metadata["_ply_raw"]["vertex"]["data"]["std_mm"]
    summary = json.loads((out / "summary.json").read_text())
    assert np.all(std > 0) and abs(float(np.median(std)) - summary["shape_std_mm"]["median"]) < 1e-3
    from mitsuface.io.image import read_exr
    from mitsuface.io.landmarks import read_pts
    from mitsuface.params import RenderParameters

    p = RenderParameters.load(out / "params.json")
    assert p.coefficients.segmented and p.model_id.startswith("ict-face")
    lm = read_pts(out / "landmarks.pts")
    gt = read_pts(data_path("astronaut.pts"))
    assert np.linalg.norm(lm - gt, axis=1).mean() < 25.0
    exr = read_exr(out / "fit.exr")
    assert "rgb" in exr and any(k.startswith("albedo") or k == "albedo" for k in exr)


def test_bad_input_is_reported_and_outputs_untouched(tmp_path):
    out = tmp_path / "fit"
    out.mkdir()
    (out / "params.json").write_text("good earlier output")
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    r = run("fit", bad, "--landmarks", data_path("astronaut.pts"), "--out", out, check=False)
    assert r.returncode == 2 and "broken.png" in r.stderr
    assert (out / "params.json").read_text() == "good earlier output"
    r = run("info", tmp_path / "missing.npz", check=False)
    assert r.returncode == 2 and "missing.npz" in r.stderr


@pytest.mark.parametrize("kind", ["grey", "rgba", "16bit", "tiny"])
def test_load_photo_rejects_bad_images(tmp_path, kind):
    from mitsuface.fit.photos import load_photo
    from mitsuface.io.errors import InputFileError

    p = tmp_path / f"{kind}.png"
    if kind == "grey":
        Image.fromarray(np.full((64, 64), 128, np.uint8)).save(p)
    elif kind == "rgba":
        Image.fromarray(np.full((64, 64, 4), 128, np.uint8)).save(p)
    elif kind == "16bit":
        Image.fromarray(np.full((64, 64), 30000, np.uint16)).save(p)
    else:
        Image.fromarray(np.full((8, 8, 3), 128, np.uint8)).save(p)
    with pytest.raises(InputFileError, match=p.name):
        load_photo(p, data_path("astronaut.pts"))


def test_grey_photo_allowed_starts_with_zero_contrast(tmp_path):
    from mitsuface.fit.photos import load_photo

    src = np.asarray(Image.open(data_path("astronaut.png")).convert("L"))
    p = tmp_path / "grey.png"
    Image.fromarray(src).save(p)
    ph = load_photo(p, data_path("astronaut.pts"), allow_grey=True)
    assert ph.grey and ph.image.shape == (512, 512, 3)


def test_landmark_file_with_wrong_count(tmp_path):
    from mitsuface.fit.photos import load_photo
    from mitsuface.io.errors import InputFileError

    pts = tmp_path / "few.pts"
    pts.write_text("version: 1\nn_points: 3\n{\n1 2\n3 4\n5 6\n}\n")
    with pytest.raises(InputFileError, match="few.pts"):
        load_photo(data_path("astronaut.png"), pts)


@pytest.mark.slow
def test_no_limits_lifts_a_limit_and_debug_goes_anywhere(tmp_path):
    run("sample", "-n", 1, "--seed", 2, "--out", tmp_path)
    face = tmp_path / "face_000.json"
    r = run("caricature", face, "--factor", 25, "--out", tmp_path, check=False)
    assert r.returncode == 2 and "--factor" in r.stderr and "--no-limits" in r.stderr
    assert not (tmp_path / "face_000_caricature_+25.00.ply").exists()
    run("caricature", face, "--factor", 25, "--no-limits", "--out", tmp_path)
    assert (tmp_path / "face_000_caricature_+25.00.ply").exists()
    assert json.loads(run("--debug", "info").stdout)["has_ibug68"]
    assert json.loads(run("info", "--debug").stdout)["has_ibug68"]


@pytest.mark.slow
def test_render_deterministic_is_bitwise_repeatable(tmp_path):
    run("sample", "-n", 1, "--seed", 4, "--out", tmp_path)
    scene = Path(__file__).resolve().parents[1] / "scenes" / "studio.xml"
    outs = []
    for i in range(2):
        out = tmp_path / f"r{i}.exr"
        run("render", tmp_path / "face_000.json", "--scene", scene, "--out", out, "--spp", 2, "--width", 48,
            "--height", 48, "--deterministic")
        outs.append(out)
    from mitsuface.io.image import read_exr

    a, b = (read_exr(o)["rgb"] for o in outs)
    assert a.shape == (48, 48, 3) and a.max() > 0
    np.testing.assert_array_equal(a, b)


def test_every_argument_has_help_and_no_abbreviations():
    """Issue 24/29: --help documents every argument; a prefix of a flag is not taken for it."""
    from mitsuface.cli import _parser

    ap = _parser()
    sub = next(a for a in ap._actions if isinstance(a, __import__("argparse")._SubParsersAction))
    missing = []
    for name, p in sub.choices.items():
        assert not p.allow_abbrev, name
        for a in p._actions:
            if a.help in (None, "") and a.dest != "help":
                missing.append(f"{name} {'/'.join(a.option_strings) or a.dest}")
    assert not missing, f"arguments without help: {missing}"
    r = run("fit", "x.png", "--landmark", "x.pts", "--out", "o", check=False)
    assert r.returncode == 2 and "--landmark" in r.stderr


def test_a_shipped_scene_by_name_from_any_folder(tmp_path):
    run("sample", "-n", 1, "--out", tmp_path)
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "mitsuface.cli", "render", "face_000.json", "--scene", "studio",
                        "--out", "studio.png", "--spp", "2", "--width", "48", "--height", "48"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "studio.png").is_file()
