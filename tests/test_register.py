"""Registration of 3D scans into the model's correspondence, and bootstrapping models from them.

Real parts throughout: the shipped default model, synthetic cylindrical scans of its faces
(own vertex count, shuffled order, noise, random frame) with known truth, the real scan
``../shared/data/scans/james`` through the real CLI, and real files for the bad-input checks.
"""
from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest
from conftest import shared_file

from mitsuface.data import load_default_model
from mitsuface.io import InputFileError, save_mesh
from mitsuface.io.scan import ScanWarning, check_landmarks_on_scan, detect_units_to_mm, load_scan, load_scan_landmarks
from mitsuface.model.morphable import FaceCoefficients
from mitsuface.model.rigid import Similarity, umeyama
from mitsuface.scans.bootstrap import bootstrap_model
from mitsuface.scans.register import FitSettings, RegistrationSettings, face_region, outer_face_region, register_scan
from mitsuface.scans.surface import SurfaceQuery, closest_on_triangles, view_directions, visible_vertices
from mitsuface.scans.synthetic import scan_grid, synthetic_scan


@pytest.fixture(scope="module")
def model():
    return load_default_model()


def _coefficients(model, rng, k, scale=1.0):
    shape = np.zeros(model.shape.n_components, np.float32)
    shape[:k] = rng.normal(size=k) * scale
    return FaceCoefficients(shape, np.zeros(model.color.n_components, np.float32),
                            np.zeros(model.n_expressions, np.float32))


# ---------------------------------------------------------------- maths
def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, 3)) * 50
    from mitsuface.params import rotation_matrix

    true = Similarity(1.7, rotation_matrix(0.3, -0.5, 1.1), np.array([10.0, -4.0, 300.0]))
    est = umeyama(X, true.apply(X))
    assert abs(est.scale - 1.7) < 1e-9
    assert np.allclose(est.rotation, true.rotation, atol=1e-9)
    assert np.allclose(est.inverse().apply(true.apply(X)), X, atol=1e-8)
    rigid = umeyama(X, true.apply(X), with_scale=False)
    assert rigid.scale == 1.0


def test_closest_points_match_brute_force(monkeypatch):
    rng = np.random.default_rng(1)
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=50.0)
    V, T = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    P = rng.normal(size=(200, 3)) * 40
    c = SurfaceQuery(V, T).query(P)
    # brute force over every triangle
    q, _ = closest_on_triangles(P[:, None], V[T[:, 0]][None], V[T[:, 1]][None], V[T[:, 2]][None])
    d = np.min(np.linalg.norm(q - P[:, None], axis=2), axis=1)
    assert np.allclose(c.distance, d, atol=1e-9)
    assert np.allclose(np.abs(np.linalg.norm(c.points, axis=1)), 50.0, atol=0.6)  # on the sphere (chords)
    # large queries run in blocks: the same answer
    import mitsuface.scans.surface as surface

    monkeypatch.setattr(surface, "_QUERY_CHUNK", 64)
    cb = SurfaceQuery(V, T).query(P)
    for f in ("points", "distance", "triangle", "bary", "normal", "on_border"):
        assert np.array_equal(getattr(cb, f), getattr(c, f)), f


