"""Shared fixtures: the Mitsuba variant, a tiny seeded morphable model, the location of ../shared data.

Tests marked ``slow`` (whole fits, command lines that fit, registrations) still run in CI
and in the README's test command; ``-m "not slow"`` leaves them out for a quick check.
"""
from __future__ import annotations

import os as _os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_v, "1")  # small eigenproblems are slower threaded (measured: 1 s vs 0.01 s)

import os
from pathlib import Path

import numpy as np
import pytest

from mitsuface.model import IBUG68_NAMES, Blendshapes, MorphableModel, PcaModel, segmentation_from_centres

SHARED = Path(os.environ.get("MITSUFACE_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
SHARED_DATA = SHARED / "data"


QUICK_COARSE_STAGE = """
[[stage]]
name = "coarse"
iterations = 6
resolution = 48
spp = 1
free = ["shape", "expression", "rotation", "translation", "ambient", "directed", "gains"]
n_shape = 5
"""
"""A one-stage schedule (TOML) for fast CLI fits in tests."""


def shared_file(rel: str) -> Path:
    """A file under ../shared/data, or skip the test saying why."""
    p = SHARED_DATA / rel
    if not p.exists():
        pytest.skip(f"needs {p} (the project's shared data folder is absent on this checkout)")
    return p


def run_cli(*args, check=True):
    """``python -m mitsuface.cli ARGS`` in a child process; raises unless it exits 0 (with ``check``)."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "mitsuface.cli", *map(str, args)], capture_output=True, text=True,
                       timeout=600)
    if check and r.returncode != 0:
        raise AssertionError(f"mitsuface {' '.join(map(str, args))} failed ({r.returncode}):\n{r.stderr}")
    return r


def make_grid_face(nx: int = 12, ny: int = 14, seed: int = 0, k_shape: int = 6, k_color: int = 4,
                   k_expr: int = 3) -> MorphableModel:
    """A small seeded model: a bulged height field ~ a face, 150 x 200 mm, facing +z."""
    rng = np.random.default_rng(seed)
    xs = np.linspace(-75, 75, nx)
    ys = np.linspace(-100, 100, ny)
    X, Y = np.meshgrid(xs, ys)
    Z = 60.0 * np.exp(-(X**2 / 4000 + Y**2 / 8000))
    V = np.stack([X, Y, Z], -1).reshape(-1, 3).astype(np.float32)
    n = V.shape[0]
    tris = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a = j * nx + i
            tris += [[a, a + 1, a + nx + 1], [a, a + nx + 1, a + nx]]
    tris = np.array(tris, np.int32)

    def smooth_basis(k):
        B = []
        for c in range(k):
            fx, fy = rng.uniform(0.5, 2.5, 2)
            ph = rng.uniform(0, 2 * np.pi, 3)
            f = np.stack([np.sin(fx * X / 50 + ph[d]) * np.cos(fy * Y / 60 + ph[(d + 1) % 3]) for d in range(3)], -1)
            B.append(f.reshape(-1))
        B = np.array(B).T
        q, _ = np.linalg.qr(B)
        return q.astype(np.float32)

    shape = PcaModel(V.reshape(-1), smooth_basis(k_shape), np.linspace(8, 2, k_shape) * np.sqrt(3 * n) / 10)
    col_mean = np.tile(np.array([0.55, 0.38, 0.30], np.float32), n)
    color = PcaModel(col_mean, smooth_basis(k_color), np.linspace(0.05, 0.01, k_color) * np.sqrt(3 * n) / 4)
    deltas = smooth_basis(k_expr) * 60.0
    expr = Blendshapes(tuple(f"expr{i}" for i in range(k_expr)), deltas)
    lm_idx = rng.choice(n, 68, replace=False).astype(np.int32)
    seg = segmentation_from_centres(V, {"eyes": np.array([[-30, 30, 40], [30, 30, 40]]),
                                        "nose": np.array([[0, 0, 60]]),
                                        "mouth": np.array([[0, -40, 45]])},
                                    radius_mm={"eyes": 18, "nose": 15, "mouth": 18}, transition_mm=15)
    return MorphableModel(shape=shape, color=color, triangles=tris, expressions=expr,
                          landmark_names=IBUG68_NAMES, landmark_vertices=lm_idx, segments=seg,
                          metadata={"name": "tiny-grid", "units": "mm", "licence": "test fixture"})


@pytest.fixture(scope="session")
def variant() -> str:
    """The Mitsuba variant every rendering test runs under, chosen once per session:
    ``llvm_ad_rgb`` (the CPU variant CI has) unless ``MITSUFACE_TEST_VARIANT`` names another
    (e.g. ``cuda`` on a machine with a GPU).  Importing mitsuface selects none by itself."""
    from mitsuface.render import choose_variant

    return choose_variant(os.environ.get("MITSUFACE_TEST_VARIANT", "llvm"))


@pytest.fixture(scope="session")
def tiny_model() -> MorphableModel:
    return make_grid_face()
