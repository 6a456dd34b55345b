#!/usr/bin/env python
"""Benchmark and sanity-check the default model.

Reports (and writes as JSON):

* ``instance_ms``: median time of one full instance — vertices (shape + expressions) and
  clipped colours — with *all* shape, colour and expression components non-zero
  (target <= 2 ms);
* ``segmented_instance_ms``: the same with one coefficient row per segment;
* ``load_ms``: median time of ``load_model`` on the shipped file (float16 bases, QR
  re-orthonormalisation included), and ``file_mb``;
* ``pca_rebuild``: sample faces from the default shape prior, rebuild a PCA with
  ``pca_from_data`` and compare: relative errors of the top-10 standard deviations
  (must be within 10 %) and the principal angles between the top-10 subspaces.

BLAS threads: one instance is a few matrix-vector products of ~27k x 56 floats (~0.1-0.3
ms each).  Multi-threaded OpenBLAS gains nothing there and, on a busy machine, loses a lot
(measured here on a loaded 2-core VM: 16 ms instead of 0.2 ms per product, threads waiting
for each other).  The benchmark therefore pins BLAS to ``--blas-threads`` (default 1) by
setting ``OPENBLAS_NUM_THREADS``/``OMP_NUM_THREADS``/``MKL_NUM_THREADS`` before numpy is
imported, and records the setting; ``--blas-threads 0`` leaves the environment alone.

Usage::

    .venv/bin/python scripts/bench_model.py [--json out/bench_model.json] [--repeats 300]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path


def _blas_threads_from_argv(argv) -> str:
    for i, a in enumerate(argv):
        if a == "--blas-threads" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--blas-threads="):
            return a.split("=", 1)[1]
    return "1"


_BLAS_THREADS = _blas_threads_from_argv(sys.argv[1:])
if _BLAS_THREADS != "0":  # must happen before numpy is imported
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_var] = _BLAS_THREADS

import numpy as np  # noqa: E402

import benchkit  # noqa: E402
from mitsuface.data import default_model_path  # noqa: E402
from mitsuface.io.model_file import load_model  # noqa: E402
from mitsuface.model import FaceCoefficients, pca_from_data  # noqa: E402

STD_TOLERANCE = 0.10


def _median_ms(fn, repeats: int, warmup: int = 5) -> tuple[float, float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times), float(np.percentile(times, 90))


def pca_rebuild_check(model, n_samples: int, rng: np.random.Generator, top: int = 10) -> dict:
    """Rebuild the shape PCA from prior samples and compare with the model."""
    shape = model.shape
    C = rng.standard_normal((n_samples, shape.n_components)).astype(np.float32)
    data = shape.mean[None, :] + C @ shape.scaled_basis.T
    rebuilt = pca_from_data(data, n_components=shape.n_components)
    k = min(top, shape.n_components)
    rel = np.abs(rebuilt.std[:k] / shape.std[:k] - 1.0)
    cos = np.linalg.svd(rebuilt.basis[:, :k].T.astype(np.float64) @ shape.basis[:, :k].astype(np.float64),
                        compute_uv=False)
    angles = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return {
        "samples": n_samples,
        "components_compared": k,
        "std_relative_error": [round(float(x), 4) for x in rel],
        "std_max_relative_error": round(float(rel.max()), 4),
        "std_within_tolerance": bool(rel.max() <= STD_TOLERANCE),
        "tolerance": STD_TOLERANCE,
        "principal_angles_deg": [round(float(a), 2) for a in angles],
        "max_principal_angle_deg": round(float(angles.max()), 2),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="benchmark the default model")
    ap.add_argument("--json", type=Path, default=benchkit.OUT / "bench_model.json")
    ap.add_argument("--model", type=Path, default=None, help="model file (default: the shipped one)")
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--rebuild-samples", type=int, default=1000,
                    help="faces sampled for the PCA rebuild (std sampling error ~ 1/sqrt(2 n): "
                         "2 %% at 1000, 3.5 %% at 400)")
    ap.add_argument("--blas-threads", default="1",
                    help="BLAS threads (set before numpy is imported); 0: leave the environment alone")
    args = ap.parse_args(argv)
    path = args.model or default_model_path()

    load_ms, _ = _median_ms(lambda: load_model(path), repeats=5, warmup=1)
    model = load_model(path)
    rng = np.random.default_rng(0)
    c = FaceCoefficients(rng.standard_normal(model.shape.n_components),
                         rng.standard_normal(model.color.n_components),
                         rng.uniform(0, 0.3, model.n_expressions))

    def instance():
        model.vertices(c)
        model.colors(c)

    inst_ms, inst_p90 = _median_ms(instance, args.repeats)
    seg_ms = seg_p90 = None
    if model.segments is not None:
        s = model.segments.n_segments
        cs = FaceCoefficients(rng.standard_normal((s, model.shape.n_components)),
                              rng.standard_normal((s, model.color.n_components)), c.expression)

        def seg_instance():
            model.vertices(cs)
            model.colors(cs)

        seg_ms, seg_p90 = _median_ms(seg_instance, args.repeats)
    rebuild = pca_rebuild_check(model, args.rebuild_samples, np.random.default_rng(1))
    run = benchkit.run_header()
    result = {
        "model": str(path),
        "model_id": model.id,
        "file_mb": round(path.stat().st_size / 2**20, 3),
        "vertices": model.n_vertices,
        "triangles": int(model.triangles.shape[0]),
        "shape_components": model.shape.n_components,
        "color_components": model.color.n_components,
        "expressions": model.n_expressions,
        "segments": model.segments.n_segments if model.segments else 0,
        "load_ms": round(load_ms, 2),
        "instance_ms": round(inst_ms, 3),
        "instance_p90_ms": round(inst_p90, 3),
        "instance_target_ms": 2.0,
        "instance_within_target": bool(inst_ms <= 2.0),
        "segmented_instance_ms": None if seg_ms is None else round(seg_ms, 3),
        "segmented_instance_p90_ms": None if seg_p90 is None else round(seg_p90, 3),
        "pca_rebuild": rebuild,
        "repeats": args.repeats,
        "blas_threads": (os.environ.get("OPENBLAS_NUM_THREADS", "default") if args.blas_threads == "0"
                         else args.blas_threads),
        "machine": {k: run[k] for k in ("python", "numpy", "processor", "cpus", "load_average")},
        "run": run,
    }
    print(json.dumps(result, indent=2))
    benchkit.write_result(args.json, result, indent=2)
    return 0 if rebuild["std_within_tolerance"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
