"""The photo fit on real scans under conditions drawn from a seed: a benchmark that cannot be tuned to.

Each condition is drawn from its seed (:func:`draw_condition`): the head's yaw (-60..60
degrees) and pitch (-20..20), the directed light anywhere on the front hemisphere (azimuth
-90..90, elevation -10..60 degrees) with a colour of 3000-7500 K, the ambient : directed
ratio 0.03..0.5 (ambient radiance against the directed light's radiance off a white
surface facing it, E / pi), the focal length 0.7-2.5 x the default camera's (the distance
scaled with it, so the face keeps its size in the picture and only the perspective
changes; the fit is not told), a little sensor noise and JPEG compression (quality
60..95).  The scan (``../shared/data/scans/<name>``, its photo texture) is path traced at
512 x 512 over grey (:func:`render_condition`), and its 68 3-D landmarks projected give the
input landmarks (or, with ``--landmarks auto``, the detector's, the projected ones kept for
scoring).

**Halves.** Conditions with an even seed are for choosing methods and defaults; odd seeds
and every condition of ``lps`` (the checking scan) are for reporting.  Never choose on the
reporting half.

Per condition: the NoW-style median error (mm; :func:`bench_real.now_error`: similarity on 7
landmarks, rigid ICP, scan points within 95 mm of the nose tip) of the full fit, its
landmark-only start, eos-py and the mean face; the fitted light's angular error (degrees,
camera frame); the calibration of the shape's posterior standard deviation
(:mod:`mitsuface.fit.uncertainty`: the fraction of scan points within 2 sigma); with
``--landmarks auto`` the mean landmark error (px) of the detector and of the fit against
the projected ones.  Summaries per half: medians, the share of conditions where the fit
is no worse than its start, and bootstrap 90 % intervals of the median differences.

Usage::

    python scripts/bench_conditions.py --scans james lps --n 24 --json out/bench_conditions.json
    python scripts/bench_conditions.py --scans james --seeds 0 2 4 --no-eos      # a few choosing conditions
"""
from __future__ import annotations

import argparse
import hashlib
import io
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import bench_real
import benchkit
import numpy as np
from bench_real import NOW_LANDMARKS, now_error, point_to_mesh, scan_now_error, stats

SHARED = benchkit.SHARED_DATA
IMAGE_SIZE = 512
TARGET_SPP = 256
BACKGROUND = 0.18
DISTANCE_MM = 650.0
"""The camera's distance at the default focal length (the others scale it)."""
DIRECTED_IRRADIANCE = 2.4
"""The directed light's irradiance (luminance) before its colour."""
CROP_RADIUS_MM = 95.0


@dataclass(frozen=True)
class Condition:
    scan: str
    seed: int
    yaw_deg: float
    pitch_deg: float
    light_az_deg: float
    light_el_deg: float
    cct_k: float
    ambient_ratio: float
    focal_factor: float
    noise_sigma: float
    jpeg_quality: int

    @property
    def half(self) -> str:
        return "choose" if self.scan == "james" and self.seed % 2 == 0 else "report"


def draw_condition(scan: str, seed: int) -> Condition:
    """The condition of ``seed`` (the same for every scan: a scan's name does not enter the draw)."""
    rng = np.random.default_rng([20261221, seed])
    return Condition(scan, int(seed), float(rng.uniform(-60, 60)), float(rng.uniform(-20, 20)),
                     float(rng.uniform(-90, 90)), float(rng.uniform(-10, 60)), float(rng.uniform(3000, 7500)),
                     float(np.exp(rng.uniform(np.log(0.03), np.log(0.5)))), float(rng.uniform(0.7, 2.5)),
                     float(rng.uniform(0.002, 0.01)), int(rng.integers(60, 96)))


def cct_rgb(cct_k: float) -> np.ndarray:
    """Linear Rec.709 RGB of a black-body-like light of this colour temperature, luminance 1."""
    import colour

    xy = colour.temperature.CCT_to_xy_Kang2002(float(cct_k))
    XYZ = colour.xy_to_XYZ(xy)
    rgb = colour.XYZ_to_RGB(XYZ, colour.RGB_COLOURSPACES["sRGB"], apply_cctf_encoding=False)
    rgb = np.clip(np.asarray(rgb, np.float64), 1e-4, None)
    return rgb / float(rgb @ benchkit.LUMINANCE)


