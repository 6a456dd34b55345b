"""Reference-image tests: renders compared with stored EXRs under mean/max thresholds.

The references (``tests/data/reference/*.exr``, 64 x 64, linear RGB plus an ``alpha``
channel) are rendered with a fixed seed.  A test renders the same case with the same
seed, so on an unchanged renderer the error is ~1e-7.  The thresholds are set from the
Monte Carlo noise instead, so that a render whose random numbers changed (another
Mitsuba/Dr.Jit version, another sample order) still passes while a change of the
rendered *expectation* fails: for each case ``NOISE`` records the error between two
renders with different seeds (measured by ``python tests/test_render_reference.py``,
which prints it), and the thresholds are 2x that.  Besides the mean and the max abs
error per pixel, the mean abs error of 8 x 8-block averages is checked: it averages
the noise away but not a change of the expectation, so it is the sensitive one
(``test_thresholds_catch_a_small_change``: a 3 % brighter directed light fails it).

Regenerate the references with ``python tests/test_render_reference.py`` or
``python scripts/make_reference_images.py`` (after an intended change of the renderer;
look at the PNG previews it writes next to them).
"""
from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from mitsuface.model.morphable import FaceCoefficients
from mitsuface.params import Camera, ColorTransform, Illumination, Pose, RenderParameters

REFERENCE_DIR = Path(__file__).resolve().parent / "data" / "reference"
SEED = 17
NOISE_SEED = 18  # a second seed, to measure the noise (``measure_noise``)
SIZE = 64


@dataclasses.dataclass(frozen=True)
class RefCase:
    name: str
    model: str  # "tiny" or "default"
    renderer: str
    integrator: str
    spp: int
    # thresholds on |render - reference| over pixels and RGB channels: the mean, the max,
    # and the mean over 8 x 8-pixel block averages (BLOCK), which averages the noise away
    # but keeps a change of the expectation
    mean_tol: float
    max_tol: float
    block_tol: float


BLOCK = 8
# Seed-to-seed errors (renders with seeds 17 and 18) at the case's spp, measured with
# ``python tests/test_render_reference.py``: mean / max / 8x8-block mean, linear
# radiance (the face's pixels are ~0.1-0.6):
#   tiny_pbr_direct    256 spp: 0.0060 / 0.116 / 0.00092
#   tiny_pbr_path      256 spp: 0.0059 / 0.116 / 0.00090
#   tiny_phong          64 spp: 0.0008 / 0.114 / 0.00032  (noise only in the outline's
#                                pixels: box-filtered coverage of jittered samples)
#   default_pbr_direct 256 spp: 0.0035 / 0.096 / 0.00054
# Thresholds: 2x these.  A 3 % brighter directed light changes the tiny cases by
# 0.0025 (mean and block mean alike): above every block threshold, below the per-pixel
# ones -- the block mean is the sensitive check, the per-pixel ones catch gross errors.
CASES = {c.name: c for c in [
    RefCase("tiny_pbr_direct", "tiny", "pbr", "direct", 256, 0.012, 0.23, 0.0019),
    RefCase("tiny_pbr_path", "tiny", "pbr", "path", 256, 0.012, 0.23, 0.0018),
    RefCase("tiny_phong", "tiny", "phong", "direct", 64, 0.0016, 0.23, 0.0007),
    RefCase("default_pbr_direct", "default", "pbr", "direct", 256, 0.007, 0.19, 0.0011),
]}


def case_parameters(model_kind: str, camera: Camera, directed_scale: float = 1.0) -> RenderParameters:
    """The face seen slightly from its left, lit from the upper right, fully in view."""
    if model_kind == "tiny":
        coeffs = FaceCoefficients(np.array([0.8, -0.5, 0.3, 0, 0, 0], np.float32),
                                  np.array([0.6, -0.4, 0, 0], np.float32),
                                  np.array([0.5, 0, 0], np.float32))
        pose = Pose(azimuth_rad=0.35, elevation_rad=0.1, translation_mm=(0.0, 0.0, -650.0))
    else:
        coeffs = FaceCoefficients(np.array([0.8, -0.5, 0.3], np.float32), np.array([0.6, -0.4], np.float32))
        pose = Pose(azimuth_rad=0.35, elevation_rad=0.1, translation_mm=(0.0, -15.0, -700.0))
    return RenderParameters(
        coefficients=coeffs, pose=pose, camera=camera,
        illumination=Illumination((0.3,) * 3, tuple(2.2 * directed_scale * np.array([1.0, 0.97, 0.92])),
                                  0.6, 0.4),
        color_transform=ColorTransform((1.05, 1.0, 0.95), (0.0, 0.0, 0.0), 1.0))


