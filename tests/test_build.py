"""Building a morphable model from exemplars in correspondence (meshes and cylindrical scans)."""
from __future__ import annotations

import numpy as np
import pytest

from mitsuface.io import InputFileError, save_mesh
from mitsuface.io.exemplars import cylinder_to_mesh, load_exemplars
from mitsuface.io.image import srgb_encode
from mitsuface.io.mesh import orient_outward
from mitsuface.model import FaceCoefficients
from mitsuface.model.build import Exemplars, build_model, project_exemplars


def _samples(model, m, seed):
    rng = np.random.default_rng(seed)
    cs = rng.standard_normal((m, model.shape.n_components)).astype(np.float32)
    cc = rng.standard_normal((m, model.color.n_components)).astype(np.float32)
    V = (model.shape.mean + cs @ model.shape.scaled_basis.T).reshape(m, -1, 3)
    C = (model.color.mean + cc @ model.color.scaled_basis.T).reshape(m, -1, 3)
    # the same as the model's own synthesis
    np.testing.assert_allclose(V[0], model.vertices(FaceCoefficients(cs[0], cc[0])), atol=1e-3)
    return V, C


def _principal_cosines(A, B):
    qa, _ = np.linalg.qr(A.astype(np.float64))
    qb, _ = np.linalg.qr(B.astype(np.float64))
    return np.linalg.svd(qa.T @ qb, compute_uv=False)


def test_build_from_folder_of_ply(tmp_path, tiny_model):
    V, C = _samples(tiny_model, 12, seed=0)
    assert C.min() >= 0 and C.max() <= 1
    for i in range(len(V)):
        save_mesh(tmp_path / f"face{i:02d}.ply", V[i], tiny_model.triangles, C[i])
    stages = []
    ex = load_exemplars(tmp_path, progress=lambda s, f: stages.append(s))
    assert ex.n_exemplars == 12 and ex.n_vertices == tiny_model.n_vertices
    assert ex.names[0] == "face00"
    np.testing.assert_allclose(ex.shapes.reshape(V.shape), V, atol=1e-5)
    assert np.abs(srgb_encode(ex.colors.reshape(C.shape)) - srgb_encode(C)).max() <= 0.5 / 255 + 1e-6
    model = build_model(ex, progress=lambda s, f: stages.append(s), metadata={"name": "from-ply"})
    assert {"reading", "shape gram", "shape done", "color done"} <= set(stages)
    assert model.metadata["name"] == "from-ply" and model.metadata["units"] == "mm"
    np.testing.assert_array_equal(model.triangles, tiny_model.triangles)
    np.testing.assert_allclose(model.shape.mean, V.reshape(12, -1).mean(axis=0), atol=1e-4)
    assert model.shape.n_components == 6  # the rank of the data (the tiny model has 6 modes)
    assert model.color.n_components >= 4
    # every exemplar is reproduced by its projected coefficients (it lies in the model)
    cs, cc = project_exemplars(model, ex)
    assert cs.shape == (12, 6)
    np.testing.assert_allclose(model.shape.instance(cs[3]), ex.shapes[3], atol=1e-3)
    np.testing.assert_allclose(model.color.instance(cc[3]), ex.colors[3], atol=1e-5)
    # building straight from the folder gives the same model
    again = build_model(load_exemplars(tmp_path), n_components=5)
    assert again.shape.n_components == 5
    np.testing.assert_allclose(again.shape.std, model.shape.std[:5], rtol=1e-4)
    # variance_fraction keeps the fewest components explaining that much
    frac = build_model(ex, variance_fraction=0.9)
    assert frac.shape.variance_fraction() >= 0.9 > frac.shape.variance_fraction(frac.shape.n_components - 1)


def test_exemplars_must_correspond(tmp_path, tiny_model):
    V, C = _samples(tiny_model, 3, seed=1)
    T = tiny_model.triangles
    save_mesh(tmp_path / "a.ply", V[0], T, C[0])
    save_mesh(tmp_path / "b.ply", V[1][:-5], T[:-20], C[1][:-5])
    with pytest.raises(InputFileError, match="163 vertices") as e:
        load_exemplars(tmp_path)
    assert e.value.path.name == "b.ply" and "168 vertices" in str(e.value)
    (tmp_path / "b.ply").unlink()
    save_mesh(tmp_path / "b.ply", V[1], T[:, [0, 2, 1]], C[1])
    with pytest.raises(InputFileError, match="same triangles"):
        load_exemplars(tmp_path)
    (tmp_path / "b.ply").unlink()
    save_mesh(tmp_path / "b.ply", V[1], T)
    with pytest.raises(InputFileError, match="colour all exemplars or none"):
        load_exemplars(tmp_path)
    with pytest.raises(InputFileError, match="no such file"):
        load_exemplars([tmp_path / "a.ply", tmp_path / "absent.ply"])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputFileError, match="exemplar files"):
        load_exemplars(empty)


