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

The schedule options are the benches' own (``benchkit.add_schedule_args``): ``--schedule
FILE.toml``, ``--schedule-scale F`` (alias ``--scale``; ``--quick`` alone scales by 0.3),
``--set STAGE.KEY=VALUE`` changes one field of the schedule (STAGE a stage name or ``*``;
KEY a :class:`~mitsuface.fit.schedule.Stage` field, ``weights.FIELD``,
``weights.sigma_rho.VAR``, ``lr.VAR``, or ``free+`` / ``free-`` with comma-separated
variables to add to / remove from ``free``; several ``--set`` allowed) and ``--drop STAGE``
removes a stage (:meth:`~mitsuface.fit.schedule.Schedule.with_overrides`).  ``--per-stage`` reports the errors after every stage (from the fit's
``on_stage_end`` callback).  Every face also records each stage's start and best energy
and how often its guarded step backtracked (``stage_energy``); the summary counts the
stages whose energy rose more than 10 % above their start anywhere.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import benchkit
from mitsuface.params import project_landmarks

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


_FACE_VERTICES = {}


def face_vertices(model) -> np.ndarray:
    """Vertices of the face proper (bool, n): on the mean face, inside the polygon of the jaw
    landmarks closed over the brows raised by 25 % of the face height (seen from the front),
    and in front of the jaw-line landmarks (no ears, scalp, neck or back).

    This is not the region E_I sees: :func:`mitsuface.imaging.face_region_mask` is the
    landmarks' convex hull, with no raised brows.  The polygon is kept so that
    ``shape_*_mm["face_mean"]`` stays comparable with the earlier results."""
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


# ------------------------------------------------------------------------------- fit
@dataclass(frozen=True)
class Face:
    """One benchmark face: its truth and the photo made of it.

    ``image`` is the clipped (H, W, 3) linear path-traced target, ``alpha`` its coverage,
    ``lm_true`` the noise-free (68, 2) px landmarks (``noise`` is added for the fit),
    ``truth_V`` / ``truth_C`` the (n, 3) float64 true vertices (mm) and albedo."""

    index: int
    seed: int
    truth: object
    noise: np.ndarray
    image: np.ndarray
    alpha: np.ndarray
    clipped: float
    lm_true: np.ndarray
    truth_V: np.ndarray
    truth_C: np.ndarray


def make_face(model, renders: Renders, index: int, face_seed: int) -> Face:
    truth, noise = sample_truth(model, face_seed)
    target, alpha = renders.render(truth, seed=1_000_003 + face_seed)
    clipped = float(np.mean(target[alpha >= 1.0] > 1.0))
    image = np.clip(target, 0.0, 1.0).astype(np.float32)
    return Face(index, face_seed, truth, noise, image, alpha, clipped, project_landmarks(model, truth),
                model.vertices(truth.coefficients).astype(np.float64),
                model.colors(truth.coefficients).astype(np.float64))


class StageRecorder:
    """The fit's ``on_stage_end`` callback: each stage's start and best energy and backtracks,
    and with ``per_stage`` the shape, landmark and colour errors after it (``shape``).

    ``lm_frame``: the noise-free landmarks in the pipeline's frame (its face crop), where
    the stage's parameters live."""

    def __init__(self, model, face: Face, lm_frame: np.ndarray, per_stage: bool):
        self.model, self.face, self.lm_frame, self.per_stage = model, face, lm_frame, per_stage
        self.energy: dict[str, dict] = {}
        self.shape: dict[str, dict] = {}

    def __call__(self, end) -> None:
        self.energy[end.stage.name] = {"start": end.start_energy, "best": end.best_energy,
                                       "backtracks": end.backtracks}
        if not self.per_stage:
            return
        model, p = self.model, end.params[0]
        e = vertex_errors(model, p.coefficients, self.face.truth_V)
        self.shape[end.stage.name] = {
            "shape_mm": float(e.mean()), "shape_face_mm": float(e[face_vertices(model)].mean()),
            "landmarks_px": float(np.linalg.norm(project_landmarks(model, p) - self.lm_frame, axis=1).mean()),
            "color": float(np.mean(np.abs(model.colors(p.coefficients).astype(np.float64) - self.face.truth_C)))}

    def stage_energy(self, history) -> dict:
        """The recorded energies with each stage's highest (``max``), ``rose_10pct`` (above its
        start by more than 10 % anywhere) and ``ended_higher`` (best above its start)."""
        for ev in history:
            d = self.energy.setdefault(ev.stage, {})
            d["max"] = max(d.get("max", -math.inf), ev.energy)
        for d in self.energy.values():
            d.setdefault("max", d["start"])  # a stage of 0 iterations has no events (its start is NaN)
            d["rose_10pct"] = bool(d["max"] > 1.1 * d["start"])
            d["ended_higher"] = bool(d["best"] > d["start"])
        return self.energy