def case_source(kind: str) -> Path | None:
    """The file a case's model is loaded from (None: built in memory)."""
    from mitsuface.data import default_model_path

    return None if kind == "tiny" else default_model_path()


def load_case_model(kind: str):
    if kind == "tiny":
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from conftest import make_grid_face

        return make_grid_face()
    from mitsuface.data import default_model_path, load_default_model

    if not default_model_path().is_file():
        return None
    return load_default_model()


def render_case(case: RefCase, model, *, seed: int = SEED, directed_scale: float = 1.0) -> np.ndarray:
    """(64, 64, 4) float32: linear RGB and coverage."""
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    cam = Camera(SIZE, SIZE, 150.0 if case.model == "tiny" else 145.0)
    r = FaceRenderer(model, cam, RenderSettings(renderer=case.renderer, integrator=case.integrator,
                                                spp=case.spp))
    rgb, alpha = r.render_numpy(case_parameters(case.model, cam, directed_scale), seed=seed)
    return np.concatenate([rgb, alpha[..., None]], axis=-1).astype(np.float32)


def reference_path(name: str) -> Path:
    return REFERENCE_DIR / f"{name}.exr"


MODELS = REFERENCE_DIR / "models.json"
"""Which model each reference was rendered with: its ``id`` (for people) and a
fingerprint of what the render uses (for the check; unlike ``MorphableModel.id`` it
does not change when the model file gains metadata or the id's definition changes)."""


_FILE_ARRAYS = ("shape/mean", "shape/basis", "shape/std", "color/mean", "color/basis", "color/std",
                "triangles", "expr/deltas")


def render_fingerprint(model, source: Path | None = None) -> str:
    """sha256 (16 hex) of the arrays a render reads: means, scaled bases, triangles.

    A model loaded from ``source`` (the default model's file) is fingerprinted by the arrays
    as stored there: loading re-orthonormalises float16 bases with LAPACK, whose last bits
    differ between numpy builds (numpy 2.4.6 changed them), and a fingerprint of those
    would skip the test."""
    import hashlib

    h = hashlib.sha256()
    if source is not None:
        z = np.load(source)
        for k in _FILE_ARRAYS:
            h.update(np.ascontiguousarray(z[k]).tobytes())
        return "file-" + h.hexdigest()[:16]
    arrays = [model.shape.mean, model.shape.scaled_basis, model.color.mean, model.color.scaled_basis,
              model.triangles]
    if model.expressions is not None:
        arrays.append(model.expressions.scaled_basis)
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=np.float32 if a.dtype.kind == "f" else np.int64).tobytes())
    return h.hexdigest()[:16]


def reference_model(name: str) -> dict:
    if not MODELS.is_file():
        return {}
    return json.loads(MODELS.read_text()).get(name, {})


def write_reference(name: str, rgba: np.ndarray, model, source: Path | None = None) -> Path:
    from mitsuface.io.image import write_exr, write_png

    path = write_exr(reference_path(name), rgba[..., :3], {"alpha": rgba[..., 3]})
    write_png(REFERENCE_DIR / "preview" / f"{name}.png", rgba[..., :3])
    info = json.loads(MODELS.read_text()) if MODELS.is_file() else {}
    info[name] = {"model_id": model.id, "fingerprint": render_fingerprint(model, source)}
    MODELS.write_text(json.dumps(dict(sorted(info.items())), indent=1) + "\n")
    return path


def read_reference(name: str) -> np.ndarray:
    from mitsuface.io.image import read_exr

    layers = read_exr(reference_path(name))
    return np.concatenate([layers["rgb"], layers["alpha"][..., None]], axis=-1)