class RealScan:
    """A real scan (``james`` or ``lps``) rigidly aligned to the model's frame on its 51 inner
    landmarks (as bench_real's), wound outwards, cropped around the nose for NoW."""

    def __init__(self, model, name: str):
        from mitsuface.io.image import read_image
        from mitsuface.io.mesh import load_mesh, orient_outward
        from mitsuface.io.scan import load_scan_landmarks
        from mitsuface.model.rigid import umeyama

        folder = SHARED / "scans" / name
        mesh = load_mesh(folder / f"{name}.obj")
        lm = np.asarray(load_scan_landmarks(folder / f"{name}.ljson"), np.float64)
        inner = np.arange(17, 68)
        target = model.vertices(model.mean_coefficients())[model.ibug68]
        sim = umeyama(lm[inner], target[inner], with_scale=False)
        self.name = name
        self.vertices, self.landmarks = sim.apply(mesh.vertices), sim.apply(lm)
        self.triangles, _ = orient_outward(self.vertices, mesh.triangles)
        flip = not np.array_equal(self.triangles, mesh.triangles)
        self.texcoords = mesh.texcoords
        self.face_texcoords = mesh.face_texcoords[:, [0, 2, 1]] if flip else mesh.face_texcoords
        self.texture = read_image(folder / f"{name}.jpg")
        self.crop = self.vertices[np.linalg.norm(self.vertices - self.landmarks[30], axis=1) < CROP_RADIUS_MM]
        self.mean_face_now = stats(scan_now_error(model, self, model.vertices(model.mean_coefficients())
                                                  .astype(np.float64)))
        """The mean face's NoW-style error (the same in every condition of this scan)."""


def condition_parameters(c: Condition):
    """(camera, pose, illumination) of a condition: camera frame, mm."""
    from mitsuface.fit.landmark_fit import default_camera_for_image
    from mitsuface.params import Camera, Illumination, Pose

    cam0 = default_camera_for_image(IMAGE_SIZE, IMAGE_SIZE)
    cam = Camera(IMAGE_SIZE, IMAGE_SIZE, cam0.focal_px * c.focal_factor)
    pose = Pose(math.radians(c.yaw_deg), math.radians(c.pitch_deg), 0.0, (0.0, 0.0, -DISTANCE_MM * c.focal_factor))
    directed = DIRECTED_IRRADIANCE * cct_rgb(c.cct_k)
    ambient = np.full(3, c.ambient_ratio * DIRECTED_IRRADIANCE / math.pi)
    il = Illumination(tuple(ambient), tuple(directed), math.radians(c.light_az_deg), math.radians(c.light_el_deg))
    return cam, pose, il


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    from PIL import Image

    from mitsuface.io.image import srgb_decode, to_srgb8

    buf = io.BytesIO()
    Image.fromarray(to_srgb8(image)).save(buf, format="JPEG", quality=int(quality))
    buf.seek(0)
    return srgb_decode(np.asarray(Image.open(buf).convert("RGB"), np.float32) / 255.0).astype(np.float32)


def render_condition(scan: RealScan, c: Condition, cache: Path):
    """(photo: linear, noisy, JPEG'd; alpha; projected landmarks px; camera; pose; illumination)."""
    from mitsuface.params import project_points
    from mitsuface.render.mesh_render import render_textured_mesh

    cam, pose, il = condition_parameters(c)
    key = hashlib.sha1(repr((asdict(c), IMAGE_SIZE, TARGET_SPP, 1)).encode()).hexdigest()[:12]
    path = cache / f"{c.scan}_{c.seed:03d}_{key}.npz"
    if path.exists():
        z = np.load(path)
        rgb, alpha = z["rgb"], z["alpha"]
    else:
        rgb, alpha = render_textured_mesh(pose.transform(scan.vertices), scan.triangles, scan.texcoords,
                                          scan.face_texcoords, scan.texture, cam, il, spp=TARGET_SPP,
                                          seed=1000 + c.seed)
        cache.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, rgb=rgb, alpha=alpha)
    image = rgb + (1.0 - alpha[..., None]) * BACKGROUND
    noise = np.random.default_rng([c.seed, 7]).normal(0.0, c.noise_sigma, image.shape)
    photo = _jpeg(np.clip(image + noise, 0.0, 1.0), c.jpeg_quality)
    return photo, alpha, project_points(pose.transform(scan.landmarks), cam), cam, pose, il