def test_visible_vertices_hide_inner_and_back_surfaces(model):
    import trimesh

    outer = trimesh.creation.icosphere(subdivisions=3, radius=50.0)
    inner = trimesh.creation.icosphere(subdivisions=2, radius=30.0)
    V = np.vstack([outer.vertices, inner.vertices])
    T = np.vstack([outer.faces, inner.faces + len(outer.vertices)])
    # views at most 52 degrees from +z (yaw 45, pitch 30)
    seen = visible_vertices(V, T, view_directions(max_yaw_deg=45.0, max_pitch_deg=30.0, step_deg=15.0))
    n = len(outer.vertices)
    front = outer.vertices[:, 2] > 5.0
    back = outer.vertices[:, 2] < -42.0  # normals more than 90 degrees from every view
    assert seen[:n][front].all()  # the front of the ball is seen
    assert not seen[:n][back].any()  # the back is not
    assert not seen[n:].any()  # a surface inside another is never seen
    # the default model: the outer face region keeps the visible skin and drops the inner
    # lips, nostrils and eye sockets (a few hundred vertices, all near the mouth, nose or eyes)
    region, outer_region = face_region(model), outer_face_region(model)
    assert not np.any(outer_region & ~region)
    hidden = region & ~outer_region
    assert 100 < hidden.sum() < 0.15 * region.sum()
    mean = model.shape.mean.reshape(-1, 3)
    L = mean[model.ibug68]
    nearest = np.argmin(np.linalg.norm(mean[hidden][:, None] - L[None], axis=2), axis=1)
    assert np.all(nearest >= 27)  # nose, eyes, mouth: never the jaw line or the brows
    assert not np.any(nearest[:, None] == np.arange(17, 27))


# ---------------------------------------------------------------- reading scans and landmarks
def test_ljson_is_reordered_to_ibug(model):
    path = shared_file("scans/james/james.ljson")
    L = load_scan_landmarks(path)
    raw = np.array(json.loads(path.read_text())["groups"]["LJSON"]["landmarks"]["points"])
    mean = model.shape.mean.reshape(-1, 3)[model.ibug68]
    inner = np.arange(17, 68)

    def rms(P):
        s = umeyama(mean[inner], P[inner])
        return float(np.sqrt(np.mean(np.sum((s.apply(mean[inner]) - P[inner]) ** 2, axis=1))))

    assert rms(L) < 8.0 < 30.0 < rms(raw)  # README: ~4.5 mm in iBUG order, 39 mm in file order
    assert np.allclose(L[:17], raw[:17]) and np.allclose(L[36:42], raw[17:23])


def test_bad_scans_and_landmarks_are_refused(tmp_path, model):
    V = model.shape.mean.reshape(-1, 3)
    T = model.triangles
    # no faces
    (tmp_path / "points.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in V[:50]))
    with pytest.raises(InputFileError, match="no faces"):
        load_scan(tmp_path / "points.obj")
    # NaN vertices
    bad = tmp_path / "nan.obj"
    save_mesh(bad, V, T)
    text = bad.read_text().replace("v ", "v nan ", 1).replace("v nan ", "v ", 0)
    lines = text.splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.startswith("v "))
    lines[i] = "v nan 0 0"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputFileError, match="finite"):
        load_scan(bad)
    # two large components
    two = tmp_path / "two.ply"
    save_mesh(two, np.vstack([V, V + [400.0, 0, 0]]), np.vstack([T, T + V.shape[0]]))
    with pytest.raises(InputFileError, match="components"):
        load_scan(two)
    # a small fragment is dropped with a warning
    frag = tmp_path / "frag.ply"
    save_mesh(frag, np.vstack([V, V[:3] + [400.0, 0, 0]]), np.vstack([T, [[V.shape[0], V.shape[0] + 1, V.shape[0] + 2]]]))
    with pytest.warns(ScanWarning, match="fragment"):
        sc = load_scan(frag)
    assert sc.n_vertices == V.shape[0]
    # landmarks: wrong count, metres against a millimetre scan
    lm = V[model.ibug68]
    (tmp_path / "few.txt").write_text("".join(f"{x} {y} {z}\n" for x, y, z in lm[:60]))
    with pytest.raises(InputFileError, match="68 3D landmarks"):
        load_scan_landmarks(tmp_path / "few.txt")
    (tmp_path / "metres.txt").write_text("".join(f"{x / 1000} {y / 1000} {z / 1000}\n" for x, y, z in lm))
    L = load_scan_landmarks(tmp_path / "metres.txt")
    with pytest.raises(InputFileError, match="metres vs millimetres"):
        check_landmarks_on_scan(L, sc, tmp_path / "metres.txt")
    assert detect_units_to_mm(L) == 1000.0 and detect_units_to_mm(lm) == 1.0


