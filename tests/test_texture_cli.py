"""Real CLI runs of ``texture``, ``relight`` and ``edit FITDIR`` on a small fit folder made
from a render with known parameters (no fit: fast), and their bad-input errors."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import run_cli

from mitsuface.model.morphable import FaceCoefficients
from mitsuface.params import Camera, Illumination, Pose, RenderParameters

run = run_cli


@pytest.fixture(scope="module")
def fit_dir(tmp_path_factory, variant):
    """params.json, summary.json, landmarks.pts and the photo (a 96^2 render) of a face."""
    from mitsuface.data import load_default_model
    from mitsuface.io.image import write_png
    from mitsuface.io.landmarks import write_pts
    from mitsuface.params import project_landmarks
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    m = load_default_model()
    rng = np.random.default_rng(1)
    c = FaceCoefficients(rng.normal(size=m.shape.n_components).astype(np.float32) * 0.5,
                         rng.normal(size=m.color.n_components).astype(np.float32), np.zeros(m.n_expressions, np.float32))
    p = RenderParameters(c, Pose(0.2, 0.0, 0.0, (0.0, 0.0, -900.0)), Camera(96, 96, 260.0),
                         Illumination((0.4, 0.4, 0.4), (2.0, 2.0, 2.0), 0.4, 0.3), model_id=m.id)
    d = tmp_path_factory.mktemp("fit")
    img, alpha = FaceRenderer(m, p.camera, RenderSettings(spp=32)).render_numpy(p)
    photo = d.parent / "photo.png"
    write_png(photo, img * alpha[..., None] + 0.2 * (1 - alpha[..., None]))
    p.save(d / "params.json")
    write_pts(d / "landmarks.pts", project_landmarks(m, p))
    (d / "summary.json").write_text(json.dumps({"renderer": "pbr", "images": [{"image": str(photo)}]}))
    return d


@pytest.mark.slow
def test_texture_relight_edit(fit_dir, tmp_path):
    run("texture", fit_dir, "--texture-size", 128, "--ambient-spp", 8, "--refine", 2)
    for name in ("albedo.exr", "albedo.png", "confidence.png", "lit.png", "face.obj", "face.mtl", "face.png",
                 "face.glb", "scene.xml", "texture.json", "params.json", "extras.exr"):
        assert (fit_dir / name).is_file(), name
    meta = json.loads((fit_dir / "texture.json").read_text())
    assert meta["resolution"] == 128 and meta["confident_fraction"] > 0.05
    assert meta["extras"]["vertices"] > 1000  # eyeballs, mouth cavity and teeth
    ref = meta["refine"]  # --refine 2: recorded, and kept only if it lowered the image error
    assert ref["iterations"] == 2 and len(ref["image_errors"]) == 3
    assert ref["kept"] == (ref["image_errors"][-1] < ref["image_errors"][0])
    out = tmp_path / "relit"
    run("relight", fit_dir, "--out", out, "--light", "60,20", "--light=-40,10,1,0.5,0.3",
        "--pose", "yaw=30,pitch=5", "--turntable", 2, "--spp", 4)
    for name in ("params.json", "relit.png", "relit.exr", "composite.png", "composite_face.png", "pose_000.png",
                 "turntable.png"):
        assert (out / name).is_file(), name
    from mitsuface.io.image import read_image

    photo = read_image(fit_dir.parent / "photo.png")
    comp, face, relit = (read_image(out / n) for n in ("composite.png", "composite_face.png", "relit.png"))
    assert comp.shape == photo.shape  # the photo relit at its own size, not a crop of it
    assert face.shape == relit.shape and face.shape[0] < photo.shape[0] and relit.max() > 0.05
    assert np.abs(comp - photo)[:4].max() < 1e-6  # away from the face the photo is untouched
    assert np.abs(comp - photo).max() > 0.02  # and the face is relit
    single = tmp_path / "relit_one.png"  # --out an image: that image, the composite
    run("relight", fit_dir, "--out", single, "--light", "60,20", "--spp", 4)
    assert single.is_file() and read_image(single).shape == photo.shape
    r = run("relight", fit_dir, "--out", tmp_path / "turn.png", "--turntable", 2, check=False)
    assert r.returncode == 2 and "folder" in r.stderr and not (tmp_path / "turn.png").exists()
    ed = tmp_path / "edit"
    run("edit", fit_dir, "--attribute", "fullness=1.5", "--expression", "jawOpen=0.5", "--out", ed,
        "--spp", 4, "--sheet")
    for name in ("edited.png", "edited_face.png", "edited.json", "edited_mesh.obj", "edited_sheet.png"):
        assert (ed / name).is_file(), name
    assert read_image(ed / "edited.png").shape == photo.shape  # the composite, not the mesh's texture
    assert read_image(ed / "edited_sheet.png").shape[1] == 2 * 320  # the original and the edit asked for
    e = json.loads((ed / "edited.json").read_text())
    assert max(e["coefficients"]["expression"]) == pytest.approx(0.5)


@pytest.mark.slow
def test_bad_fit_dir_is_a_clear_error(tmp_path, fit_dir):
    r = run("relight", tmp_path, "--out", tmp_path / "o", check=False)
    assert r.returncode == 2 and "params.json" in r.stderr and not (tmp_path / "o").exists()
    out = tmp_path / "twice"  # a relight result folder is replaced as a set on a rerun
    run("relight", fit_dir, "--out", out, "--spp", 2)
    run("relight", fit_dir, "--out", out, "--spp", 2)
    assert (out / "relit.png").is_file()
    other = tmp_path / "other"
    other.mkdir()
    d = json.loads((fit_dir / "params.json").read_text())
    d["model_id"] = "not-this-model"
    (other / "params.json").write_text(json.dumps(d))
    r = run("edit", other, "--attribute", "fullness=1", "--out", tmp_path / "o2", check=False)
    assert r.returncode == 2 and "model" in r.stderr and not (tmp_path / "o2").exists()
    bad = tmp_path / "badtex"
    bad.mkdir()
    (bad / "params.json").write_text((fit_dir / "params.json").read_text())
    (bad / "albedo.exr").write_bytes(b"garbage")
    r = run("relight", bad, "--out", tmp_path / "o3", check=False)
    assert r.returncode == 2 and "albedo.exr" in r.stderr and not (tmp_path / "o3").exists()
    # the eyes' and teeth's colours of another model (or a truncated file): a clear error
    import shutil

    from mitsuface.io.image import write_exr

    shutil.copy(fit_dir / "albedo.exr", bad / "albedo.exr")
    write_exr(bad / "extras.exr", np.full((1, 10, 3), 0.5, np.float32))
    r = run("relight", bad, "--out", tmp_path / "o4", check=False)
    assert r.returncode == 2 and "extras.exr" in r.stderr and "10 colours" in r.stderr, r.stderr
    assert not (tmp_path / "o4").exists()


@pytest.mark.slow
def test_edit_json_form_still_works(tmp_path):
    run("sample", "-n", 1, "--out", tmp_path)
    run("edit", tmp_path / "face_000.json", "--attribute", "fullness=2", "--out", tmp_path, "--name", "heavier")
    assert (tmp_path / "heavier.ply").is_file() and (tmp_path / "heavier.json").is_file()
