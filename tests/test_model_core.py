import numpy as np
import pytest

from mitsuface.io import InputFileError, load_model, save_model
from mitsuface.model import FaceCoefficients, PcaModel, pca_from_data


def test_instance_mean_and_prior(tiny_model):
    m = tiny_model
    c0 = m.mean_coefficients()
    np.testing.assert_allclose(m.shape_vector(c0), m.shape.mean)
    c = FaceCoefficients(np.ones(3, np.float32))
    v = m.shape_vector(c)
    expect = m.shape.mean + m.shape.basis[:, :3] @ (m.shape.std[:3])
    np.testing.assert_allclose(v, expect, rtol=1e-5, atol=1e-4)
    assert m.shape.log_prior(np.zeros(4)) > m.shape.log_prior(np.ones(4))
    assert PcaModel.mahalanobis([3, 4]) == pytest.approx(5.0)


def test_project_roundtrip(tiny_model):
    m = tiny_model
    rng = np.random.default_rng(1)
    c = FaceCoefficients(m.shape.sample(rng), m.color.sample(rng))
    back = m.project(m.vertices(c), m.color_vector(c).reshape(-1, 3))
    np.testing.assert_allclose(back.shape, c.shape, atol=1e-3)
    np.testing.assert_allclose(back.color, c.color, atol=1e-3)


def test_segmented_equals_global_and_is_local(tiny_model):
    m = tiny_model
    rng = np.random.default_rng(2)
    c = FaceCoefficients(m.shape.sample(rng), m.color.sample(rng))
    seg = m.per_segment(c)
    np.testing.assert_allclose(m.shape_vector(seg), m.shape_vector(c), atol=1e-3)
    np.testing.assert_allclose(m.color_vector(seg), m.color_vector(c), atol=1e-5)
    # change only the nose's coefficients: vertices with zero nose weight do not move
    s = np.array(seg.shape)
    s[m.segments.index("nose")] += 2.0
    moved = m.vertices(seg.replace(shape=s)) - m.vertices(seg)
    w_nose = m.segments.weights[m.segments.index("nose")]
    far = w_nose == 0
    assert far.sum() > 0 and (~far).sum() > 0
    assert np.abs(moved[far]).max() < 1e-4
    assert np.abs(moved[~far]).max() > 0.1


def test_pca_rebuild_recovers_variances_and_subspace(tiny_model):
    shape = tiny_model.shape
    rng = np.random.default_rng(3)
    data = np.array([shape.instance(shape.sample(rng)) for _ in range(400)])
    rebuilt = pca_from_data(data, n_components=shape.n_components)
    np.testing.assert_allclose(rebuilt.std, shape.std, rtol=0.12)
    # principal angles between the subspaces
    s = np.linalg.svd(rebuilt.basis.T @ shape.basis, compute_uv=False)
    assert s.min() > 0.99
    assert rebuilt.variance_fraction() == pytest.approx(1.0, abs=1e-3)


def test_exemplar_view_roundtrip():
    rng = np.random.default_rng(4)
    X = rng.standard_normal((7, 30)).astype(np.float32)
    pca = pca_from_data(X)
    c = pca.sample(rng)
    a = pca.exemplar_weights(X, c)
    assert a.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(PcaModel.from_exemplar_weights(X, a), pca.instance(c), atol=1e-4)


def test_model_file_roundtrip(tiny_model, tmp_path):
    p = save_model(tiny_model, tmp_path / "m.npz")
    m2 = load_model(p)
    assert m2.id == tiny_model.id
    np.testing.assert_array_equal(m2.shape.basis, tiny_model.shape.basis)
    np.testing.assert_array_equal(m2.triangles, tiny_model.triangles)
    assert m2.expressions.names == tiny_model.expressions.names
    np.testing.assert_array_equal(m2.segments.weights, tiny_model.segments.weights)
    assert {k: v for k, v in m2.metadata.items() if k != "id"} == tiny_model.metadata
    assert m2.metadata["id"] == tiny_model.id


def test_model_file_float16_is_close(tiny_model, tmp_path):
    p = save_model(tiny_model, tmp_path / "m16.npz", basis_dtype=np.float16)
    m2 = load_model(p)
    assert m2.id == tiny_model.id  # the id survives reduced-precision storage
    c = FaceCoefficients(np.ones(4, np.float32))
    np.testing.assert_allclose(m2.shape_vector(c), tiny_model.shape_vector(c), atol=0.05)


def test_model_file_errors(tmp_path):
    with pytest.raises(InputFileError, match="no such file"):
        load_model(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip at all")
    with pytest.raises(InputFileError, match="bad.npz"):
        load_model(bad)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(InputFileError, match="without a 'format' entry"):
        load_model(other)


def test_contact_sheet_has_no_black_empty_cells(tiny_model):
    """Issue 29: morph --sheet of 5 faces left 3 black cells (4 per row)."""
    from mitsuface.model.preview import BACKGROUND, contact_sheet
    from mitsuface.model.synthesis import average_face

    c = average_face(tiny_model)
    for n, cols in ((5, 5), (7, 4), (9, 5)):
        s = contact_sheet(tiny_model, [c] * n, size=32, gap=2)
        assert s.shape[1] == cols * 32 + (cols + 1) * 2, n
        assert (s.max(axis=-1) > 0).all() and np.allclose(s[0, 0], BACKGROUND), n
