"""The shipped default model (mitsuface/data/ict_face_model.npz) and what built it:
the mesh, landmarks, segments, expressions, attributes and the synthetic colour model."""
from __future__ import annotations

import numpy as np
import pytest

from mitsuface.data import default_model_path, load_default_model
from mitsuface.model import IBUG68_NAMES, Blendshapes
from mitsuface.model.albedo import WAVELENGTHS_NM, reflectance_to_linear_srgb, skin_albedo, skin_reflectance
from mitsuface.model.measure import FaceMeasures, face_length, fullness
from mitsuface.model.geometry import vertex_normals
from mitsuface.model.synthesis import anti_face, apply_attribute, average_face, caricature, morph, random_face

SRGB_Y = np.array([0.2126, 0.7152, 0.0722])  # linear sRGB -> luminance


@pytest.fixture(scope="module")
def model():
    return load_default_model()


@pytest.fixture(scope="module")
def measures(model):
    return FaceMeasures.for_model(model)


# ------------------------------------------------------------------ the file
def test_file_is_small_and_self_describing(model):
    assert default_model_path().stat().st_size <= 8 * 2**20
    md = model.metadata
    assert md["name"] == "ict-face" and md["units"] == "mm"
    assert "MIT" in md["licence"]
    assert md["provenance"]["script"] == "scripts/build_default_model.py"
    assert md["color_model"]["kind"] == "synthetic"
    assert set(md["attributes"]) == {a.name for a in model.attributes}
    assert (default_model_path().parent / "LICENSE-ICT-FaceKit.txt").is_file()
    # the id is stored in the file: computed at load it would hash the bases as
    # re-orthonormalised by LAPACK, whose last bits differ between numpy builds (numpy
    # 2.4.6 gave another id than the one the shipped fits, maps and references carry)
    assert md["id"] == model.id == "ict-face-1cc90cc70962e776"


def test_contents(model):
    assert model.has_ibug68 and model.landmark_names == IBUG68_NAMES
    assert len(set(model.ibug68.tolist())) == 68
    assert model.segments.names == ("eyes", "nose", "mouth", "rest")
    assert {a.name for a in model.attributes} >= {"fullness", "face_length", "smile", "frown", "mouth_open"}
    assert isinstance(model.expressions, Blendshapes) and model.n_expressions == 53
    assert {"jawOpen", "mouthSmile_L", "browDown_R"} <= set(model.expressions.names)
    assert model.shape.variance_fraction() >= 0.99 and model.shape.n_components <= 60
    assert model.color.variance_fraction() >= 0.99 and 10 <= model.color.n_components <= 20
    assert model.face_texcoords.shape == model.triangles.shape
    assert model.texcoords.min() >= 0 and model.texcoords.max() <= 1


def test_mesh_is_oriented_outwards_and_manifold(model):
    V = model.shape.mean.reshape(-1, 3)
    T = model.triangles
    n = vertex_normals(V, T)
    assert n[model.ibug68[30], 2] > 0.9  # the nose tip faces +z
    # every directed edge once: consistent winding; no edge in more than two triangles
    e = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])
    assert np.unique(e, axis=0).shape[0] == e.shape[0]
    _, counts = np.unique(np.sort(e, axis=1), axis=0, return_counts=True)
    assert counts.max() <= 2
    assert np.unique(T).size == model.n_vertices  # no unreferenced vertices
    # the neck cut: nothing lies more than the snap distance below the plane
    plane = V[model.ibug68[8], 1] - model.metadata["provenance"]["settings"]["neck_cut_below_chin_mm"]
    assert V[:, 1].min() >= plane - model.metadata["provenance"]["settings"]["cut_snap_mm"] - 1e-4


def test_landmarks_are_where_faces_have_them(model):
    lm = model.shape.mean.reshape(-1, 3)[model.ibug68]
    assert lm[30, 2] == lm[:, 2].max()  # the nose tip is the most forward landmark
    assert lm[36, 0] < lm[45, 0]  # subject's right eye corner at -x
    assert lm[27, 1] > lm[33, 1] > lm[51, 1] > lm[57, 1] > lm[8, 1]  # nasion, nose, lips, chin


def test_segments_cover_their_regions(model):
    seg = model.segments
    for name, ids in (("eyes", [36, 39, 42, 45, 19, 24]), ("nose", [30, 31, 35]), ("mouth", [48, 54, 51, 57])):
        assert np.all(seg.weights[seg.index(name), model.ibug68[ids]] > 0.8)  # 51 borders the nose
    assert np.all(seg.weights[seg.index("rest"), model.ibug68[[0, 8, 16]]] > 0.99)
    assert 0.2 < (seg.weights[seg.index("rest")] > 0.99).mean() < 0.9


