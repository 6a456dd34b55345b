"""Other morphable model formats: BFM 2009 (.mat), BFM 2017/2019 (.h5), eos (.bin), dispatch."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import run_cli, shared_file

from mitsuface.io import InputFileError, save_model
from mitsuface.io.bfm import BFM2009_SEGMENTS, load_bfm2009, load_bfm_h5
from mitsuface.io.eos import load_eos
from mitsuface.io.formats import load_any_model, sniff_model_kind
from mitsuface.io.image import srgb_decode, srgb_encode
from mitsuface.model import IBUG68_NAMES, Blendshapes
from mitsuface.model.albedo import DEFAULT_SKIN_ALBEDO

sio = pytest.importorskip("scipy.io")
h5py = pytest.importorskip("h5py")


# ---------------------------------------------------------------- fixtures writing real layouts
def _bfm_colour(tiny_model, scale):
    """The tiny colour model re-expressed as an sRGB-encoded PCA (small deviations)."""
    enc_mean = srgb_encode(tiny_model.color.mean).astype(np.float64) * scale
    basis = tiny_model.color.basis.astype(np.float64)
    std = tiny_model.color.std.astype(np.float64) * 0.5 * scale
    return enc_mean, basis, std


def _expected_linear_cov(enc_mean, basis, std, scale):
    x = enc_mean / scale
    h = 1e-4
    J = (srgb_decode(x + h).astype(np.float64) - srgb_decode(x - h).astype(np.float64)) / (2 * h) / scale
    M = J[:, None] * basis * std[None, :]
    return M @ M.T


def write_bfm2009(path, tiny_model, *, v73=False):
    """Write the tiny model in the layout of 01_MorphableModel.mat (micrometres, 0..255, 1-based,
    clockwise triangles, segbin (n, 4))."""
    m = tiny_model
    enc_mean, tbasis, tstd = _bfm_colour(m, 255.0)
    seg = np.zeros((m.n_vertices, 4), np.float64)
    seg[np.arange(m.n_vertices), np.argmax(m.segments.weights, axis=0)] = 1.0
    data = {
        "shapeMU": (m.shape.mean.astype(np.float64) * 1000.0)[:, None],
        "shapePC": m.shape.basis.astype(np.float64),
        "shapeEV": (m.shape.std.astype(np.float64) * 1000.0)[:, None],
        "texMU": enc_mean[:, None],
        "texPC": tbasis,
        "texEV": tstd[:, None],
        "tl": (m.triangles[:, [0, 2, 1]] + 1).astype(np.float64),
        "segbin": seg,
    }
    if not v73:
        sio.savemat(str(path), data)
        return path
    with h5py.File(path, "w", userblock_size=512) as f:
        for k, v in data.items():
            f[k] = np.ascontiguousarray(v.T)  # MATLAB is column-major: HDF5 sees the transpose
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: test HDF5 schema 1.00 ."
    header = header.ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02" + b"IM"
    with open(path, "r+b") as f:
        f.write(header)
    return path


def write_bfm2017(path, tiny_model, *, with_expression=True, with_landmarks=True):
    m = tiny_model
    enc_mean, cbasis, cstd = _bfm_colour(m, 1.0)
    rng = np.random.default_rng(3)
    with h5py.File(path, "w") as f:
        g = f.create_group("shape/model")
        g["mean"] = m.shape.mean.astype(np.float32)
        g["pcaBasis"] = m.shape.basis.astype(np.float32)
        g["pcaVariance"] = (m.shape.std.astype(np.float32) ** 2)
        g["noiseVariance"] = np.float32(0.01)
        r = f.create_group("shape/representer")
        r["points"] = m.shape.mean.reshape(-1, 3).T.astype(np.float32)
        r["cells"] = m.triangles.T.astype(np.uint32)
        c = f.create_group("color/model")
        c["mean"] = enc_mean.astype(np.float32)
        c["pcaBasis"] = cbasis.astype(np.float32)
        c["pcaVariance"] = (cstd ** 2).astype(np.float32)
        f.create_group("color/representer")["points"] = m.shape.mean.reshape(-1, 3).T.astype(np.float32)
        if with_expression:
            e = f.create_group("expression/model")
            q, _ = np.linalg.qr(rng.standard_normal((m.shape.dim, 3)))
            e["mean"] = (0.1 * rng.standard_normal(m.shape.dim)).astype(np.float32)
            e["pcaBasis"] = q.astype(np.float32)
            e["pcaVariance"] = np.array([9.0, 4.0, 1.0], np.float32)
        if with_landmarks:
            V = m.shape.mean.reshape(-1, 3)
            items = [{"id": "center.nose.tip", "coordinates": (V[80] + 0.3).tolist()},
                     {"id": "left.eye.corner_outer", "coordinates": V[12].tolist()}]
            f.create_group("metadata/landmarks")["json"] = json.dumps(items)
    return path


# ---------------------------------------------------------------- BFM 2009
@pytest.mark.parametrize("v73", [False, True], ids=["matlab-v5", "matlab-v7.3"])
def test_bfm2009_round_trip(tmp_path, tiny_model, v73):
    p = write_bfm2009(tmp_path / "01_MorphableModel.mat", tiny_model, v73=v73)
    m = load_bfm2009(p)
    t = tiny_model
    np.testing.assert_allclose(m.shape.mean, t.shape.mean, atol=1e-4)  # micrometres -> mm
    np.testing.assert_allclose(m.shape.basis, t.shape.basis, atol=1e-6)
    np.testing.assert_allclose(m.shape.std, t.shape.std, rtol=1e-6)
    # clockwise tl (1-based) comes back 0-based and counter-clockwise from outside
    np.testing.assert_array_equal(m.triangles, t.triangles)
    assert "reversed" in m.metadata["notes"]
    # colour: mean decoded exactly, covariance = first-order linearisation at the mean
    np.testing.assert_allclose(m.color.mean, t.color.mean, atol=2e-6)
    enc_mean, basis, std = _bfm_colour(t, 255.0)
    cov = m.color.scaled_basis.astype(np.float64) @ m.color.scaled_basis.T.astype(np.float64)
    np.testing.assert_allclose(cov, _expected_linear_cov(enc_mean, basis, std, 255.0), atol=1e-7)
    gram = m.color.basis.T.astype(np.float64) @ m.color.basis
    np.testing.assert_allclose(gram, np.eye(m.color.n_components), atol=1e-5)
    # a small colour deviation agrees with decoding the sRGB instance
    c = np.array([0.3, -0.2, 0.1, 0.05])
    enc_inst = (enc_mean + basis @ (std * c)) / 255.0
    lin_dev_file = srgb_decode(enc_inst) - srgb_decode(enc_mean / 255.0)
    coeff = m.color.project(srgb_decode(enc_inst))
    np.testing.assert_allclose(m.color.deviation(coeff), lin_dev_file, atol=2e-4)
    # segments from segbin, smoothed, summing to one; metadata
    assert m.segments.names == BFM2009_SEGMENTS
    np.testing.assert_allclose(m.segments.weights.sum(axis=0), 1.0, atol=1e-5)
    hard = np.argmax(t.segments.weights, axis=0)
    assert np.mean(np.argmax(m.segments.weights, axis=0) == hard) > 0.8
    assert "not redistributable" in m.metadata["licence"]
    assert m.metadata["units"] == "mm"
    assert m.landmark_names == ()


def test_bfm2009_missing_variables(tmp_path):
    p = tmp_path / "model.mat"
    sio.savemat(str(p), {"shapeMU": np.zeros((9, 1))})
    with pytest.raises(InputFileError, match="missing"):
        load_bfm2009(p)
    with pytest.raises(InputFileError, match="no such file"):
        load_bfm2009(tmp_path / "absent.mat")


# ---------------------------------------------------------------- BFM 2017/2019
def test_bfm2017_round_trip(tmp_path, tiny_model):
    p = write_bfm2017(tmp_path / "model2017-1_face12_nomouth.h5", tiny_model)
    m = load_bfm_h5(p)
    t = tiny_model
    with h5py.File(p, "r") as f:
        e_mean = f["expression/model/mean"][()]
        e_basis = f["expression/model/pcaBasis"][()]
    np.testing.assert_allclose(m.shape.mean, t.shape.mean + e_mean, atol=1e-4)
    np.testing.assert_allclose(m.shape.basis, t.shape.basis, atol=1e-6)
    np.testing.assert_allclose(m.shape.std, t.shape.std, rtol=1e-5)
    np.testing.assert_array_equal(m.triangles, t.triangles)
    assert np.all(m.expressions.mean == 0)
    np.testing.assert_allclose(m.expressions.std, [3.0, 2.0, 1.0], rtol=1e-6)
    np.testing.assert_allclose(m.expressions.basis, e_basis, atol=1e-6)
    np.testing.assert_allclose(m.color.mean, t.color.mean, atol=2e-6)
    enc_mean, basis, std = _bfm_colour(t, 1.0)
    cov = m.color.scaled_basis.astype(np.float64) @ m.color.scaled_basis.T.astype(np.float64)
    np.testing.assert_allclose(cov, _expected_linear_cov(enc_mean, basis, std, 1.0), atol=1e-7)
    assert m.landmark_names == ("center.nose.tip", "left.eye.corner_outer")
    np.testing.assert_array_equal(m.landmark_vertices, [80, 12])
    assert "not redistributable" in m.metadata["licence"]
    assert "2017" in m.metadata["provenance"]


def test_bfm_h5_without_expression(tmp_path, tiny_model):
    p = write_bfm2017(tmp_path / "model2019_face12.h5", tiny_model, with_expression=False,
                      with_landmarks=False)
    m = load_bfm_h5(p)
    assert m.expressions is None and m.landmark_names == ()
    np.testing.assert_allclose(m.shape.mean, tiny_model.shape.mean, atol=1e-5)


def test_bfm_h5_wrong_content(tmp_path):
    p = tmp_path / "other.h5"
    with h5py.File(p, "w") as f:
        f["data"] = np.zeros(3)
    with pytest.raises(InputFileError, match="shape/model"):
        load_bfm_h5(p)
    with pytest.raises(InputFileError, match="shape/model"):
        load_any_model(p)


# ---------------------------------------------------------------- eos / SFM (real files)
def test_eos_sfm_real_files():
    model_path = shared_file("sfm/sfm_shape_3448.bin")
    m = load_eos(model_path, shared_file("sfm/expression_blendshapes_3448.bin"),
                 shared_file("sfm/ibug_to_sfm.txt"))
    assert m.n_vertices == 3448 and m.shape.n_components == 63
    assert m.triangles.shape == (6736, 3)
    # eigenvalues in the file are variances: std = sqrt(first eigenvalue 56502.367)
    np.testing.assert_allclose(m.shape.std[0], np.sqrt(56502.367), rtol=1e-5)
    assert np.all(np.diff(m.shape.std) <= 0)
    gram = m.shape.basis.T.astype(np.float64) @ m.shape.basis
    np.testing.assert_allclose(gram, np.eye(63), atol=1e-4)
    V = m.shape.mean.reshape(-1, 3)
    width = V[:, 0].max() - V[:, 0].min()
    assert 120 < width < 200  # millimetres
    # no colour model: zero components, constant plausible albedo, said in metadata
    assert m.color.n_components == 0
    np.testing.assert_allclose(m.color.mean.reshape(-1, 3), np.tile(DEFAULT_SKIN_ALBEDO, (3448, 1)), atol=1e-7)
    assert "none" in m.metadata["color_model"]
    # blendshapes with the file's names
    assert isinstance(m.expressions, Blendshapes)
    assert m.expressions.names == ("anger", "disgust", "fear", "happiness", "sadness", "surprise")
    # iBUG mapping: 1-based iBUG 9 -> vertex 33 becomes ibug08; 31 (nose tip) -> 114
    lm = dict(zip(m.landmark_names, m.landmark_vertices.tolist()))
    assert lm["ibug08"] == 33 and lm["ibug30"] == 114 and lm["ibug67"] == 404
    assert "ibug00" not in lm and "ibug60" not in lm and not m.has_ibug68
    assert set(m.landmark_names) <= set(IBUG68_NAMES) and len(lm) == 50
    # subject's right eye corner (ibug36) has negative x: x points to the subject's left
    assert V[lm["ibug36"], 0] < 0 < V[lm["ibug45"], 0]
    # normals face +z (the front) after orientation
    a, b, c = (V[m.triangles[:, i]] for i in range(3))
    assert np.cross(b - a, c - a).sum(axis=0)[2] > 0
    assert m.texcoords.shape == (3448, 2) and m.texcoords.min() >= 0 and m.texcoords.max() <= 1
    assert "non-commercial" in m.metadata["licence"]
    # dispatch by content
    assert load_any_model(model_path).n_vertices == 3448


def test_eos_truncated_and_wrong_files(tmp_path):
    src = shared_file("sfm/sfm_shape_3448.bin")
    data = src.read_bytes()
    cut = tmp_path / "cut.bin"
    cut.write_bytes(data[:100_000])
    with pytest.raises(InputFileError, match="truncated"):
        load_eos(cut)
    longer = tmp_path / "longer.bin"
    longer.write_bytes(data + b"\0" * 16)
    with pytest.raises(InputFileError, match="trailing data"):
        load_eos(longer)
    fake = tmp_path / "image.bin"
    fake.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(InputFileError, match="not an eos model"):
        load_eos(fake)
    with pytest.raises(InputFileError, match="PNG"):
        load_any_model(fake)
    blend = shared_file("sfm/expression_blendshapes_3448.bin")
    cut_blend = tmp_path / "blend.bin"
    cut_blend.write_bytes(blend.read_bytes()[:5000])
    with pytest.raises(InputFileError, match="truncated"):
        load_eos(src, blendshapes=cut_blend)
    bad_map = tmp_path / "map.txt"
    bad_map.write_text("[landmark_mappings]\n9 = 99999\n")
    with pytest.raises(InputFileError, match="vertex ids"):
        load_eos(src, landmark_mapping=bad_map)
    shutil.copy(src, tmp_path / "copy.bin")
    assert load_eos(tmp_path / "copy.bin").expressions is None


# ---------------------------------------------------------------- dispatch
def test_load_any_model_dispatch(tmp_path, tiny_model):
    npz = save_model(tiny_model, tmp_path / "tiny.npz")
    assert sniff_model_kind(npz) == "mitsuface"
    assert load_any_model(npz).id == tiny_model.id
    mat = write_bfm2009(tmp_path / "bfm.mat", tiny_model)
    assert sniff_model_kind(mat) == "bfm2009"
    assert load_any_model(mat).metadata["name"] == "bfm2009"
    mat73 = write_bfm2009(tmp_path / "bfm73.mat", tiny_model, v73=True)
    assert sniff_model_kind(mat73) == "bfm2009"
    h5 = write_bfm2017(tmp_path / "bfm.h5", tiny_model)
    assert sniff_model_kind(h5) == "bfm-h5"
    assert load_any_model(h5).expressions.n_components == 3


def test_load_any_model_wrong_kinds(tmp_path):
    from PIL import Image

    png = tmp_path / "model.npz"
    Image.new("RGB", (40, 40)).save(png, format="PNG")
    with pytest.raises(InputFileError, match="PNG image") as e:
        load_any_model(png)
    assert e.value.path == png
    with pytest.raises(InputFileError, match="no such file"):
        load_any_model(tmp_path / "absent.npz")
    odd = tmp_path / "model.xyz"
    odd.write_bytes(b"hello world")
    with pytest.raises(InputFileError, match="unknown file type"):
        load_any_model(odd)
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    with pytest.raises(InputFileError, match="empty"):
        load_any_model(empty)
    text_mat = tmp_path / "notes.mat"
    text_mat.write_text("not a matlab file at all")
    with pytest.raises(InputFileError):
        load_any_model(text_mat)
    zip_npz = tmp_path / "other.npz"
    np.savez(zip_npz, a=np.zeros(3))
    with pytest.raises(InputFileError, match="format"):
        load_any_model(zip_npz)


def test_convert_an_eos_model_with_its_landmarks_and_blendshapes(tmp_path):
    """Issue 29: convert-model gave an eos model no landmarks and no way to attach them; the
    blendshapes file given as the model said only "found version 6"."""
    from conftest import run_cli

    model = shared_file("sfm/sfm_shape_3448.bin")
    mapping, blend = shared_file("sfm/ibug_to_sfm.txt"), shared_file("sfm/expression_blendshapes_3448.bin")
    out = tmp_path / "sfm.npz"
    r = run_cli("convert-model", model, out, "--landmarks", mapping, "--blendshapes", blend)
    from mitsuface.io import load_model

    m = load_model(out)
    assert len(m.landmark_names) > 40 and m.n_expressions == 6
    assert "of the 68 iBUG landmarks" in r.stderr  # the SFM mapping names 50: said, not silent
    r = run_cli("convert-model", blend, tmp_path / "x.npz", check=False)
    assert r.returncode == 2 and "--blendshapes" in r.stderr and not (tmp_path / "x.npz").exists()


def test_convert_model_accepts_default_for_the_shipped_model(tmp_path):
    """``convert-model default OUT.npz`` writes the shipped model (as ``--model default`` reads it)."""
    from mitsuface.data import load_default_model
    from mitsuface.io import load_model

    out = tmp_path / "default_copy.npz"
    run_cli("convert-model", "default", out)
    m, ref = load_model(out), load_default_model()
    assert m.id == ref.id and m.shape.n_components == ref.shape.n_components