def calibration(model, scan: RealScan, V: np.ndarray, std_mm: np.ndarray) -> dict:
    """The fraction of scan points whose NoW distance lies within 1 and 2 posterior standard
    deviations (those of the reconstruction's vertex nearest to each point, after the
    NoW alignment), and the median sigma."""
    from bench_real import umeyama
    from scipy.spatial import cKDTree

    lm7 = V[model.ibug68][list(NOW_LANDMARKS)]
    s, R, t = umeyama(lm7, scan.landmarks[list(NOW_LANDMARKS)], scale=True)
    Va = s * V @ R.T + t
    for _ in range(10):
        _, closest = point_to_mesh(scan.crop, Va, model.triangles)
        _, R2, t2 = umeyama(closest, scan.crop, scale=False)
        Va = Va @ R2.T + t2
    d, _ = point_to_mesh(scan.crop, Va, model.triangles)
    _, nearest = cKDTree(Va).query(scan.crop)
    sig = std_mm[nearest] * s
    return {"within_1sigma": float(np.mean(d <= sig)), "within_2sigma": float(np.mean(d <= 2 * sig)),
            "sigma_median_mm": float(np.median(sig))}


def run_condition(model, scan: RealScan, c: Condition, args, eos_fit, cache: Path) -> dict:
    """Fit one condition and score it (see the module docstring)."""
    from mitsuface.fit.photos import Photo, fit_photos
    from mitsuface.fit.uncertainty import shape_covariance, vertex_std_mm
    from mitsuface.landmarks.detect import NoFaceError, detect_landmarks, get_detector
    from mitsuface.results.write import shape_std_mm

    photo, alpha, lm_true, cam, pose, il = render_condition(scan, c, cache)
    lm_in = lm_true
    row = {"condition": asdict(c), "half": c.half, "true_light_dir": [round(float(x), 5) for x in il.direction]}
    if args.landmarks == "auto":
        try:
            lm_in = detect_landmarks(photo, get_detector("auto"))
        except NoFaceError as e:  # a condition the detector misses is a result, not the end of the run
            row["no_face"] = str(e)
            return row
        row["detector_landmark_px"] = float(np.linalg.norm(lm_in - lm_true, axis=1).mean())
    t0 = time.perf_counter()
    ends = []
    pf = fit_photos(model, [Photo(photo, lm_in, f"{c.scan}_{c.seed}")], renderer=args.renderer,
                    schedule=args.schedule_obj, seed=args.fit_seed, on_stage_end=ends.append)
    row["fit_s"] = round(time.perf_counter() - t0, 2)
    from mitsuface.params import project_landmarks

    p0 = pf.initial[0]
    stds = {"landmarks": vertex_std_mm(model, p0, shape_covariance(model, p0, pf.landmark_fits[0].landmark_vertices)),
            "fit": shape_std_mm(model, pf)}
    for label, p in (("landmarks", p0), ("fit", pf.result.params[0])):
        V = model.vertices(p.coefficients).astype(np.float64)
        row[label] = {"now": stats(scan_now_error(model, scan, V)),
                      "light_deg": benchkit.angle_deg(p.illumination.direction, il.direction),
                      "landmark_px": float(np.linalg.norm(project_landmarks(model, p) - lm_true, axis=1).mean()),
                      "calibration": calibration(model, scan, V, stds[label]),
                      "shape": [round(float(x), 5) for x in np.ravel(p.coefficients.shape)],
                      "expression": [round(float(x), 5) for x in np.ravel(p.coefficients.expression)],
                      "light_dir": [round(float(x), 5) for x in p.illumination.direction]}
    if args.pictures:
        tiles = [photo]
        for q in (pf.initial[0], pf.result.params[0]):
            rgb, cover = bench_real.render_fit(model, q, args.renderer)
            tiles.append(rgb + (1.0 - cover[..., None]) * BACKGROUND)
        bench_real.picture(cache.parent / f"{c.scan}_{c.seed:03d}.png", tiles)
    row["stage_now"] = {e.stage.name: round(float(np.median(scan_now_error(model, scan, model.vertices(
        e.params[0].coefficients).astype(np.float64)))), 4) for e in ends}
    row["mean_face"] = {"now": scan.mean_face_now}
    if eos_fit is not None:
        Ve, _ = eos_fit.fit(lm_in, IMAGE_SIZE, IMAGE_SIZE)
        lm7 = np.array([Ve[eos_fit.lm_vertex[i]] for i in NOW_LANDMARKS])
        row["eos"] = {"now": stats(now_error(Ve, eos_fit.triangles, lm7, scan.crop,
                                             scan.landmarks[list(NOW_LANDMARKS)]))}
    return row