# ---------------------------------------------------------------- random faces
def test_random_faces_distinct_and_plausible(model):
    rng = np.random.default_rng(42)
    faces = [random_face(model, rng) for _ in range(24)]
    mean_v = model.shape.mean.reshape(-1, 3)
    lum = []
    verts = []
    for c in faces:
        V = model.vertices(c)
        assert np.all(np.isfinite(V))
        ext = V.max(axis=0) - V.min(axis=0)
        assert 140 < ext[0] < 240 and 170 < ext[1] < 290 and 120 < ext[2] < 220, ext
        assert np.sqrt(np.mean(np.sum((V - mean_v) ** 2, axis=1))) < 25.0  # mm RMS from the mean
        col = model.colors(c)
        assert col.min() >= 0 and col.max() <= 1
        lum.append(float((col @ SRGB_Y).mean()))
        verts.append(V)
    lum = np.array(lum)
    # varied skin tones: light and dark faces among 24 draws
    assert lum.max() - lum.min() > 0.15 and lum.max() > 0.3 and lum.min() < 0.2
    d = [np.abs(verts[i] - verts[i + 1]).max() for i in range(len(verts) - 1)]
    assert min(d) > 2.0


def test_random_face_colours_look_like_skin(model):
    """Average face colour of prior samples: red > green > blue (skin), not grey or blue."""
    rng = np.random.default_rng(3)
    ok = 0
    for _ in range(40):
        rgb = model.colors(random_face(model, rng)).mean(axis=0)
        ok += bool(rgb[0] > rgb[1] > rgb[2] > 0)
    assert ok >= 36


def test_random_expressions(model):
    c = random_face(model, np.random.default_rng(5), expression_scale=1.0)
    assert np.any(c.expression > 0) and c.expression.max() <= 1
    moved = np.abs(model.vertices(c) - model.vertices(c.replace(expression=np.zeros_like(c.expression))))
    assert moved.max() > 1.0


# ------------------------------------------------------------------ attributes
def _label_std(model, measures, n=60):
    rng = np.random.default_rng(99)
    labels = [measures.labels(model.vertices(random_face(model, rng, n_color=0))) for _ in range(n)]
    return {k: float(np.std([x[k] for x in labels])) for k in labels[0]}


def test_shape_attributes_move_their_labels(model, measures):
    sd = _label_std(model, measures)
    base = random_face(model, np.random.default_rng(8))
    before = measures.labels(model.vertices(base))
    for name, other in (("fullness", "face_length"), ("face_length", "fullness")):
        up = measures.labels(model.vertices(apply_attribute(model, base, name, 2.0)))
        down = measures.labels(model.vertices(apply_attribute(model, base, name, -2.0)))
        assert (up[name] - before[name]) / sd[name] > 1.2
        assert (down[name] - before[name]) / sd[name] < -1.2
        assert abs(up[other] - before[other]) / sd[other] < 0.5  # orthogonalised: the other stays


def test_fullness_widens_the_lower_face(model):
    c0 = average_face(model)
    full = model.vertices(apply_attribute(model, c0, "fullness", 3.0))
    thin = model.vertices(apply_attribute(model, c0, "fullness", -3.0))
    lm = model.ibug68
    width = lambda V: np.linalg.norm(V[lm[4]] - V[lm[12]])  # jaw width at the mouth
    assert width(full) > width(thin) + 3.0


def test_expression_attributes(model):
    c0 = average_face(model)
    lm = model.ibug68
    V0 = model.vertices(c0)
    smile = model.vertices(apply_attribute(model, c0, "smile", 1.0))
    frown = model.vertices(apply_attribute(model, c0, "frown", 1.0))
    opened = model.vertices(apply_attribute(model, c0, "mouth_open", 1.0))
    corners = lm[[48, 54]]
    assert np.all(smile[corners, 1] > V0[corners, 1] + 1.0)  # mouth corners go up
    assert np.all(frown[corners, 1] < V0[corners, 1])  # and down
    assert np.all(frown[lm[[19, 24]], 1] < V0[lm[[19, 24]], 1])  # brows down
    gap = lambda V: V[lm[62], 1] - V[lm[66], 1]  # inner lips
    assert gap(opened) > gap(V0) + 10.0
    a = model.attribute("smile")
    assert a.expression[model.expressions.index("mouthSmile_L")] == 1.0 and a.shape.size == 0