# ---------------------------------------------------------------- synthetic recovery
@pytest.mark.slow
def test_registration_recovers_correspondence_on_synthetic_scans(model):
    """Scans of random faces with their own topology, noise and frame (metres for one of them):
    the registered vertices lie within 1 mm (median) of the true ones."""
    rng = np.random.default_rng(3)
    region = face_region(model)
    grid = scan_grid(model, 110, 130)
    for i, (method, scale) in enumerate((("flow", 1.0), ("none", 0.001))):
        s = synthetic_scan(model, _coefficients(model, rng, 10), rng, grid=grid, scale=scale)
        assert s.scan.n_vertices != model.n_vertices
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            r = register_scan(model, s.scan, s.landmarks,
                              settings=RegistrationSettings(method=method, texture_size=0,
                                                            fit=FitSettings(expressions=False)))
        if scale != 1.0:
            assert r.units_to_mm == 1000.0
            assert any("metres" in str(w.message) for w in caught)
        err = np.linalg.norm(r.vertices_in_scan() - s.truth, axis=1) / scale
        assert np.median(err[region]) <= 1.0, (method, np.median(err[region]))
        start = np.linalg.norm(s.to_scan.apply(model.shape.mean.reshape(-1, 3)) - s.truth, axis=1) / scale
        assert np.median(err[region]) < 0.6 * np.median(start[region])
        assert r.metrics["registered"]["scan_to_reg"]["median"] < 0.5
        assert r.color_valid[region].mean() > 0.7  # the cylinder scanner cannot see under the nose and chin


@pytest.mark.slow
def test_bootstrapped_model_recovers_the_generating_subspace(model):
    """Scans from K components of the default model, registered to the whole model (its 56
    components free in the model fit) and bootstrapped one round: the rebuilt model's K
    components span the generating ones, and the registrations lie close to the truth.

    The bounds catch the similarity drifting during the model fit: with the similarity
    re-estimated by Umeyama from closest-point pairs (before the joint Gauss-Newton step)
    this case gave 0.30 mm and 9.2 degrees; with it, 0.17 mm and 4.6 degrees.
    (Bootstrapping from the mean face alone does not reach this: see scripts/bench_register.py
    --from-mean and the issue report.)"""
    from scipy.linalg import subspace_angles

    rng = np.random.default_rng(5)
    K, m = 2, 5
    grid = scan_grid(model, 110, 130)
    syn = [synthetic_scan(model, _coefficients(model, rng, K), rng, grid=grid) for _ in range(m)]
    built, results = bootstrap_model(model, [s.scan for s in syn], [s.landmarks for s in syn], rounds=1,
                                     n_components=K, settings=RegistrationSettings(
                                         method="none", texture_size=0, fit=FitSettings(expressions=False)))
    assert built.shape.n_components == K and built.n_vertices == model.n_vertices
    assert built.id != model.id and built.has_ibug68
    region = face_region(model)
    err = [np.median(np.linalg.norm(r.vertices_in_scan() - s.truth, axis=1)[region]) for r, s in zip(results, syn)]
    assert np.median(err) <= 0.25, err
    angles = np.rad2deg(subspace_angles(built.shape.basis[:, :K], model.shape.basis[:, :K]))
    assert angles.max() < BOOTSTRAP_MAX_ANGLE_DEG, angles


BOOTSTRAP_MAX_ANGLE_DEG = 7.0