def run_einstein_auto(model, args) -> dict:
    """einstein.jpg with the detector's landmarks as the input and einstein.pts only for
    scoring: mean landmark error (px, % of the inter-ocular distance) of the detector, the
    landmark-only fit and the full fit."""
    from mitsuface.fit.photos import fit_photos, load_photo
    from mitsuface.io.landmarks import read_pts
    from mitsuface.params import project_landmarks

    ph = load_photo(bench_real.EINSTEIN, "auto", allow_grey=True)
    gt = read_pts(bench_real.EINSTEIN.with_suffix(".pts"), expected=68)
    iod = float(np.linalg.norm(gt[36] - gt[45]))
    pf = fit_photos(model, [ph], renderer=args.renderer, schedule=args.schedule_obj, seed=args.fit_seed)
    err = {"detector": np.linalg.norm(ph.landmarks - gt, axis=1).mean()}
    for label, p in (("landmarks", pf.initial[0]), ("fit", pf.result.params[0])):
        err[label] = np.linalg.norm(project_landmarks(model, p) - gt, axis=1).mean()
    out = {k: {"px": round(float(v), 3), "iod_pct": round(float(100 * v / iod), 3)} for k, v in err.items()}
    print("einstein, --landmarks auto: mean landmark error " + ", ".join(
        f"{k} {v['px']:.2f} px ({v['iod_pct']:.2f} % IOD)" for k, v in out.items()), flush=True)
    return out


def run_pairs(model, scan: RealScan, rows: list[dict], args, cache: Path) -> list[dict]:
    """Two photos of one person: consecutive conditions of this scan and half fitted jointly
    (one identity), scored NoW-style beside each photo fitted alone (its row)."""
    from mitsuface.fit.photos import Photo, fit_photos

    out = []
    for half in ("choose", "report"):
        rs = [r for r in rows if r["half"] == half]
        for a, b in zip(rs[0::2], rs[1::2]):
            cs = [draw_condition(scan.name, r["condition"]["seed"]) for r in (a, b)]
            photos = []
            for c in cs:
                photo, _, lm_true, *_ = render_condition(scan, c, cache)
                photos.append(Photo(photo, lm_true, f"{c.scan}_{c.seed}"))
            pf = fit_photos(model, photos, renderer=args.renderer, schedule=args.schedule_obj, seed=args.fit_seed)
            V = model.vertices(pf.result.params[0].coefficients).astype(np.float64)
            joint = float(np.median(scan_now_error(model, scan, V)))
            single = [r["fit"]["now"]["median"] for r in (a, b)]
            out.append({"scan": scan.name, "half": half, "seeds": [c.seed for c in cs], "joint_now": joint,
                        "single_now": single, "beats_both": joint < min(single)})
            print(f"pair {scan.name} {cs[0].seed},{cs[1].seed} ({half}): joint {joint:.3f}, alone "
                  f"{single[0]:.3f} / {single[1]:.3f}", flush=True)
    return out


def summarise_pairs(pairs: list[dict]) -> dict:
    """Per half: the share of pairs whose joint fit beats both photos fitted alone."""
    out = {}
    for half in ("choose", "report"):
        ps = [p for p in pairs if p["half"] == half]
        if ps:
            out[half] = {"pairs": len(ps), "beats_both_fraction": float(np.mean([p["beats_both"] for p in ps])),
                         "joint_minus_best_single_median": float(np.median([p["joint_now"] - min(p["single_now"])
                                                                            for p in ps]))}
    return out


def bootstrap_median(x: np.ndarray, n: int = 4000, level: float = 0.90, seed: int = 0) -> tuple[float, float]:
    """The ``level`` bootstrap interval of the median of ``x``."""
    x = np.asarray(x, np.float64)
    rng = np.random.default_rng(seed)
    meds = np.median(x[rng.integers(0, len(x), (n, len(x)))], axis=1)
    return float(np.percentile(meds, 50 * (1 - level))), float(np.percentile(meds, 50 * (1 + level)))