# --------------------------------------------------------------- identities
def test_caricature_anti_face_morph_identities(model):
    a = random_face(model, np.random.default_rng(20))
    b = random_face(model, np.random.default_rng(21))
    np.testing.assert_allclose(model.vertices(morph(a, b, 0.0)), model.vertices(a), atol=1e-3)
    np.testing.assert_allclose(model.colors(morph(a, b, 1.0)), model.colors(b), atol=1e-5)
    aa = anti_face(anti_face(a))
    np.testing.assert_array_equal(aa.shape, a.shape)
    np.testing.assert_array_equal(aa.color, a.color)
    mean = model.shape.mean.reshape(-1, 3)
    np.testing.assert_allclose(model.vertices(anti_face(a)) - mean, -(model.vertices(a) - mean), atol=1e-2)
    np.testing.assert_allclose(model.vertices(caricature(a, 0.0)), mean, atol=1e-3)
    mid = model.vertices(morph(a, anti_face(a), 0.5))
    np.testing.assert_allclose(mid, mean, atol=1e-2)


# ------------------------------------------------------------------ measures
def test_measures_are_scale_and_translation_free(model, measures):
    V = model.vertices(random_face(model, np.random.default_rng(30)))
    f, L = measures.fullness(V), measures.face_length(V)
    moved = 1.3 * V + np.array([5.0, -20.0, 7.0])
    assert measures.fullness(moved) == pytest.approx(f, rel=1e-5)
    assert measures.face_length(moved) == pytest.approx(L, rel=1e-5)
    assert fullness(V, model.ibug68, measures.region) == f and face_length(V, model.ibug68) == L
    # stretching the face vertically makes it longer, not fuller
    tall = V * np.array([1.0, 1.15, 1.0])
    assert measures.face_length(tall) > L * 1.1
    assert 300 < measures.region.size < 3000


# ------------------------------------------------------------- colour model
def test_skin_albedo_physics():
    cm = np.array([0.01, 0.05, 0.15, 0.4])
    rgb = skin_albedo(cm, np.full(4, 0.02))
    y = rgb @ SRGB_Y
    assert np.all(np.diff(y) < 0)  # more melanin: darker
    assert np.all(rgb[:, 0] > rgb[:, 1]) and np.all(rgb[:, 1] > rgb[:, 2])  # skin: red > green > blue
    assert 0.35 < y[0] < 0.6 and 0.02 < y[-1] < 0.12
    pale, flushed = skin_albedo(np.full(2, 0.03), np.array([0.005, 0.06]))
    assert flushed[0] / flushed[1] > pale[0] / pale[1]  # more blood: redder
    R = skin_reflectance(0.03, 0.02)
    lam = WAVELENGTHS_NM
    # light skin reflects red much more than blue, and shows the haemoglobin dip near 540-580 nm
    assert R[lam == 650] > 1.5 * R[lam == 450]
    assert R[lam == 560] < 0.5 * (R[lam == 510] + R[lam == 600])


def test_spectral_to_srgb_matches_colour_science():
    import colour

    rng = np.random.default_rng(0)
    R = np.clip(0.5 + 0.3 * np.sin(WAVELENGTHS_NM / 37.0 + rng.uniform(0, 6)), 0, 1)
    shape = colour.SpectralShape(float(WAVELENGTHS_NM[0]), float(WAVELENGTHS_NM[-1]), 10.0)
    sd = colour.SpectralDistribution(dict(zip(WAVELENGTHS_NM, R)))
    xyz = colour.sd_to_XYZ(sd, colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape),
                           colour.SDS_ILLUMINANTS["D65"].copy().align(shape), method="Integration") / 100
    expect = colour.XYZ_to_RGB(xyz, "sRGB", apply_cctf_encoding=False)
    np.testing.assert_allclose(reflectance_to_linear_srgb(R), expect, atol=2e-4)
    np.testing.assert_allclose(reflectance_to_linear_srgb(np.ones_like(R)), 1.0, atol=2e-3)


def test_colour_model_regions(model):
    """Lips redder and brows darker than the cheeks, on the mean colour."""
    col = model.color.mean.reshape(-1, 3)
    lm = model.ibug68
    lip = col[lm[[51, 57]]].mean(axis=0)
    V = model.shape.mean.reshape(-1, 3)
    cheek_pt = 0.5 * (V[lm[2]] + V[lm[31]])
    cheek = col[np.argsort(np.linalg.norm(V - cheek_pt, axis=1))[:20]].mean(axis=0)
    brow_pt = V[lm[19]] - np.array([0, 4.5, 0])
    brow = col[np.argsort(np.linalg.norm(V - brow_pt, axis=1))[:10]].mean(axis=0)
    assert lip[0] / lip[1] > cheek[0] / cheek[1]
    assert brow @ SRGB_Y < 0.8 * (cheek @ SRGB_Y)
