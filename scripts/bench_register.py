"""Benchmark of scan registration and bootstrapping (issue 11).

1. The real scan ``../shared/data/scans/james``: registered by each method; median and
   90th-percentile distances scan -> registered inside the face region, and registered ->
   scan over the face region's outer surface (``outer_face_region``: the inner lips,
   nostrils and eye sockets, which no scanner records, left out; the all-vertex figure is
   printed beside it), landmark error of the registered landmark vertices, time; outputs
   (report picture included) in ``OUT/james_<method>/``.
2. Synthetic bootstrapping: ``--n`` scans of random faces of the default model (first
   ``--k`` shape components), each re-meshed by a cylindrical scan (own vertex count,
   shuffled order), with radius noise, noisy landmarks and a random frame; registered to
   the default model (all its components in the model fit; ``--from-mean``: to its mean
   face alone) and bootstrapped for ``--rounds`` rounds; vertex error against
   the truth, and the subspace angles between the rebuilt model's K components and the
   generating ones (scipy.linalg.subspace_angles).

Prints the figures and writes ``OUT/bench_register.json``.

    python scripts/bench_register.py --out out/bench_register
    python scripts/bench_register.py --skip-james --n 20 --k 5 --method flow
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import warnings
from pathlib import Path

import numpy as np

import benchkit
from mitsuface.data import load_default_model
from mitsuface.model.morphable import FaceCoefficients
from mitsuface.scans.bootstrap import bootstrap_model
from mitsuface.scans.register import FitSettings, RegistrationSettings, face_region

JAMES = benchkit.JAMES_DIR


def bench_james(model, methods, out: Path) -> dict:
    from mitsuface.scans.outputs import register_file

    res = {}
    for method in methods:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reg, files = register_file(JAMES / "james.obj", JAMES / "james.ljson", out / f"james_{method}", model,
                                       settings=RegistrationSettings(method=method))
        m = reg.metrics
        m["wall_s"] = round(time.perf_counter() - t0, 2)
        res[method] = m
        r, s = m["registered"]["reg_to_scan"], m["registered"]["scan_to_reg"]
        o = m["registered"]["reg_to_scan_outer"]
        lm = m["landmark_error_mm"]
        print(f"james [{method}]: scan->registered median {s['median']:.3f} mm p90 {s['p90']:.3f} mm "
              f"({s['count']} scan vertices); registered->scan median {o['median']:.3f} mm p90 {o['p90']:.3f} mm "
              f"({o['count']} outer-surface vertices; all {r['count']} face-region vertices, inner lips, nostrils "
              f"and eye sockets included: median {r['median']:.3f} p90 {r['p90']:.3f}); landmarks mean {lm['registered_mean']:.2f} mm (inner "
              f"{lm['registered_inner_mean']:.2f}, jaw {lm['registered_jaw_mean']:.2f}; model fit "
              f"{lm['model_fit_mean']:.2f}); {m['times_s']['total_s']:.1f} s registration, {m['wall_s']:.1f} s "
              f"with reading and writing -> {files['report.png']}", flush=True)
    return res


def bench_bootstrap(model, n: int, k: int, rounds: int, method: str, seed: int, from_mean: bool) -> dict:
    from scipy.linalg import subspace_angles

    from mitsuface.scans.synthetic import scan_grid, synthetic_scan

    rng = np.random.default_rng(seed)
    grid = scan_grid(model, 110, 130)
    syn = []
    for _ in range(n):
        shape = np.zeros(model.shape.n_components, np.float32)
        shape[:k] = rng.normal(size=k)
        c = FaceCoefficients(shape, np.zeros(model.color.n_components, np.float32),
                             np.zeros(model.n_expressions, np.float32))
        syn.append(synthetic_scan(model, c, rng, grid=grid))
    reference = (dataclasses.replace(model, shape=model.shape.truncated(0), attributes=(),
                                     metadata={**model.metadata, "id": ""}) if from_mean else model)
    region = face_region(model)
    settings = RegistrationSettings(method=method, texture_size=0, fit=FitSettings(expressions=False))
    t0 = time.perf_counter()
    built, results = bootstrap_model(reference, [s.scan for s in syn], [s.landmarks for s in syn], rounds=rounds,
                                     n_components=k, settings=settings,
                                     progress=lambda st, f: print(f"  {st} {f:4.0%} {time.perf_counter() - t0:6.0f} s",
                                                                  flush=True) if f == 1 else None)
    elapsed = time.perf_counter() - t0
    errs, starts = [], []
    for r, s in zip(results, syn):
        e = np.linalg.norm(r.vertices_in_scan() - s.truth, axis=1)[region]
        st = np.linalg.norm(s.to_scan.apply(model.shape.mean.reshape(-1, 3)) - s.truth, axis=1)[region]
        errs.append(float(np.median(e)))
        starts.append(float(np.median(st)))
    B, G = built.shape.basis[:, :k], model.shape.basis[:, :k]
    ang = np.rad2deg(subspace_angles(B, G))
    fr = np.asarray(region)
    ang_face = np.rad2deg(subspace_angles(B.reshape(-1, 3, k)[fr].reshape(-1, k), G.reshape(-1, 3, k)[fr].reshape(-1, k)))
    std_ratio = (built.shape.std[:k] / model.shape.std[:k]).tolist()
    out = {"n": n, "k": k, "rounds": rounds, "method": method,
           "reference": "mean face only" if from_mean else f"the default model ({model.shape.n_components} components)", "scan_vertices": [s.scan.n_vertices for s in syn],
           "vertex_error_median_mm_per_scan": errs, "vertex_error_median_mm": float(np.median(errs)),
           "mean_face_error_median_mm": float(np.median(starts)), "subspace_angles_deg": ang.tolist(),
           "subspace_angles_face_region_deg": ang_face.tolist(), "std_ratio_rebuilt_over_generating": std_ratio,
           "seconds": round(elapsed, 1), "seconds_per_registration": round(elapsed / (n * (rounds + 1)), 2)}
    print(f"bootstrap [{out['reference']}, {method}, {n} scans, {k} components, {rounds} rounds]: vertex error vs truth median "
          f"{out['vertex_error_median_mm']:.3f} mm (per scan {min(errs):.2f}..{max(errs):.2f}; mean face "
          f"{out['mean_face_error_median_mm']:.2f} mm); subspace angles {np.round(ang, 1).tolist()} deg "
          f"(face region {np.round(ang_face, 1).tolist()}); std ratio {np.round(std_ratio, 2).tolist()}; "
          f"{elapsed:.0f} s", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/bench_register")
    ap.add_argument("--james-methods", nargs="+", default=["nicp", "flow"])
    ap.add_argument("--skip-james", action="store_true")
    ap.add_argument("--skip-synthetic", action="store_true")
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--method", default="flow", help="refinement used for the synthetic bootstrapping")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--from-mean", action="store_true",
                    help="bootstrap from the mean face alone (no components) instead of the full default model")
    args = ap.parse_args(argv)
    if not args.skip_synthetic and args.k > args.n - 1:
        ap.error(f"--k {args.k} needs --n of at least {args.k + 1}: a model rebuilt from n scans has at most "
                 f"n - 1 components (found --n {args.n})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = load_default_model()
    result = {"model_id": model.id, "run": benchkit.run_header()}
    if not args.skip_james:
        if not JAMES.is_dir():
            print(f"skipping james: {JAMES} is absent")
        else:
            result["james"] = bench_james(model, args.james_methods, out)
    if not args.skip_synthetic:
        result["bootstrap"] = bench_bootstrap(model, args.n, args.k, args.rounds, args.method, args.seed,
                                             args.from_mean)
    print(benchkit.write_result(out / "bench_register.json", result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