def summarise(rows: list[dict]) -> dict:
    """Per half: medians, the fit's record against its start and the others, intervals."""
    out = {}
    for half in ("choose", "report"):
        rs = [r for r in rows if r["half"] == half and "fit" in r]
        if not rs:
            continue
        fit = np.array([r["fit"]["now"]["median"] for r in rs])
        start = np.array([r["landmarks"]["now"]["median"] for r in rs])
        ungated = np.array([r.get("stage_now", {}).get("fine", np.nan) for r in rs])
        mean = np.array([r["mean_face"]["now"]["median"] for r in rs])
        diff = fit - start
        missed = [r for r in rows if r["half"] == half and "no_face" in r]
        s = {"conditions": len(rs), "no_face": len(missed), "fit_now_median": float(np.median(fit)),
             "landmarks_now_median": float(np.median(start)), "mean_face_now_median": float(np.median(mean)),
             "fit_minus_start_median": float(np.median(diff)), "fit_minus_start_90": bootstrap_median(diff),
             "fit_no_worse_fraction": float(np.mean(diff <= 0)), "fit_worst_excess_mm": float(diff.max()),
             "fit_below_mean_face_fraction": float(np.mean(fit < mean)),
             "ungated_minus_start_median": float(np.median(ungated - start)),
             "ungated_no_worse_fraction": float(np.mean(ungated - start <= 0)),
             "ungated_worst_excess_mm": float(np.max(ungated - start)),
             "light_deg_median": {k: float(np.median([r[k]["light_deg"] for r in rs])) for k in ("landmarks", "fit")},
             "within_2sigma_median": {k: float(np.median([r[k]["calibration"]["within_2sigma"] for r in rs]))
                                      for k in ("landmarks", "fit")}}
        if all("eos" in r for r in rs):
            eos = np.array([r["eos"]["now"]["median"] for r in rs])
            s["eos_now_median"] = float(np.median(eos))
            s["fit_below_eos_fraction"] = float(np.mean(fit < eos))
        if all("detector_landmark_px" in r for r in rs):
            s["detector_landmark_px_median"] = float(np.median([r["detector_landmark_px"] for r in rs]))
            s["fit_landmark_px_median"] = float(np.median([r["fit"]["landmark_px"] for r in rs]))
        out[half] = s
    return out


