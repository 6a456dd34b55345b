"""Recovery benchmark of the photo fit on synthetic faces with known parameters.

Each face is drawn from the default model's prior (shape, colour, a sparse expression),
posed at random (yaw uniform within +-45 degrees, small pitch and roll), lit by a random
directed light plus ambient, given a random colour transform, and rendered at 256x256
with the physically based path tracer (``RenderSettings(renderer="pbr",
integrator="path", spp=64)``).  Its 68 iBUG landmarks (the model's ``ibug68`` vertices
projected with :func:`mitsuface.params.project_points`) get 2 px Gaussian noise.  The
image and the noisy landmarks go through the ordinary pipeline,
``fit_photos(model, [Photo(image, landmarks, name)], renderer=..., schedule=...)``, and
the result is compared with the truth:

* **shape error** -- per-vertex Euclidean distance (mm, model frame, shape + expression)
  between the fitted and the true mesh, for the landmark-only fit (``pf.initial[0]``),
  after the photometric stages (``pf.result.params[0]``) and for the mean face (reference);
  per face its mean and 90th percentile over all vertices, and its mean over the face
  proper (``face_vertices``: inside the jaw line and raised brows, no ears/scalp/neck);
* **colour error** -- mean absolute per-vertex linear RGB albedo error, mean face vs fit
  (also after the best gain per channel, since albedo x light intensity is ambiguous);
* **landmark error** -- mean distance (px) of the projected fitted landmark vertices from
  the noise-free true landmarks;
* **image error** -- PSNR (peak 1, linear RGB) over the face region (pixels where the true
  render's alpha == 1) between a final render of the fitted parameters with the same path
  tracer (another seed) and the target; ``psnr_facemask`` only inside the landmark face
  mask that E_I sees (``face_region_mask``); ``psnr_ceiling`` the same PSNR for the *true*
  parameters re-rendered with another seed (the Monte Carlo noise floor); for Phong fits
  also ``psnr_own_renderer`` (fitted parameters rendered with the Phong renderer);
* **time** -- wall-clock seconds of ``fit_photos`` (the machine may be shared: compare
  times only within one run).

Summaries are medians and 90th percentiles over faces.  Face i uses seed
``1000 * --seed + i`` for everything drawn; the fit itself is not bitwise reproducible
(parallel reductions in Dr.Jit), so repeated runs differ slightly.

Usage::

    .venv/bin/python scripts/bench_fit.py --quick                       # 3 faces, 0.3x schedule
    .venv/bin/python scripts/bench_fit.py --renderer both --n 20 --json out/bench_fit.json
    .venv/bin/python scripts/bench_fit.py --quick --renderer pbr --set fine.iterations=0
    .venv/bin/python scripts/bench_fit.py --quick --schedule my.toml --per-stage

``--set STAGE.KEY=VALUE`` changes one field of the schedule (STAGE a stage name or ``*``;
KEY a :class:`~mitsuface.fit.schedule.Stage` field, ``weights.FIELD``,
``weights.sigma_rho.VAR``, ``lr.VAR``, or ``free+`` / ``free-`` with comma-separated
variables to add to / remove from ``free``; several ``--set`` allowed).  ``--drop STAGE``
removes a stage.  ``--per-stage`` reports the errors after every stage (from the fit's
``on_stage_end`` callback).  Every face also records each stage's start and best energy
and how often its guarded step backtracked (``stage_energy``); the summary counts the
stages whose energy rose more than 10 % above their start anywhere.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

IMAGE_SIZE = 256
TARGET_SPP = 64
LANDMARK_NOISE_PX = 2.0
MAX_YAW_DEG = 45.0
MAX_PITCH_DEG = 10.0
MAX_ROLL_DEG = 8.0


# ----------------------------------------------------------------------------- faces
def sample_truth(model, seed: int):
    """Random true parameters of one benchmark face (deterministic in ``seed``)."""
    from mitsuface.fit.landmark_fit import default_camera_for_image
    from mitsuface.model.synthesis import random_face
    from mitsuface.params import ColorTransform, Illumination, Pose, RenderParameters

    rng = np.random.default_rng(seed)
    c = random_face(model, rng, expression_scale=0.3)
    c = c.replace(expression=np.clip(c.expression, 0.0, 1.0))
    d2r = math.pi / 180.0
    pose = Pose(azimuth_rad=rng.uniform(-MAX_YAW_DEG, MAX_YAW_DEG) * d2r,
                elevation_rad=rng.uniform(-MAX_PITCH_DEG, MAX_PITCH_DEG) * d2r,
                roll_rad=rng.uniform(-MAX_ROLL_DEG, MAX_ROLL_DEG) * d2r,
                translation_mm=(rng.uniform(-15, 15), rng.uniform(-15, 15), -rng.uniform(430, 500)))
    camera = default_camera_for_image(IMAGE_SIZE, IMAGE_SIZE)
    il = Illumination(ambient_rgb=(rng.uniform(0.15, 0.5),) * 3,
                      directed_rgb=(rng.uniform(1.5, 3.5),) * 3,
                      light_azimuth_rad=rng.uniform(-60, 60) * d2r,
                      light_elevation_rad=rng.uniform(-20, 45) * d2r)
    ct = ColorTransform(gains=tuple(rng.uniform(0.8, 1.2, 3)), offsets=tuple(rng.uniform(-0.02, 0.02, 3)),
                        contrast=float(rng.uniform(0.8, 1.1)))
    truth = RenderParameters(c, pose, camera, il, color_transform=ct, model_id=model.id)
    noise = rng.normal(0.0, LANDMARK_NOISE_PX, (68, 2))
    return truth, noise


def project_landmarks(model, p) -> np.ndarray:
    from mitsuface.params import project_points

    V = model.vertices(p.coefficients)[model.ibug68]
    return project_points(p.pose.transform(V), p.camera)


class Renders:
    """Path-traced (and Phong) final renders at the benchmark size, built once."""

    def __init__(self, model, spp: int):
        from mitsuface.fit.landmark_fit import default_camera_for_image
        from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

        cam = default_camera_for_image(IMAGE_SIZE, IMAGE_SIZE)
        self.path = FaceRenderer(model, cam, RenderSettings(renderer="pbr", integrator="path", spp=spp))
        self.model, self.cam, self.spp = model, cam, spp
        self._seg = None
        self._phong = {}

    def render(self, p, seed: int, renderer: str = "pbr", spp: int | None = None):
        """(rgb, alpha) of ``p`` (per-segment coefficients supported)."""
        from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

        seg = p.coefficients.segmented
        if renderer == "pbr" and not seg:
            r = self.path
        else:
            key = (renderer, seg)
            if key not in self._phong:
                self._phong[key] = FaceRenderer(self.model, self.cam, RenderSettings(
                    renderer=renderer, integrator="path", spp=self.spp, segmented=seg))
            r = self._phong[key]
        return r.render_numpy(p, seed=seed, spp=spp)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    mse = float(np.mean((a[mask] - b[mask]) ** 2))
    return float("inf") if mse == 0 else 10.0 * math.log10(1.0 / mse)


_FACE_VERTICES = {}


def face_vertices(model) -> np.ndarray:
    """Vertices of the face proper (bool, n): on the mean face, inside the polygon of the jaw
    landmarks closed over the brows raised by 25 % of the face height (seen from the front,
    the region ``face_region_mask`` lets into E_I), and in front of the jaw-line
    landmarks (no ears, scalp, neck or back)."""
    if model.id not in _FACE_VERTICES:
        V = model.shape.mean.reshape(-1, 3).astype(np.float64)
        lm = V[model.ibug68]
        brows = lm[17:27][::-1].copy()
        face_h = lm[27, 1] - lm[8, 1]
        brows[:, 1] += 0.25 * face_h
        poly = np.vstack([lm[0:17, :2], brows[:, :2]])
        from mitsuface.model.geometry import inside_polygon

        inside = inside_polygon(V[:, :2], poly)
        _FACE_VERTICES[model.id] = inside & (V[:, 2] > lm[[0, 16], 2].min())
    return _FACE_VERTICES[model.id]


def vertex_errors(model, coeffs, truth_V) -> np.ndarray:
    return np.linalg.norm(model.vertices(coeffs).astype(np.float64) - truth_V, axis=1)


# ---------------------------------------------------------------------------- schedule
def _parse_value(s: str):
    low = s.lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    for conv in (int, float):
        try:
            return conv(s)
        except ValueError:
            pass
    if "," in s or s.startswith("["):
        return tuple(x.strip() for x in s.strip("[]").split(",") if x.strip())
    return s


def apply_overrides(schedule, sets: list[str], drops: list[str]):
    """``--set STAGE.KEY=VALUE`` / ``--drop STAGE`` edits of a schedule (see the module doc)."""
    from mitsuface.fit.schedule import Schedule

    stages = [s for s in schedule.stages if s.name not in set(drops)]
    for item in sets:
        lhs, _, rhs = item.partition("=")
        if not rhs:
            raise SystemExit(f"--set {item!r}: expected STAGE.KEY=VALUE")
        name, _, key = lhs.partition(".")
        value = _parse_value(rhs)
        hit = False
        for i, st in enumerate(stages):
            if name not in ("*", st.name):
                continue
            hit = True
            if key.startswith("lr."):
                lr = dict(st.learning_rates)
                lr[key[3:]] = float(value)
                stages[i] = dataclasses.replace(st, learning_rates=lr)
            elif key.startswith("weights.sigma_rho."):
                sr = dict(st.weights.sigma_rho)
                sr[key.split(".", 2)[2]] = float(value)
                stages[i] = dataclasses.replace(st, weights=dataclasses.replace(st.weights, sigma_rho=sr))
            elif key.startswith("weights."):
                stages[i] = dataclasses.replace(st, weights=dataclasses.replace(st.weights, **{key[8:]: value}))
            elif key == "free+":
                extra = value if isinstance(value, tuple) else (value,)
                stages[i] = dataclasses.replace(st, free=tuple(st.free) + tuple(extra))
            elif key == "free-":
                drop = value if isinstance(value, tuple) else (value,)
                stages[i] = dataclasses.replace(st, free=tuple(k for k in st.free if k not in drop))
            else:
                if key == "free" and not isinstance(value, tuple):
                    value = (value,)
                stages[i] = dataclasses.replace(st, **{key: value})
        if not hit:
            raise SystemExit(f"--set {item!r}: no stage named {name!r} "
                             f"(stages: {', '.join(s.name for s in stages)})")
    return Schedule(tuple(stages))


def make_schedule(args):
    from mitsuface.fit.schedule import default_schedule, load_schedule

    schedule = load_schedule(args.schedule) if args.schedule else default_schedule(IMAGE_SIZE)
    if args.scale is not None:
        schedule = schedule.scaled(args.scale)
    elif args.quick and not args.schedule:
        schedule = schedule.scaled(0.3)
    return apply_overrides(schedule, args.set or [], args.drop or [])


# ------------------------------------------------------------------------------- fit
def run_face(model, renders: Renders, index: int, face_seed: int, renderer: str, schedule, per_stage: bool,
             dump: Path | None = None, final_spp: int | None = None):
    from mitsuface.fit.photos import Photo, fit_photos

    truth, noise = sample_truth(model, face_seed)
    target, alpha = renders.render(truth, seed=1_000_003 + face_seed)
    clipped = float(np.mean(target[alpha >= 1.0] > 1.0))
    image = np.clip(target, 0.0, 1.0).astype(np.float32)
    lm_true = project_landmarks(model, truth)
    photo = Photo(image, lm_true + noise, f"face{index:03d}")
    truth_V = model.vertices(truth.coefficients).astype(np.float64)
    truth_C = model.colors(truth.coefficients).astype(np.float64)

    stage_shape = {}
    stage_energy = {}

    def on_stage(end):
        stage_energy[end.stage.name] = {"start": end.start_energy, "best": end.best_energy,
                                        "backtracks": end.backtracks}
        if not per_stage:
            return
        p = end.params[0]
        e = vertex_errors(model, p.coefficients, truth_V)
        # p is in the pipeline's frame (its face crop): compare with the noise-free
        # landmarks in that frame
        x0, y0 = crop_offset
        lm_frame = lm_true - np.array([x0, y0], np.float64)
        stage_shape[end.stage.name] = {
            "shape_mm": float(e.mean()), "shape_face_mm": float(e[face_vertices(model)].mean()),
            "landmarks_px": float(np.linalg.norm(project_landmarks(model, p) - lm_frame, axis=1).mean()),
            "color": float(np.mean(np.abs(model.colors(p.coefficients).astype(np.float64) - truth_C)))}

    from mitsuface.imaging import face_crop

    crop_offset = face_crop(photo.landmarks, image.shape[1], image.shape[0])[:2]
    t0 = time.perf_counter()
    pf = fit_photos(model, [photo], renderer=renderer, schedule=schedule, seed=face_seed, on_stage_end=on_stage)
    t_fit = time.perf_counter() - t0

    init, fitted = pf.initial[0], pf.result.params[0]
    fv = face_vertices(model)
    mean_c = model.mean_coefficients()
    import resource

    rec = {"index": index, "seed": face_seed, "renderer": renderer, "time_s": t_fit,
           "traces": int(getattr(pf.result, "traces", -1)),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
           "yaw_deg": math.degrees(truth.pose.azimuth_rad),
           "target_clipped_fraction": clipped}
    for name, c in (("mean", mean_c), ("init", init.coefficients), ("fit", fitted.coefficients)):
        e = vertex_errors(model, c, truth_V)
        rec[f"shape_{name}_mm"] = {"mean": float(e.mean()), "median": float(np.median(e)),
                                   "p90": float(np.percentile(e, 90)), "face_mean": float(e[fv].mean())}
        C = model.colors(c).astype(np.float64)
        rec[f"color_{name}"] = float(np.mean(np.abs(C - truth_C)))
        # up to one gain per channel (albedo x light is ambiguous): least-squares scale first
        g = np.sum(C * truth_C, axis=0) / np.maximum(np.sum(C * C, axis=0), 1e-12)
        rec[f"color_{name}_scaled"] = float(np.mean(np.abs(C * g - truth_C)))
    if stage_shape:
        rec["shape_after_stage_mm"] = stage_shape
    for ev in pf.result.history:
        d = stage_energy.setdefault(ev.stage, {})
        d["max"] = max(d.get("max", -math.inf), ev.energy)
    for d in stage_energy.values():
        d["rose_10pct"] = bool(d["max"] > 1.1 * d["start"])
        d["ended_higher"] = bool(d["best"] > d["start"])
    rec["stage_energy"] = stage_energy
    rec["landmarks_init_px"] = float(np.linalg.norm(project_landmarks(model, init) - lm_true, axis=1).mean())
    rec["landmarks_fit_px"] = float(np.linalg.norm(project_landmarks(model, fitted) - lm_true, axis=1).mean())
    rec["landmarks_input_noise_px"] = float(np.linalg.norm(noise, axis=1).mean())
    face = alpha >= 1.0
    rgb_fit, _ = renders.render(fitted, seed=2_000_003 + face_seed, spp=final_spp)
    rgb_true2, _ = renders.render(truth, seed=3_000_017 + face_seed, spp=final_spp)
    if dump is not None:
        from PIL import Image

        dump.mkdir(parents=True, exist_ok=True)
        rgb_init, _ = renders.render(init, seed=2_000_003 + face_seed)
        strip = np.concatenate([image, rgb_init, rgb_fit, np.abs(rgb_fit - image) * 4], axis=1)
        Image.fromarray((np.clip(strip, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)).save(
            dump / f"{renderer}_face{index:03d}.png")
    rec["psnr"] = psnr(rgb_fit, image, face)
    rec["psnr_ceiling"] = psnr(rgb_true2, image, face)
    from mitsuface.imaging import face_region_mask

    inner = face & (face_region_mask(lm_true, IMAGE_SIZE, IMAGE_SIZE) > 0.5)
    rec["psnr_facemask"] = psnr(rgb_fit, image, inner)
    rec["psnr_facemask_ceiling"] = psnr(rgb_true2, image, inner)
    if renderer != "pbr":  # also the fitted parameters through the fit's own renderer
        rgb_own, _ = renders.render(fitted, seed=2_000_003 + face_seed, renderer=renderer, spp=final_spp)
        rec["psnr_own_renderer"] = psnr(rgb_own, image, face)
    rec["focal_fit_over_true"] = fitted.camera.focal_px / truth.camera.focal_px
    rec["depth_init_err_mm"] = init.pose.translation_mm[2] - truth.pose.translation_mm[2]
    rec["yaw_init_err_deg"] = math.degrees(init.pose.azimuth_rad - truth.pose.azimuth_rad)
    rec["depth_err_mm"] = fitted.pose.translation_mm[2] - truth.pose.translation_mm[2]
    rec["yaw_err_deg"] = math.degrees(fitted.pose.azimuth_rad - truth.pose.azimuth_rad)
    rec["stage_times_s"] = dict(pf.result.stage_times_s)
    rec["params"] = {"truth": truth.to_dict(), "init": init.to_dict(), "fit": fitted.to_dict()}
    last = pf.result.history[-1] if pf.result.history else None
    rec["final_energy"] = None if last is None else last.energy
    return rec


# --------------------------------------------------------------------------- summary
def _stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], np.float64)
    if v.size == 0:
        return {"median": None, "p90": None, "mean": None}
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "mean": float(v.mean())}


def summarise(records: list[dict]) -> dict:
    s = {"n": len(records)}
    for name in ("mean", "init", "fit"):
        s[f"shape_{name}_mm"] = _stats([r[f"shape_{name}_mm"]["mean"] for r in records])
        s[f"shape_{name}_vertex_p90_mm"] = _stats([r[f"shape_{name}_mm"]["p90"] for r in records])
        s[f"color_{name}"] = _stats([r[f"color_{name}"] for r in records])
        s[f"color_{name}_scaled"] = _stats([r.get(f"color_{name}_scaled") for r in records])
    s["shape_fit_better_than_init"] = int(sum(r["shape_fit_mm"]["mean"] < r["shape_init_mm"]["mean"] for r in records))
    for k in ("landmarks_init_px", "landmarks_fit_px", "psnr", "psnr_ceiling", "psnr_own_renderer",
              "psnr_facemask", "psnr_facemask_ceiling", "time_s", "traces", "peak_rss_mb",
              "focal_fit_over_true", "depth_err_mm"):
        if any(k in r for r in records):
            s[k] = _stats([r.get(k) for r in records])
    for name in ("mean", "init", "fit"):
        s[f"shape_{name}_face_mm"] = _stats([r[f"shape_{name}_mm"]["face_mean"] for r in records])
    s["stages_rose_10pct"] = int(sum(d["rose_10pct"] for r in records for d in r["stage_energy"].values()))
    s["stages_ended_higher"] = int(sum(d["ended_higher"] for r in records for d in r["stage_energy"].values()))
    s["stages_total"] = int(sum(len(r["stage_energy"]) for r in records))
    stages = {}
    for r in records:
        for k, v in r.get("shape_after_stage_mm", {}).items():
            for q, x in v.items():
                stages.setdefault(k, {}).setdefault(q, []).append(x)
    if stages:
        s["after_stage"] = {k: {q: _stats(x) for q, x in d.items()} for k, d in stages.items()}
    return s


def face_line(r: dict) -> str:
    st = ""
    if "shape_after_stage_mm" in r:
        st = " stages[" + " ".join(f"{k}:{v['shape_mm']:.2f}mm/{v['landmarks_px']:.1f}px/{v['color']:.3f}"
                                   for k, v in r["shape_after_stage_mm"].items()) + "]"
    own = f" own {r['psnr_own_renderer']:.2f}" if "psnr_own_renderer" in r else ""
    return (f"[{r['renderer']}] face {r['index']:2d} seed {r['seed']} yaw {r['yaw_deg']:+5.1f}  "
            f"shape mm mean/init/fit {r['shape_mean_mm']['mean']:.2f}/{r['shape_init_mm']['mean']:.2f}/"
            f"{r['shape_fit_mm']['mean']:.2f}  colour mean/fit {r['color_mean']:.4f}/{r['color_fit']:.4f}  "
            f"lm px init/fit {r['landmarks_init_px']:.2f}/{r['landmarks_fit_px']:.2f}  "
            f"PSNR {r['psnr']:.2f} (ceil {r['psnr_ceiling']:.2f}{own}; mask {r['psnr_facemask']:.2f})  focal x{r['focal_fit_over_true']:.3f}  "
            f"time {r['time_s']:.1f}s{st}")


def print_summary(renderer: str, s: dict) -> None:
    def ms(k, fmt="{:.2f}"):
        d = s.get(k)
        if not d or d["median"] is None:
            return "-"
        return f"{fmt.format(d['median'])} / {fmt.format(d['p90'])}"

    print(f"== {renderer}: {s['n']} faces (median / p90 over faces)")
    print(f"  stages: {s['stages_ended_higher']} of {s['stages_total']} ended above their start energy; "
          f"{s['stages_rose_10pct']} rose more than 10 % above it anywhere")
    print(f"  shape error, mean per vertex (mm):  mean face {ms('shape_mean_mm')}  landmark-only {ms('shape_init_mm')}"
          f"  fitted {ms('shape_fit_mm')}  (fit < landmark-only on {s['shape_fit_better_than_init']}/{s['n']})")
    print(f"  shape error, p90 over vertices (mm): mean face {ms('shape_mean_vertex_p90_mm')}  landmark-only "
          f"{ms('shape_init_vertex_p90_mm')}  fitted {ms('shape_fit_vertex_p90_mm')}")
    print(f"  colour error (mean |albedo| linear): mean face {ms('color_mean', '{:.4f}')}  fitted "
          f"{ms('color_fit', '{:.4f}')}  (after a best gain per channel: mean face "
          f"{ms('color_mean_scaled', '{:.4f}')}, fitted {ms('color_fit_scaled', '{:.4f}')})")
    print(f"  landmark error (px):                 landmark-only {ms('landmarks_init_px')}  fitted "
          f"{ms('landmarks_fit_px')}")
    print(f"  PSNR face region (dB):               fitted {ms('psnr')}  ceiling (truth, other seed) "
          f"{ms('psnr_ceiling')}" + (f"  own renderer {ms('psnr_own_renderer')}" if "psnr_own_renderer" in s else ""))
    print(f"  PSNR inside the landmark face mask:  fitted {ms('psnr_facemask')}  ceiling {ms('psnr_facemask_ceiling')}")
    print(f"  time per fit (s):                    {ms('time_s', '{:.1f}')}"
          f"   traces (frozen recordings) per fit {ms('traces', '{:.0f}')}   peak RSS of the process (MB) "
          f"{ms('peak_rss_mb', '{:.0f}')}")
    print(f"  shape error, face vertices only (mm): mean face {ms('shape_mean_face_mm')}  landmark-only "
          f"{ms('shape_init_face_mm')}  fitted {ms('shape_fit_face_mm')}")
    if "after_stage" in s:
        print("  after each stage (median shape mm / face mm / landmark px / colour): " + "  ".join(
            f"{k} {v['shape_mm']['median']:.2f}/{v['shape_face_mm']['median']:.2f}/{v['landmarks_px']['median']:.2f}"
            f"/{v['color']['median']:.3f}"
            for k, v in s["after_stage"].items()))
    sys.stdout.flush()


def schedule_dict(schedule) -> list[dict]:
    """The schedule as plain data (``Schedule.to_dict`` fails on its MappingProxy fields)."""
    out = []
    for st in schedule.stages:
        d = {f.name: getattr(st, f.name) for f in dataclasses.fields(st)}
        d["free"] = list(st.free)
        d["learning_rates"] = {k: st.learning_rate(k) for k in st.free}
        w = {f.name: getattr(st.weights, f.name) for f in dataclasses.fields(st.weights)}
        w["sigma_rho"] = dict(st.weights.sigma_rho)
        d["weights"] = w
        out.append(d)
    return out


def write_json(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=1))
    os.replace(tmp, path)


# ------------------------------------------------------------------------------ main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--renderer", choices=("pbr", "phong", "both"), default="both")
    ap.add_argument("--n", type=int, default=None, help="faces (default 20, 3 with --quick)")
    ap.add_argument("--seed", type=int, default=0, help="face i uses seed 1000 * seed + i")
    ap.add_argument("--first", type=int, default=0, help="index of the first face")
    ap.add_argument("--quick", action="store_true", help="3 faces and the default schedule scaled by 0.3")
    ap.add_argument("--scale", type=float, default=None, help="scale every stage's iterations")
    ap.add_argument("--schedule", default=None, help="schedule TOML (mitsuface.fit.schedule.load_schedule)")
    ap.add_argument("--set", action="append", metavar="STAGE.KEY=VALUE", help="edit the schedule (repeatable)")
    ap.add_argument("--drop", action="append", metavar="STAGE", help="remove a stage (repeatable)")
    ap.add_argument("--per-stage", action="store_true", help="run stage by stage, report shape error per stage")
    ap.add_argument("--spp", type=int, default=TARGET_SPP, help="samples per pixel of target and final renders")
    ap.add_argument("--dump", type=Path, default=None,
                    help="write per-face PNGs (target | landmark-only | fitted | 4x |error|) here")
    ap.add_argument("--final-spp", type=int, default=None,
                    help="samples per pixel of the final renders for the PSNR (default: --spp)")
    ap.add_argument("--json", type=Path, default=ROOT / "out" / "bench_fit.json")
    ap.add_argument("--model", default=None, help="model file (default: mitsuface.data.load_default_model())")
    ap.add_argument("--variant", default="llvm", help="Mitsuba variant preference for choose_variant")
    args = ap.parse_args(argv)
    n = args.n if args.n is not None else (3 if args.quick else 20)

    from mitsuface.render.variant import choose_variant

    variant = choose_variant(args.variant)
    if args.model:
        from mitsuface.io.model_file import load_model

        model = load_model(args.model)
    else:
        from mitsuface.data import load_default_model

        model = load_default_model()
    schedule = make_schedule(args)
    renderers = ["pbr", "phong"] if args.renderer == "both" else [args.renderer]
    renders = Renders(model, args.spp)
    print(f"bench_fit: {n} faces x {renderers}, variant {variant}, model {model.id}, "
          f"{os.cpu_count()} CPUs, schedule {[(s.name, s.iterations, s.resolution, s.spp) for s in schedule.stages]}",
          flush=True)
    payload = {"config": {"n": n, "seed": args.seed, "first": args.first, "renderers": renderers,
                          "quick": args.quick, "spp": args.spp, "final_spp": args.final_spp or args.spp,
                          "image_size": IMAGE_SIZE,
                          "landmark_noise_px": LANDMARK_NOISE_PX, "variant": variant, "model": model.id,
                          "cpus": os.cpu_count(), "host": platform.node(), "argv": sys.argv[1:],
                          "schedule": schedule_dict(schedule)},
               "faces": {}, "summary": {}}
    for renderer in renderers:
        recs = []
        payload["faces"][renderer] = recs
        for i in range(args.first, args.first + n):
            face_seed = 1000 * args.seed + i
            try:
                rec = run_face(model, renders, i, face_seed, renderer, schedule, args.per_stage, args.dump,
                               args.final_spp)
            except Exception as e:  # keep going: a failed fit is a result too
                print(f"[{renderer}] face {i:2d} seed {face_seed} FAILED: {type(e).__name__}: {e}", flush=True)
                payload.setdefault("failures", []).append({"renderer": renderer, "index": i,
                                                           "error": f"{type(e).__name__}: {e}"})
                continue
            recs.append(rec)
            print(face_line(rec), flush=True)
            payload["summary"][renderer] = summarise(recs)
            write_json(args.json, payload)
        if recs:
            print_summary(renderer, payload["summary"][renderer])
    write_json(args.json, payload)
    print(f"wrote {args.json}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