# ---------------------------------------------------------------- the real scan, through the CLI
@pytest.mark.slow
def test_cli_registers_the_real_scan(tmp_path):
    scan = shared_file("scans/james/james.obj")
    lms = shared_file("scans/james/james.ljson")
    out = tmp_path / "james"
    r = subprocess.run([sys.executable, "-m", "mitsuface.cli", "register", str(scan), "--landmarks", str(lms),
                        "--texture-size", "256", "--quiet", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    # the scan's fragments are said in one line, not as Python's warning with its source line (issue 29)
    assert "mitsuface: warning: james.obj: dropped" in r.stderr and "warnings.warn" not in r.stderr, r.stderr
    for name in ("registered.ply", "registered.obj", "registered.png", "coefficients.json", "residual.txt",
                 "residual.png", "report.png", "registration.json", "texture_mask.png", "landmarks.txt"):
        assert (out / name).is_file(), name
    info = json.loads((out / "registration.json").read_text())
    model = load_default_model()
    assert info["format"] == "mitsuface-registration" and info["version"] == 1 and info["model_id"] == model.id
    reg = info["metrics"]["registered"]
    assert reg["scan_to_reg"]["median"] < 0.5 and reg["scan_to_reg"]["p90"] < 1.5
    # the targets, on the face region's outer surface (bench_register: 0.020 / 0.265 mm)
    outer = reg["reg_to_scan_outer"]
    assert outer["median"] < 0.5 and outer["p90"] < 1.5
    assert 0.85 * reg["reg_to_scan"]["count"] < outer["count"] < reg["reg_to_scan"]["count"]
    assert info["metrics"]["landmark_error_mm"]["registered_inner_mean"] < 8.0
    coeffs = json.loads((out / "coefficients.json").read_text())
    assert coeffs["model_id"] == model.id
    res = np.loadtxt(out / "residual.txt")
    assert res.shape == (model.n_vertices,) and np.nanmedian(res) < 0.5
    from mitsuface.io.mesh import load_mesh

    reg_mesh = load_mesh(out / "registered.ply")
    assert reg_mesh.n_vertices == model.n_vertices and reg_mesh.colors is not None
    # in the scan's own frame: the registered landmarks lie near the scan's
    L = load_scan_landmarks(lms)
    assert np.median(np.linalg.norm(reg_mesh.vertices[model.ibug68] - L, axis=1)) < 8.0


@pytest.mark.slow
def test_cli_refuses_bad_landmarks_and_keeps_outputs(tmp_path):
    scan = shared_file("scans/james/james.obj")
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n4 5 6\n")
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "mitsuface.cli", "register", str(scan), "--landmarks", str(bad),
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    assert "bad.txt" in r.stderr and "68 3D landmarks" in r.stderr
    assert not out.exists()


@pytest.mark.slow
def test_cli_build_model_register_skips_bad_scans(tmp_path, model):
    """build-model --register on a folder of raw scans: one without landmarks is reported and skipped."""
    rng = np.random.default_rng(7)
    grid = scan_grid(model, 90, 100)
    folder = tmp_path / "scans"
    folder.mkdir()
    for i in range(3):
        s = synthetic_scan(model, _coefficients(model, rng, 3), rng, grid=grid)
        save_mesh(folder / f"s{i}.ply", s.scan.vertices, s.scan.triangles, colors=s.scan.colors)
        (folder / f"s{i}.txt").write_text("".join(f"{x} {y} {z}\n" for x, y, z in s.landmarks))
    save_mesh(folder / "nolandmarks.ply", s.scan.vertices, s.scan.triangles)
    (folder / "LICENSE-scans.txt").write_text("Scans by the test suite, CC0\n")
    out = tmp_path / "m.npz"
    r = subprocess.run([sys.executable, "-m", "mitsuface.cli", "build-model", str(folder), "--register",
                        "--rounds", "0", "--method", "none", "--components", "2", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "nolandmarks.ply: skipped" in r.stderr
    from mitsuface.io import load_model

    m = load_model(out)
    assert m.n_vertices == model.n_vertices and m.shape.n_components == 2 and m.has_ibug68
    assert m.metadata["exemplars"] == ["s0", "s1", "s2"]
    lic = m.metadata["licence"]  # the reference model's licence and each scan's (issue 29)
    assert "MIT" in lic and lic.count("Scans by the test suite, CC0") == 3, lic