def shape_colour_errors(model, face: Face, coefficients: dict) -> dict:
    """``shape_{name}_mm`` (mean, median, p90, face_mean), ``color_{name}`` and
    ``color_{name}_scaled`` for each named set of coefficients."""
    fv = face_vertices(model)
    rec = {}
    for name, c in coefficients.items():
        e = vertex_errors(model, c, face.truth_V)
        rec[f"shape_{name}_mm"] = {"mean": float(e.mean()), "median": float(np.median(e)),
                                   "p90": float(np.percentile(e, 90)), "face_mean": float(e[fv].mean())}
        C = model.colors(c).astype(np.float64)
        rec[f"color_{name}"] = float(np.mean(np.abs(C - face.truth_C)))
        # up to one gain per channel (albedo x light is ambiguous): least-squares scale first
        g = np.sum(C * face.truth_C, axis=0) / np.maximum(np.sum(C * C, axis=0), 1e-12)
        rec[f"color_{name}_scaled"] = float(np.mean(np.abs(C * g - face.truth_C)))
    return rec


def dump_strip(path: Path, renders: Renders, face: Face, init, rgb_fit) -> None:
    """target | landmark-only | fitted | 4x |error| as an sRGB PNG."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    rgb_init, _ = renders.render(init, seed=2_000_003 + face.seed)
    strip = np.concatenate([face.image, rgb_init, rgb_fit, np.abs(rgb_fit - face.image) * 4], axis=1)
    Image.fromarray((np.clip(strip, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)).save(path)


def image_scores(renders: Renders, face: Face, init, fitted, renderer: str, final_spp: int | None,
                 dump: Path | None) -> dict:
    """PSNR of the fit's final render and of the truth re-rendered (the ceiling), over the
    face (true alpha == 1) and inside the landmark face mask as well (see the module doc)."""
    from mitsuface.imaging import face_region_mask

    image, seed = face.image, face.seed
    covered = face.alpha >= 1.0
    rgb_fit, _ = renders.render(fitted, seed=2_000_003 + seed, spp=final_spp)
    rgb_true2, _ = renders.render(face.truth, seed=3_000_017 + seed, spp=final_spp)
    if dump is not None:
        dump_strip(dump / f"{renderer}_face{face.index:03d}.png", renders, face, init, rgb_fit)
    inner = covered & (face_region_mask(face.lm_true, IMAGE_SIZE, IMAGE_SIZE) > 0.5)
    rec = {"psnr": benchkit.psnr(rgb_fit, image, covered), "psnr_ceiling": benchkit.psnr(rgb_true2, image, covered),
           "psnr_facemask": benchkit.psnr(rgb_fit, image, inner),
           "psnr_facemask_ceiling": benchkit.psnr(rgb_true2, image, inner)}
    if renderer != "pbr":  # also the fitted parameters through the fit's own renderer
        rgb_own, _ = renders.render(fitted, seed=2_000_003 + seed, renderer=renderer, spp=final_spp)
        rec["psnr_own_renderer"] = benchkit.psnr(rgb_own, image, covered)
    return rec


def run_face(model, renders: Renders, index: int, face_seed: int, renderer: str, schedule, per_stage: bool,
             dump: Path | None = None, final_spp: int | None = None):
    import resource

    from mitsuface.fit.photos import Photo, fit_photos
    from mitsuface.imaging import face_crop

    face = make_face(model, renders, index, face_seed)
    photo = Photo(face.image, face.lm_true + face.noise, f"face{index:03d}")
    x0, y0 = face_crop(photo.landmarks, face.image.shape[1], face.image.shape[0])[:2]
    recorder = StageRecorder(model, face, face.lm_true - np.array([x0, y0], np.float64), per_stage)
    t0 = time.perf_counter()
    pf = fit_photos(model, [photo], renderer=renderer, schedule=schedule, seed=face_seed, on_stage_end=recorder)
    t_fit = time.perf_counter() - t0

    init, fitted, truth = pf.initial[0], pf.result.params[0], face.truth
    rec = {"index": index, "seed": face_seed, "renderer": renderer, "time_s": t_fit,
           "traces": int(getattr(pf.result, "traces", -1)),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
           "yaw_deg": math.degrees(truth.pose.azimuth_rad),
           "target_clipped_fraction": face.clipped}
    rec.update(shape_colour_errors(model, face, {"mean": model.mean_coefficients(), "init": init.coefficients,
                                                 "fit": fitted.coefficients}))
    if recorder.shape:
        rec["shape_after_stage_mm"] = recorder.shape
    rec["stage_energy"] = recorder.stage_energy(pf.result.history)
    for name, p in (("init", init), ("fit", fitted)):
        rec[f"landmarks_{name}_px"] = float(np.linalg.norm(project_landmarks(model, p) - face.lm_true, axis=1).mean())
    rec["landmarks_input_noise_px"] = float(np.linalg.norm(face.noise, axis=1).mean())
    rec.update(image_scores(renders, face, init, fitted, renderer, final_spp, dump))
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
    """The schedule as plain data for the result's ``config``: every field of every stage
    (``None`` ones included) and the learning rate of each free variable in effect
    (defaults included), unlike :meth:`~mitsuface.fit.schedule.Schedule.to_dict`, which
    gives the TOML layout (overrides only, no ``None``)."""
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


# ------------------------------------------------------------------------------ main
def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--renderer", choices=("pbr", "phong", "both"), default="both")
    ap.add_argument("--n", type=int, default=None, help="faces (default 20, 3 with --quick)")
    ap.add_argument("--seed", type=int, default=0, help="face i uses seed 1000 * seed + i")
    ap.add_argument("--first", type=int, default=0, help="index of the first face")
    ap.add_argument("--quick", action="store_true",
                    help="3 faces and (without --schedule or --schedule-scale) the schedule scaled by 0.3")
    ap.add_argument("--per-stage", action="store_true", help="run stage by stage, report shape error per stage")
    ap.add_argument("--spp", type=int, default=TARGET_SPP, help="samples per pixel of target and final renders")
    ap.add_argument("--dump", type=Path, default=None,
                    help="write per-face PNGs (target | landmark-only | fitted | 4x |error|) here")
    ap.add_argument("--final-spp", type=int, default=None,
                    help="samples per pixel of the final renders for the PSNR (default: --spp)")
    ap.add_argument("--json", type=Path, default=benchkit.OUT / "bench_fit.json")
    ap.add_argument("--model", default=None, help="model file (default: mitsuface.data.load_default_model())")
    ap.add_argument("--variant", default="llvm", help="Mitsuba variant preference for choose_variant")
    benchkit.add_schedule_args(ap)
    return ap.parse_args(argv)


def open_model(path):
    if path:
        from mitsuface.io.model_file import load_model

        return load_model(path)
    from mitsuface.data import load_default_model

    return load_default_model()


def main(argv=None) -> int:
    args = parse_args(argv)
    n = args.n if args.n is not None else (3 if args.quick else 20)

    from mitsuface.render.variant import choose_variant

    variant = choose_variant(args.variant)
    model = open_model(args.model)
    schedule = benchkit.schedule_from_args(args, IMAGE_SIZE, quick_scale=0.3 if args.quick else None)
    renderers = ["pbr", "phong"] if args.renderer == "both" else [args.renderer]
    renders = Renders(model, args.spp)
    print(f"bench_fit: {n} faces x {renderers}, variant {variant}, model {model.id}, "
          f"{os.cpu_count()} CPUs, schedule {[(s.name, s.iterations, s.resolution, s.spp) for s in schedule.stages]}",
          flush=True)
    run = benchkit.run_header()
    payload = {"config": {"n": n, "seed": args.seed, "first": args.first, "renderers": renderers,
                          "quick": args.quick, "spp": args.spp, "final_spp": args.final_spp or args.spp,
                          "image_size": IMAGE_SIZE,
                          "landmark_noise_px": LANDMARK_NOISE_PX, "variant": variant, "model": model.id,
                          "cpus": run["cpus"], "host": run["host"], "argv": run["argv"],
                          "schedule": schedule_dict(schedule)},
               "run": run, "faces": {}, "summary": {}}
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
            benchkit.write_result(args.json, payload)
        if recs:
            print_summary(renderer, payload["summary"][renderer])
    benchkit.write_result(args.json, payload)
    print(f"wrote {args.json}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
