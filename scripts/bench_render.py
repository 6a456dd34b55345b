"""Timing benchmark of the differentiable face renderer (one fitting iteration).

For each configuration (model, renderer/integrator, resolution, spp) a fresh process
builds a :class:`~mitsuface.render.face_renderer.FaceRenderer` and measures

* **fwd** -- forward render (``render`` under ``dr.suspend_grad``, image evaluated);
* **fwd+bwd** -- one fitting iteration: render, ``E_I = mean |I - T|^2``, ``dr.backward``,
  ``mi.ad.Adam.step()`` over every latent variable (shape, colour, expression, pose,
  focal, lights, colour transform), variables evaluated;
* **first** -- the first fwd+bwd iteration of the process (kernel compilation; Dr.Jit's
  on-disk kernel cache makes this faster after the first run on a machine);
* **update / bvh** -- ``FaceRenderer.update`` (model evaluation + ``params.update()``)
  and ``params.update()`` alone after new vertex positions (Embree BVH + normals);
* **kernels** -- kernels compiled (or loaded from the disk cache) in a steady-state
  fwd+bwd iteration (target 0) and kernels launched per iteration;
* **rss** -- the process's peak resident memory (``getrusage`` maxrss);
* **cpu** -- the CPU time of a fwd+bwd iteration over all threads: less disturbed by
  other processes than the wall time; on an otherwise idle 2-core machine the wall time
  is roughly cpu / 2 for the parallel parts (renders) plus the serial ones.

Times are medians over ``--iterations`` iterations after ``--warmup`` warm-up ones,
with ``dr.sync_thread()`` before each clock reading.  The machine's other load changes
them by +-30 % (see shared/docs/MITSUBA_FACTS.md).

Usage::

    .venv/bin/python scripts/bench_render.py --quick            # 256^2, 4 spp, direct + phong
    .venv/bin/python scripts/bench_render.py                    # 128/256/512 x 1/4/16 spp x direct/prb/phong
    .venv/bin/python scripts/bench_render.py --res 256 --spp 4 16 --integrators direct prb --json out/b.json

The default model (``mitsuface/data/ict_face_model.npz``) is used when it exists,
otherwise the tiny test model (``--model tiny`` forces it); the table says which.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import benchkit

RESOLUTIONS = (128, 256, 512)
SPPS = (1, 4, 16)
INTEGRATORS = ("direct", "prb", "phong")
FOCAL_AT_256 = 700.0
TARGET_MS = 100.0  # the goal for fwd+bwd at 256^2, 4 spp, direct


# --------------------------------------------------------------- one config
def load_model(kind: str):
    if kind == "default":
        from mitsuface.data import default_model_path, load_default_model

        if default_model_path().is_file():
            return load_default_model(), "default"
        kind = "tiny"
    import importlib.util

    # the tests' tiny model (tests/ is no package: its conftest is loaded by its path)
    spec = importlib.util.spec_from_file_location("bench_render_conftest", benchkit.ROOT / "tests" / "conftest.py")
    conftest = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(conftest)
    return conftest.make_grid_face(), "tiny (default model missing)" if kind != "tiny-forced" else "tiny"


def _sync():
    import drjit as dr

    dr.sync_thread()
    return time.perf_counter()


def _cpu():
    """CPU seconds of this process, all threads (Dr.Jit's workers included)."""
    import drjit as dr

    dr.sync_thread()
    return time.process_time()


def time_forward(r, opt, keys, n: int) -> tuple[list, list]:
    """Wall and CPU seconds of ``n`` forward renders (no gradients, image evaluated)."""
    import drjit as dr

    fwd, fwd_cpu = [], []
    for it in range(n):
        c0 = _cpu()
        t0 = _sync()
        with dr.suspend_grad():
            img = r.render({k: opt[k] for k in keys}, seed=it + 1)
            dr.eval(img.rgb)
        fwd.append(_sync() - t0)
        fwd_cpu.append(_cpu() - c0)
    return fwd, fwd_cpu


def time_fwd_bwd(r, opt, keys, T, n: int):
    """Wall and CPU seconds, kernels compiled and launched of ``n`` fitting iterations
    (render, E_I, backward, Adam step), and the last loss."""
    import drjit as dr

    dr.set_flag(dr.JitFlag.KernelHistory, True)
    both, both_cpu, compiled, launched = [], [], [], []
    for it in range(n):
        dr.kernel_history()  # clear
        c0 = _cpu()
        t0 = _sync()
        img = r.render({k: opt[k] for k in keys}, seed=it + 100)
        loss = dr.mean(dr.squared_norm(img.rgb - T))
        dr.backward(loss)
        opt.step()
        dr.eval([opt[k] for k in keys])
        both.append(_sync() - t0)
        both_cpu.append(_cpu() - c0)
        hist = [h for h in dr.kernel_history() if h.get("type") == dr.KernelType.JIT]
        compiled.append(sum(1 for h in hist if not h.get("cache_hit") or h.get("cache_disk")))
        launched.append(len(hist))
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    return both, both_cpu, compiled, launched, loss


def time_update(r, opt, keys, n: int) -> tuple[list, list]:
    """Seconds of ``n`` scene updates (model evaluation + ``params.update()``) and of ``n``
    ``params.update()`` alone after new vertex positions."""
    import drjit as dr
    import mitsuba as mi

    upd, bvh = [], []
    with dr.suspend_grad():
        v = {k: dr.detach(opt[k]) for k in keys}
        for it in range(n):
            t0 = _sync()
            r.update(v)
            upd.append(_sync() - t0)
        pos_key = "face.vertex_positions"
        P = mi.Float(r.params[pos_key])
        zero = dr.opaque(mi.Float, 0.0)  # (P + 0.0 would be folded into P by Dr.Jit)
        for it in range(n):
            r.params[pos_key] = P + zero  # a new array: marks the positions changed -> BVH rebuild
            dr.eval(r.params[pos_key])
            t0 = _sync()
            r.params.update()
            bvh.append(_sync() - t0)
    return upd, bvh


def run_one(cfg: dict) -> dict:
    """Measure one configuration in this process; returns a result dict."""
    from mitsuface.render import choose_variant

    variant = choose_variant("llvm")
    import mitsuba as mi

    from mitsuface.params import Camera, Illumination, Pose, RenderParameters
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    model, model_name = load_model(cfg["model"])
    res, spp, integ = cfg["res"], cfg["spp"], cfg["integrator"]
    cam = Camera(res, res, FOCAL_AT_256 * res / 256)
    renderer = "phong" if integ == "phong" else "pbr"
    r = FaceRenderer(model, cam, RenderSettings(renderer=renderer, integrator="direct" if integ == "phong" else integ,
                                                spp=spp))
    p = RenderParameters(camera=cam, pose=Pose(azimuth_rad=0.2, translation_mm=(0.0, 0.0, -1000.0 * 256 / 256)),
                         illumination=Illumination((0.4,) * 3, (2.0,) * 3, 0.5, 0.3))
    r.set_material(p)
    # target: the face turned a little further, another seed
    tgt_rgb, _ = r.render_numpy(p.replace(pose=Pose(azimuth_rad=0.25, translation_mm=(0.0, 0.0, -1000.0))),
                                seed=999)
    T = mi.Array3f(*[mi.Float(tgt_rgb[..., c].reshape(-1)) for c in range(3)])
    opt = mi.ad.Adam(lr=1e-3, params=r.variables(p))
    keys = list(opt.keys())
    n_warm, n_it = cfg["warmup"], cfg["iterations"]
    fwd, fwd_cpu = time_forward(r, opt, keys, n_warm + n_it)
    both, both_cpu, compiled, launched, loss = time_fwd_bwd(r, opt, keys, T, n_warm + n_it)
    upd, bvh = time_update(r, opt, keys, n_warm + n_it)

    def med(xs):
        return 1e3 * statistics.median(xs[n_warm:])

    loop = measure_loop(model, renderer, p, tgt_rgb, cfg) if cfg.get("loop") else {}

    return {
        "model": model_name, "n_vertices": int(model.n_vertices), "variant": variant,
        "integrator": integ, "res": res, "spp": spp,
        "fwd_ms": med(fwd), "fwd_bwd_ms": med(both), "fwd_cpu_ms": med(fwd_cpu), "fwd_bwd_cpu_ms": med(both_cpu), "first_fwd_s": fwd[0], "first_fwd_bwd_s": both[0],
        "update_ms": med(upd), "params_update_ms": med(bvh),
        "kernels_compiled_per_iter": max(compiled[n_warm:]), "kernels_compiled_first": compiled[0],
        "kernels_compiled_iter1": compiled[1] if len(compiled) > 1 else None,
        "kernels_launched_per_iter": int(statistics.median(launched[n_warm:])),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "loss": float(loss.numpy().item() if hasattr(loss, "numpy") else loss),
        **loop,
    }


def measure_loop(model, renderer: str, p, tgt_rgb, cfg: dict) -> dict:
    """The real fitting iteration (:func:`mitsuface.fit.loop.fit`, frozen unless
    ``MITSUFACE_FREEZE=0``, with its level of detail) on the same target: one stage
    freeing shape, expression, pose, colour and lights ("geometry": the BVH is rebuilt every
    iteration), one freeing colour and lights only ("appearance": the light and segment
    stages).  The energies are read every iteration here (``FLUSH_EVERY = 1``, a sync per
    iteration that the fit itself does every 10), so that the time between two callbacks is
    one iteration's wall time; the median over the iterations after the first
    ``warmup + 3`` (tracing, recording) is reported, and the kernels compiled after them."""
    import drjit as dr

    from mitsuface.fit import loop as optimize
    from mitsuface.fit.loop import FitTarget, fit
    from mitsuface.fit.schedule import Schedule, Stage

    geo = ("shape", "expression", "rotation", "translation", "color", "ambient", "directed", "light", "offsets")
    out = {}
    tgt = FitTarget(tgt_rgb, None, p.camera)
    skip = cfg["warmup"] + 3
    flush = optimize.FLUSH_EVERY
    optimize.FLUSH_EVERY = 1
    try:
        for label, free in (("geometry", geo), ("appearance", ("color", "ambient", "directed", "light", "offsets"))):
            st = Stage(label, iterations=skip + cfg["loop_iterations"], resolution=cfg["res"], spp=cfg["spp"],
                       free=free, n_shape=10, n_color=5, n_expression=12, landmarks=False)
            stamps, compiled = [], []

            def cb(ev):
                stamps.append(time.perf_counter())
                if ev.iteration == skip - 1:
                    dr.set_flag(dr.JitFlag.KernelHistory, True)
                    dr.kernel_history()
                elif ev.iteration >= skip:
                    hist = [h for h in dr.kernel_history() if h.get("type") == dr.KernelType.JIT]
                    compiled.append(sum(1 for h in hist if not h.get("cache_hit") or h.get("cache_disk")))

            res = fit(model, [tgt], [p], Schedule((st,)), renderer=renderer, seed=5, callback=cb)
            dr.set_flag(dr.JitFlag.KernelHistory, False)
            dt = np.diff(stamps)[skip:]
            out[f"loop_{label}_ms"] = 1e3 * float(np.median(dt))
            out[f"loop_{label}_compiled_per_iter"] = max(compiled) if compiled else 0
            out[f"loop_{label}_traces"] = res.traces
    finally:
        optimize.FLUSH_EVERY = flush
    return out


# ------------------------------------------------------------------ driver
def run_isolated(cfg: dict, timeout: float) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_one", json.dumps(cfg)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {**cfg, "error": f"timed out after {timeout:.0f} s"}
    for line in reversed(out.stdout.splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return {**cfg, "error": (out.stderr.strip().splitlines() or ["no output"])[-1]}


def print_table(rows: list[dict]) -> None:
    head = (f"{'integrator':10s} {'res':>4s} {'spp':>3s} {'fwd ms':>8s} {'fwd+bwd ms':>10s} {'cpu ms':>8s} {'1st s':>6s} "
            f"{'update ms':>9s} {'bvh ms':>7s} {'compiled/it':>11s} {'launched/it':>11s} {'rss MB':>7s}")
    print(head)
    print("-" * len(head))
    for r in rows:
        if "error" in r:
            print(f"{r['integrator']:10s} {r['res']:4d} {r['spp']:3d}  ERROR: {r['error']}")
            continue
        print(f"{r['integrator']:10s} {r['res']:4d} {r['spp']:3d} {r['fwd_ms']:8.1f} {r['fwd_bwd_ms']:10.1f} "
              f"{r['fwd_bwd_cpu_ms']:8.1f} "
              f"{r['first_fwd_bwd_s']:6.2f} {r['update_ms']:9.1f} {r['params_update_ms']:7.1f} "
              f"{r['kernels_compiled_per_iter']:11d} {r['kernels_launched_per_iter']:11d} {r['peak_rss_mb']:7.0f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="only 256^2, 4 spp, direct and phong")
    ap.add_argument("--res", type=int, nargs="+", default=list(RESOLUTIONS))
    ap.add_argument("--spp", type=int, nargs="+", default=list(SPPS))
    ap.add_argument("--integrators", nargs="+", default=list(INTEGRATORS),
                    choices=["direct", "prb", "path", "direct_projective", "phong"])
    ap.add_argument("--model", choices=["default", "tiny"], default="default")
    ap.add_argument("--iterations", type=int, default=5, help="timed iterations (after the warm-up)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per configuration")
    ap.add_argument("--json", default=str(benchkit.OUT / "bench_render.json"))
    ap.add_argument("--loop", action="store_true",
                    help="also time the real (frozen) fitting iteration, see measure_loop()")
    ap.add_argument("--loop-iterations", type=int, default=30)
    ap.add_argument("--_one", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a._one:
        print(json.dumps(run_one(json.loads(a._one))))
        return 0
    if a.quick:
        a.res, a.spp, a.integrators = [256], [4], ["direct", "phong"]
    model = "tiny-forced" if a.model == "tiny" else "default"
    load_before = list(os.getloadavg())
    rows = []
    for integ in a.integrators:
        for res in a.res:
            for spp in a.spp:
                cfg = {"model": model, "integrator": integ, "res": res, "spp": spp,
                       "iterations": a.iterations, "warmup": a.warmup, "loop": a.loop,
                       "loop_iterations": a.loop_iterations}
                rows.append(run_isolated(cfg, a.timeout))
                r = rows[-1]
                if "error" not in r:
                    print(f"  {integ} {res} {spp}: fwd+bwd {r['fwd_bwd_ms']:.1f} ms", file=sys.stderr)
    ok = [r for r in rows if "error" not in r]
    print(f"model: {ok[0]['model'] if ok else '?'} ({ok[0]['n_vertices'] if ok else '?'} vertices), "
          f"variant {ok[0]['variant'] if ok else '?'}, {os.cpu_count()} cores, "
          f"median of {a.iterations} iterations after {a.warmup} warm-up; load average "
          f"{load_before[0]:.1f} before, {os.getloadavg()[0]:.1f} after (other processes slow it down)")
    print_table(rows)
    looped = [r for r in ok if "loop_geometry_ms" in r]
    if looped:
        print("\nthe fitting iteration of mitsuface.fit.loop (frozen unless MITSUFACE_FREEZE=0), ms per iteration:")
        print(f"{'integrator':10s} {'res':>4s} {'spp':>3s} {'geometry':>9s} {'appearance':>10s} {'compiled/it':>11s} {'traces':>6s}")
        for r in looped:
            print(f"{r['integrator']:10s} {r['res']:4d} {r['spp']:3d} {r['loop_geometry_ms']:9.1f} "
                  f"{r['loop_appearance_ms']:10.1f} {max(r['loop_geometry_compiled_per_iter'], r['loop_appearance_compiled_per_iter']):11.2f} "
                  f"{r['loop_geometry_traces']:6d}")
    goal = [r for r in ok if r["integrator"] == "direct" and r["res"] == 256 and r["spp"] == 4]
    if goal:
        g = goal[0]
        print(f"\ngoal: fwd+bwd at 256^2, 4 spp, direct <= {TARGET_MS:.0f} ms: {g['fwd_bwd_ms']:.1f} ms "
              f"({'met' if g['fwd_bwd_ms'] <= TARGET_MS else 'missed'}); of which update (model + BVH) "
              f"{g['update_ms']:.1f} ms, params.update() alone {g['params_update_ms']:.1f} ms")
    run = benchkit.run_header()
    out = benchkit.write_result(a.json, {
        "machine": {"platform": run["platform"], "cpus": run["cpus"], "python": run["python"],
                    "load_average_before": load_before, "load_average_after": list(os.getloadavg())},
        "settings": {"iterations": a.iterations, "warmup": a.warmup}, "results": rows, "run": run})
    print(f"wrote {out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