def markdown(rows: list[dict]) -> str:
    """The per-condition table of docs/bench_conditions.md (NoW medians in mm, light in degrees)."""
    head = ("| scan | seed | half | yaw, pitch | light az, el | K | ambient | focal | JPEG | full fit | ungated | "
            "landmark-only | eos-py | mean face | light error, fit | 2 sigma |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        c = r["condition"]
        if "no_face" in r:
            lines.append(f"| {c['scan']} | {c['seed']} | {r['half']} | the detector found no face |")
            continue
        eos = f"{r['eos']['now']['median']:.3f}" if "eos" in r else "-"
        ung = r.get("stage_now", {}).get("fine")
        lines.append(f"| {c['scan']} | {c['seed']} | {r['half']} | {c['yaw_deg']:+.0f}, {c['pitch_deg']:+.0f} | "
                     f"{c['light_az_deg']:+.0f}, {c['light_el_deg']:+.0f} | {c['cct_k']:.0f} | {c['ambient_ratio']:.2f} | "
                     f"x{c['focal_factor']:.2f} | {c['jpeg_quality']} | {r['fit']['now']['median']:.3f} | "
                     f"{'-' if ung is None else f'{ung:.3f}'} | {r['landmarks']['now']['median']:.3f} | {eos} | "
                     f"{r['mean_face']['now']['median']:.3f} | {r['fit']['light_deg']:.1f} | "
                     f"{r['fit']['calibration']['within_2sigma']:.2f} |")
    return "\n".join(lines)


def print_row(r: dict) -> None:
    c = r["condition"]
    if "no_face" in r:
        print(f"{c['scan']:5s} {c['seed']:3d} {r['half']:6s}: the detector found no face ({r['no_face']})", flush=True)
        return
    e = f" eos {r['eos']['now']['median']:.3f}" if "eos" in r else ""
    print(f"{c['scan']:5s} {c['seed']:3d} {r['half']:6s} yaw {c['yaw_deg']:+6.1f} pitch {c['pitch_deg']:+5.1f} "
          f"light {c['light_az_deg']:+5.0f},{c['light_el_deg']:+4.0f} {c['cct_k']:5.0f}K amb {c['ambient_ratio']:.2f} "
          f"f x{c['focal_factor']:.2f} q{c['jpeg_quality']}: NoW fit {r['fit']['now']['median']:.3f} "
          f"start {r['landmarks']['now']['median']:.3f} mean {r['mean_face']['now']['median']:.3f}{e}; "
          f"light {r['fit']['light_deg']:5.1f} deg; 2 sigma {r['fit']['calibration']['within_2sigma']:.2f}; "
          f"{r['fit_s']:.0f} s", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", nargs="+", default=["james", "lps"], choices=("james", "lps"))
    ap.add_argument("--n", type=int, default=24, help="conditions per scan: seeds 0..n-1")
    ap.add_argument("--seeds", type=int, nargs="*", default=None, help="these seeds instead of 0..n-1")
    ap.add_argument("--half", choices=("choose", "report", "both"), default="both")
    ap.add_argument("--landmarks", choices=("projected", "auto"), default="projected")
    ap.add_argument("--renderer", choices=("pbr", "phong"), default="pbr")
    ap.add_argument("--fit-seed", type=int, default=0)
    ap.add_argument("--no-eos", action="store_true")
    ap.add_argument("--einstein", action="store_true",
                    help="also fit einstein.jpg from the detector's landmarks, scored against einstein.pts")
    ap.add_argument("--pairs-of", metavar="JSON", default=None,
                    help="fit only the pairs, of the conditions (and their single fits) an earlier run wrote")
    ap.add_argument("--pairs", action="store_true",
                    help="also fit consecutive conditions of one scan and half as two photos of one person")
    ap.add_argument("--pictures", action="store_true", help="write <out>/<scan>_<seed>.png: photo | landmark-only | fit")
    ap.add_argument("--out", default=str(benchkit.OUT / "bench_conditions"))
    ap.add_argument("--json", default=None)
    ap.add_argument("--summarise", metavar="JSON", default=None,
                    help="only print the summary of the rows an earlier run wrote to JSON")
    ap.add_argument("--markdown", action="store_true", help="with --summarise: the per-condition table instead")
    benchkit.add_schedule_args(ap)
    args = ap.parse_args(argv)
    if args.summarise:
        rows = json.loads(Path(args.summarise).read_text())["rows"]
        print(markdown(rows) if args.markdown else json.dumps(summarise(rows), indent=1))
        return 0
    if not (SHARED / "scans").is_dir():
        print(f"needs {SHARED / 'scans'} (the shared data)", file=sys.stderr)
        return 2
    from mitsuface.data import load_default_model
    from mitsuface.render import choose_variant

    choose_variant()
    args.schedule_obj = benchkit.schedule_from_args(args)
    model = load_default_model()
    eos_fit = None
    if not args.no_eos:
        try:
            eos_fit = bench_real.Eos()
        except ImportError:
            print("eos-py not installed: no eos column", file=sys.stderr)
    seeds = args.seeds if args.seeds is not None else list(range(args.n))
    rows, pairs, cache = [], [], Path(args.out) / "cache"
    earlier = json.loads(Path(args.pairs_of).read_text())["rows"] if args.pairs_of else None
    for name in args.scans:
        scan = RealScan(model, name)
        if earlier is not None:
            rs = [r for r in earlier if r["condition"]["scan"] == name and r["condition"]["seed"] in seeds
                  and (args.half == "both" or r["half"] == args.half)]
            pairs += run_pairs(model, scan, rs, args, cache)
            continue
        for seed in seeds:
            c = draw_condition(name, seed)
            if args.half != "both" and c.half != args.half:
                continue
            rows.append(run_condition(model, scan, c, args, eos_fit, cache))
            print_row(rows[-1])
            if args.json:  # so far (a long run keeps what it measured)
                benchkit.write_result(args.json, {"run": benchkit.run_header(), "rows": rows, "partial": True})
        if args.pairs:
            pairs += run_pairs(model, scan, [r for r in rows if r["condition"]["scan"] == name], args, cache)
    summary = summarise(rows)
    if args.einstein:
        summary["einstein_auto"] = run_einstein_auto(model, args)
    if pairs:
        summary["pairs"] = summarise_pairs(pairs)
    print(json.dumps(summary, indent=1))
    if args.json:
        benchkit.write_result(args.json, {"run": benchkit.run_header(), "rows": rows, "pairs": pairs,
                                          "summary": summary})
    return 0


if __name__ == "__main__":
    sys.exit(main())
