"""The scene files in scenes/ and mitsuface.render.scene_file: the face is placed through
the ``$face`` hook, is visible, turns on the turntable; bad files give clear errors."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mitsuface.io.errors import InputFileError
from mitsuface.params import RenderParameters

SCENES = Path(__file__).resolve().parents[1] / "scenes"
SCENE_NAMES = ("studio", "envmap", "objects")
W, H, SPP = 64, 48, 4


@pytest.fixture(scope="module")
def away_mesh(tiny_model, tmp_path_factory):
    """The tiny model's mean face moved 100 m to the side (out of every scene's view)."""
    from mitsuface.io.mesh import save_mesh

    c = tiny_model.mean_coefficients()
    V = tiny_model.vertices(c) + np.array([1.0e5, 0.0, 0.0])
    return save_mesh(tmp_path_factory.mktemp("away") / "away.ply", V, tiny_model.triangles,
                     colors=tiny_model.colors(c))


def _render(model, face, name, **kw):
    from mitsuface.render.scene_file import render_in_scene

    kw = {"spp": SPP, "width": W, "height": H, "eyes": False, **kw}
    return render_in_scene(model, face, SCENES / f"{name}.xml", **kw)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_face_is_visible_in_scene(variant, tiny_model, away_mesh, name):
    (img,) = _render(tiny_model, RenderParameters(), name)
    (empty,) = _render(None, away_mesh, name)
    assert img.shape == (H, W, 3) and img.dtype == np.float32
    assert np.all(np.isfinite(img))
    assert img.mean() > 0.02, "the scene should be lit"
    # the face sits in the middle of every scene: the centre changes when it is there
    centre = (slice(H // 3, 2 * H // 3), slice(W // 3, 2 * W // 3))
    d_centre = np.abs(img[centre] - empty[centre]).mean()
    d_border = np.abs(img[:, :4] - empty[:, :4]).mean()
    assert d_centre > 0.05, f"{name}: the face changes the centre by only {d_centre:.4f}"
    assert d_centre > 3 * d_border


def test_turntable_turns_the_face(variant, tiny_model):
    views = _render(tiny_model, RenderParameters(), "studio", turntable=4, spp=8)
    assert len(views) == 4
    (single,) = _render(tiny_model, RenderParameters(), "studio", spp=8)
    noise = np.abs(views[0] - single).mean()  # the same view, the same seed
    assert noise < 1e-4
    # a quarter turn shows the flat tiny face edge-on: very different from the front view
    assert np.abs(views[1] - views[0]).mean() > 0.01
    # a half turn and the quarter turns differ from each other too
    assert np.abs(views[2] - views[1]).mean() > 0.01


def test_hook_ply_carries_linear_colours(variant, tmp_path):
    import mitsuba as mi

    from mitsuface.render.scene_file import write_face_ply

    V = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], np.float32)
    C = np.array([[0.02, 0.5, 0.9], [0.3, 0.3, 0.3], [1.0, 0.0, 0.001]], np.float32)
    p = write_face_ply(tmp_path / "f.ply", V, [[0, 1, 2]], C)
    shape = mi.load_dict({"type": "ply", "filename": str(p)})
    params = mi.traverse(shape)
    np.testing.assert_allclose(np.asarray(params["vertex_color"].numpy()).reshape(-1, 3), C, atol=1e-6)
    np.testing.assert_allclose(np.asarray(params["vertex_positions"].numpy()).reshape(-1, 3), V, atol=1e-7)


def test_eyeballs_follow_the_landmarks(variant):
    from mitsuface.data import default_model_path, load_default_model
    from mitsuface.io.mesh import orient_outward
    from mitsuface.render.scene_file import add_eyeballs, eyeball_mesh

    v, t, c = eyeball_mesh([0.0, 0.0, 0.0], 12.0)
    _, flipped = orient_outward(v, t)
    assert not flipped, "eyeball triangles must face outwards"
    front = v[np.argmax(v[:, 2])]
    assert np.allclose(front, [0, 0, 12]) and c[np.argmax(v[:, 2])].max() < 0.05  # the pupil looks along +z
    if not default_model_path().is_file():
        pytest.skip("default model not built")
    m = load_default_model()
    co = m.mean_coefficients()
    V, T, C = add_eyeballs(m, m.vertices(co), m.triangles, m.colors(co))
    assert V.shape[0] > m.n_vertices and T.max() < V.shape[0] and C.shape == V.shape
    eyes = V[m.n_vertices:]
    L = m.vertices(co)[m.ibug68]
    for first, half in ((36, eyes[: len(eyes) // 2]), (42, eyes[len(eyes) // 2:])):
        centre = L[first:first + 6].mean(axis=0)
        assert np.linalg.norm(half.mean(axis=0)[:2] - centre[:2]) < 1.0  # behind the eye opening
        assert half[:, 2].max() < centre[2]  # and behind the lids


# --------------------------------------------------------------- errors
def test_missing_scene_file(variant, tiny_model, tmp_path):
    with pytest.raises(InputFileError, match="no such file") as e:
        _render(tiny_model, RenderParameters(), "does-not-exist")
    assert "does-not-exist.xml" in str(e.value)


def test_invalid_xml_names_the_file(variant, tiny_model, tmp_path):
    from mitsuface.render.scene_file import render_in_scene

    bad = tmp_path / "broken.xml"
    bad.write_text('<scene version="3.0.0"><shape type="ply" id="face">'
                   '<string name="filename" value="$face"/></scene>')
    with pytest.raises(InputFileError, match="valid Mitsuba 3 scene") as e:
        render_in_scene(tiny_model, RenderParameters(), bad, spp=1)
    assert "broken.xml" in str(e.value) and "mismatch" in str(e.value)


def test_scene_without_hook(variant, tiny_model, tmp_path):
    from mitsuface.render.scene_file import render_in_scene

    no_param = tmp_path / "nohook.xml"
    no_param.write_text('<scene version="3.0.0"><shape type="sphere"/></scene>')
    with pytest.raises(InputFileError, match=r"\$face") as e:
        render_in_scene(tiny_model, RenderParameters(), no_param, spp=1)
    assert "nohook.xml" in str(e.value)
    wrong_id = tmp_path / "wrongid.xml"
    wrong_id.write_text('<scene version="3.0.0"><shape type="ply" id="head">'
                        '<string name="filename" value="$face"/></shape></scene>')
    with pytest.raises(InputFileError, match='id="face"') as e:
        render_in_scene(tiny_model, RenderParameters(), wrong_id, spp=1)
    assert "head" in str(e.value)


def test_bad_face_mesh_file(variant, tmp_path):
    from mitsuface.render.scene_file import render_in_scene

    with pytest.raises(InputFileError):
        render_in_scene(None, tmp_path / "missing.ply", SCENES / "studio.xml", spp=1)


def test_shipped_envmap_is_small_and_hdr():
    from mitsuface.io.image import read_exr

    p = SCENES / "sky_envmap.exr"
    assert p.stat().st_size < 300_000
    rgb = read_exr(p)["rgb"]
    assert rgb.shape == (128, 256, 3)
    assert rgb.max() > 100.0 and np.percentile(rgb, 50) < 2.0  # a sun over a sky