def errors(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """(mean, max, BLOCK x BLOCK block-mean) absolute difference over pixels and RGB."""
    d = a[..., :3].astype(np.float64) - b[..., :3]
    h, w = d.shape[:2]
    blocks = d[: h - h % BLOCK, : w - w % BLOCK].reshape(h // BLOCK, BLOCK, w // BLOCK, BLOCK, 3).mean(axis=(1, 3))
    return float(np.abs(d).mean()), float(np.abs(d).max()), float(np.abs(blocks).mean())


def measure_noise(case: RefCase, model) -> tuple[float, float, float]:
    return errors(render_case(case, model, seed=SEED), render_case(case, model, seed=NOISE_SEED))


# ------------------------------------------------------------------- tests
def _model_or_skip(case: RefCase, tiny_model):
    if case.model == "tiny":
        return tiny_model
    model = load_case_model("default")
    if model is None:
        pytest.skip("the default model (mitsuface/data/ict_face_model.npz) is not built")
    return model


@pytest.mark.parametrize("name", list(CASES))
def test_render_matches_reference(variant, tiny_model, name):
    case = CASES[name]
    model = _model_or_skip(case, tiny_model)
    if not reference_path(name).is_file():
        pytest.skip(f"no reference {reference_path(name)}; run python tests/test_render_reference.py")
    made_with = reference_model(name)
    if made_with.get("fingerprint") != render_fingerprint(model, case_source(case.model)):
        msg = (f"{reference_path(name)} was rendered with model {made_with.get('model_id')}, this is "
               f"{model.id} (fingerprints differ); regenerate with python tests/test_render_reference.py")
        if case.model == "default":  # the default model is rebuilt by scripts/build_default_model.py
            pytest.skip(msg)
        pytest.fail(msg)
    ref = read_reference(name)
    img = render_case(case, model)
    assert img.shape == ref.shape
    assert np.all(np.isfinite(img))
    mean_err, max_err, block_err = errors(img, ref)
    assert mean_err < case.mean_tol and max_err < case.max_tol and block_err < case.block_tol, (
        f"{name}: abs error mean {mean_err:.5f} (limit {case.mean_tol}), max {max_err:.4f} (limit "
        f"{case.max_tol}), {BLOCK}x{BLOCK}-block mean {block_err:.5f} (limit {case.block_tol}); "
        "regenerate with python tests/test_render_reference.py if the change is intended")
    # the coverage is noise-free inside and outside the face
    assert np.mean(np.abs(img[..., 3] - ref[..., 3])) < 0.01


def test_thresholds_catch_a_small_change(variant, tiny_model):
    """A 3 % brighter directed light must fail the direct-lighting case's thresholds."""
    case = CASES["tiny_pbr_direct"]
    if not reference_path(case.name).is_file():
        pytest.skip("no reference")
    _, _, block_err = errors(render_case(case, tiny_model, directed_scale=1.03), read_reference(case.name))
    assert block_err > case.block_tol


def test_references_are_small():
    for p in REFERENCE_DIR.glob("*.exr"):
        assert p.stat().st_size < 100_000, p


def regenerate(names=None, *, noise: bool = True) -> None:
    """Render and write the references (all, or ``names``); print the noise statistics."""
    from mitsuface.render import choose_variant

    choose_variant()
    for name in names or CASES:
        case = CASES[name]
        model = load_case_model(case.model)
        if model is None:
            print(f"{name}: skipped (no default model)")
            continue
        rgba = render_case(case, model)
        path = write_reference(name, rgba, model, case_source(case.model))
        msg = f"{name}: wrote {path} ({path.stat().st_size / 1024:.0f} KB)"
        if noise:
            m, x, b = measure_noise(case, model)
            msg += (f"; seed-to-seed error mean {m:.4f} / max {x:.3f} / block {b:.5f} "
                    f"(thresholds {case.mean_tol} / {case.max_tol} / {case.block_tol})")
            _, _, b3 = errors(render_case(case, model, directed_scale=1.03), rgba)
            msg += f"; 3 % brighter light: block {b3:.5f}"
        print(msg)


if __name__ == "__main__":
    regenerate(sys.argv[1:] or None)