def test_cylinder_to_mesh_geometry():
    H, W = 10, 16
    h = np.linspace(-90, 110, H)
    phi = np.linspace(-1.3, 1.3, W)
    P, Hg = np.meshgrid(phi, h)
    radius = 80 + 20 * np.exp(-(P**2) / 0.2 - (Hg / 60) ** 2)
    rgb = np.stack([np.full((H, W), 0.5), P / 4 + 0.5, (Hg + 100) / 250], -1)
    m = cylinder_to_mesh(radius, rgb, h, phi)
    assert m.vertices.shape == (H * W, 3) and m.triangles.shape == (2 * (H - 1) * (W - 1), 3)
    i, j = 3, 5
    v = m.vertices[i * W + j]
    r = radius[i, j]
    np.testing.assert_allclose(v, [r * np.sin(phi[j]), h[i], r * np.cos(phi[j])], rtol=1e-6)
    np.testing.assert_allclose(m.colors[i * W + j], rgb[i, j], atol=1e-7)
    # outward: every triangle normal points away from the cylinder axis
    for hh, pp in ((h, phi), (h[::-1], phi), (h, phi[::-1])):
        mm = cylinder_to_mesh(radius, rgb, hh, pp)
        V = mm.vertices.astype(np.float64)
        a, b, c = (V[mm.triangles[:, k]] for k in range(3))
        n = np.cross(b - a, c - a)
        centre = (a + b + c) / 3
        radial = centre * np.array([1, 0, 1])
        assert np.all(np.sum(n * radial, axis=1) > 0)
        assert orient_outward(V, mm.triangles)[1] is False


def test_cylinder_full_circle_and_missing():
    H, W = 6, 24
    h = np.linspace(0, 100, H)
    phi = np.linspace(0, 2 * np.pi, W, endpoint=False)
    radius = np.full((H, W), 70.0)
    rgb = np.full((H, W, 3), 0.3)
    m = cylinder_to_mesh(radius, rgb, h, phi)
    assert m.triangles.shape[0] == 2 * (H - 1) * W  # the seam column is closed
    radius[2, 3] = np.nan
    radius[4, 10] = 0.0
    with pytest.raises(ValueError, match="2 of 144 grid points have no sample"):
        cylinder_to_mesh(radius, rgb, h, phi)
    d = cylinder_to_mesh(radius, rgb, h, phi, missing="drop")
    assert d.vertices.shape[0] == H * W - 2
    assert d.triangles.max() < d.vertices.shape[0]
    assert d.triangles.shape[0] == 2 * (H - 1) * W - 12  # each missing inner point removes 6 triangles
    with pytest.raises(ValueError, match="linear RGB in"):
        cylinder_to_mesh(np.full((H, W), 70.0), rgb * 255, h, phi)


def test_load_cylinder_scans_drop_consistently(tmp_path):
    H, W = 8, 12
    h = np.linspace(-80, 80, H)
    phi = np.linspace(-1.0, 1.0, W)
    rng = np.random.default_rng(4)
    for k in range(4):
        radius = 80 + rng.uniform(-3, 3, (H, W))
        if k == 1:
            radius[0, 0] = np.nan
        if k == 2:
            radius[7, 11] = -1
        np.savez(tmp_path / f"scan{k}.npz", radius=radius, rgb=rng.uniform(0, 1, (H, W, 3)), h=h, phi=phi)
    with pytest.raises(InputFileError, match="missing") as e:
        load_exemplars(tmp_path)
    assert e.value.path.name == "scan1.npz"
    ex = load_exemplars(tmp_path, missing="drop")
    assert ex.n_vertices == H * W - 2 and ex.colors is not None
    model = build_model(ex)
    assert model.n_vertices == H * W - 2 and model.shape.n_components == 3
    np.savez(tmp_path / "scan9.npz", radius=np.full((H, W + 1), 80.0), rgb=np.zeros((H, W + 1, 3)),
             h=h, phi=np.linspace(-1, 1, W + 1))
    with pytest.raises(InputFileError, match="grid") as e:
        load_exemplars(tmp_path, missing="drop")
    assert e.value.path.name == "scan9.npz"
    np.savez(tmp_path / "scan9.npz", radius=np.full((H, W), 80.0))
    with pytest.raises(InputFileError, match="missing"):
        load_exemplars(tmp_path, missing="drop")


def test_rebuild_recovers_the_model(tiny_model):
    """~300 samples of a known model: the rebuilt model has its std and its subspace."""
    V, C = _samples(tiny_model, 300, seed=7)
    ex = Exemplars.from_arrays(V, tiny_model.triangles, C)
    model = build_model(ex, n_components=6)
    k = tiny_model.shape.n_components
    assert abs(model.shape.std[0] / tiny_model.shape.std[0] - 1) < 0.10
    np.testing.assert_allclose(model.shape.std[:k], tiny_model.shape.std, rtol=0.2)
    assert _principal_cosines(tiny_model.shape.basis, model.shape.basis[:, :k]).min() > 0.999
    kc = tiny_model.color.n_components
    assert model.color.n_components == kc  # the colour data have rank 4: no more components
    assert abs(model.color.std[0] / tiny_model.color.std[0] - 1) < 0.10
    assert _principal_cosines(tiny_model.color.basis, model.color.basis[:, :kc]).min() > 0.999


def test_build_without_colours(tiny_model):
    V, _ = _samples(tiny_model, 5, seed=2)
    model = build_model(Exemplars.from_arrays(V, tiny_model.triangles))
    assert model.color.n_components == 0 and model.color.dim == model.shape.dim
    assert "none" in model.metadata["color_model"]
    with pytest.raises(ValueError, match="at least 2"):
        build_model(Exemplars.from_arrays(V[:1], tiny_model.triangles))
