"""Derive the MediaPipe 478 -> iBUG 68 landmark map: mitsuface/data/mediapipe_ibug68.json.

Nothing is copied from anyone's hand-made table.  The map is learnt from renders whose
iBUG landmarks are known exactly:

1. **Renders.** Faces of the default model (random identity, colour and a sparse random
   expression from the model's prior, ``random_face``) rendered by Mitsuba (PBR, ``direct``
   integrator) at random poses (yaw within +-``--max-yaw`` degrees, pitch +-12 deg, roll
   +-9 deg), distances and directed-light directions, composited over a random flat
   background.  The mesh has open eyes and mouth; the holes are painted with an eyeball
   (sclera and a dark iris disk) and a dark mouth interior inside the projected eye and
   inner-lip polygons, so that MediaPipe sees eyes rather than background.  The ground truth
   is the projection of the model's own 68 iBUG vertices (``model.ibug68``) with the same
   camera (``params.project_points``), i.e. the landmark definition the fitter uses (jaw
   points included: fixed vertices, which the landmark fit slides along the outline).
   Half the renders are at 512^2 and half at 256^2 (same framing), so that a constant
   pixel offset of MediaPipe's coordinate convention can be told from a face-scale error.
2. **MediaPipe** (:class:`mitsuface.landmarks.detect.MediaPipeDetector.detect_mesh`, the shipped
   bundle) on each render; renders where it finds no face are counted and dropped.
3. **Fit.** For each iBUG point, its ``K`` nearest MediaPipe points (mean distance over the
   renders, in inter-ocular units) and non-negative weights summing to one minimising the
   squared error over the renders (each render's residuals divided by its inter-ocular
   distance), plus one global 2-D pixel offset (alternating with the weights).  Non-negative
   affine weights keep each iBUG point inside the hull of its MediaPipe neighbours, so noise
   is never amplified and the map commutes with similarity transforms.  ``K`` is chosen on
   held-out renders (every 4th render is held out).
4. **Check** on real photographs when ``../shared/data`` is present: ``einstein.jpg``
   against its 68 ground-truth points and the demo photo against its dlib-made points
   (reported, never fitted on).

Usage::

    python scripts/derive_mediapipe_ibug68.py [--n 96] [--seed 0] [--cache /tmp/mp_renders.npz]
        [--out mitsuface/data/mediapipe_ibug68.json] [--shared ../shared/data]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mitsuface.data import data_path, load_default_model  # noqa: E402
from mitsuface.landmarks.detect import MP_BUNDLE, MediaPipeDetector  # noqa: E402
from mitsuface.landmarks.mediapipe_ibug68 import MAPPING_FILE, LandmarkMapping  # noqa: E402

EYE_L, EYE_R, INNER_LIPS = list(range(36, 42)), list(range(42, 48)), list(range(60, 68))


def iod(points68: np.ndarray) -> float:
    """Inter-ocular distance: between the eye centres (mean of each eye's six points)."""
    return float(np.linalg.norm(points68[36:42].mean(0) - points68[42:48].mean(0)))


def _polygon_mask(points: np.ndarray, w: int, h: int, grow: float) -> np.ndarray:
    c = points.mean(0)
    p = c + grow * (points - c)
    im = Image.new("L", (w, h), 0)
    ImageDraw.Draw(im).polygon([tuple(map(float, q)) for q in p], fill=1)
    return np.asarray(im, bool)


def paint_holes(rgb: np.ndarray, alpha: np.ndarray, lm: np.ndarray, bg: np.ndarray,
                rng: np.random.Generator) -> np.ndarray:
    """Composite over ``bg``; eye and mouth holes (alpha < 0.5 inside the projected eye and
    inner-lip polygons, grown 1.4x) get an eyeball and a dark mouth interior."""
    h, w = alpha.shape
    out = rgb + (1.0 - alpha[..., None]) * bg
    hole = alpha < 0.5
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    iris = rng.uniform(0.02, 0.12) * np.array([1.0, 0.8, 0.6])
    for eye in (EYE_L, EYE_R):
        e = lm[eye]
        m = _polygon_mask(e, w, h, 1.4) & hole
        width = np.linalg.norm(e[3] - e[0])
        c = e.mean(0)
        disk = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 < (0.21 * width) ** 2
        out[m] = np.array([0.55, 0.52, 0.50])
        out[m & disk] = iris
    m = _polygon_mask(lm[INNER_LIPS], w, h, 1.4) & hole
    out[m] = np.array([0.03, 0.01, 0.01])
    return out


def make_renders(n: int, seed: int, max_yaw_deg: float):
    """(images sRGB uint8 list, ground-truth (n, 68, 2), meta list)."""
    from mitsuface.io.image import srgb_encode
    from mitsuface.model.synthesis import random_face
    from mitsuface.params import Camera, Illumination, Pose, RenderParameters, project_points
    from mitsuface.render import choose_variant

    choose_variant()
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    model = load_default_model()
    rng = np.random.default_rng(seed)
    renderers = {}
    images, gts, meta = [], [], []
    for i in range(n):
        res = 512 if i % 2 == 0 else 256
        cam = Camera(res, res, 1400.0 * res / 512)
        if res not in renderers:
            renderers[res] = FaceRenderer(model, cam, RenderSettings(renderer="pbr", integrator="direct", spp=8))
        face = random_face(model, rng, expression_scale=1.0)
        yaw = np.radians(rng.uniform(-max_yaw_deg, max_yaw_deg))
        pitch, roll = np.radians(rng.uniform(-12, 12)), np.radians(rng.uniform(-9, 9))
        z = rng.uniform(-1400.0, -950.0)
        t = (rng.uniform(-0.03, 0.03) * -z, rng.uniform(-0.03, 0.03) * -z, z)
        amb = rng.uniform(0.25, 0.6)
        ill = Illumination((amb,) * 3, (rng.uniform(1.0, 2.2),) * 3, np.radians(rng.uniform(-60, 60)),
                           np.radians(rng.uniform(-20, 45)))
        p = RenderParameters(face, Pose(yaw, pitch, roll, t), cam, ill)
        rgb, alpha = renderers[res].render_numpy(p, seed=i)
        lm = project_points(p.pose.transform(model.vertices(face)[model.ibug68]), cam)
        bg = rng.uniform(0.03, 0.5) * rng.uniform(0.7, 1.0, 3)
        img = paint_holes(rgb, alpha, lm, bg, rng)
        images.append(np.round(np.clip(srgb_encode(img), 0, 1) * 255).astype(np.uint8))
        gts.append(lm)
        meta.append({"res": res, "yaw_deg": float(np.degrees(yaw))})
    return images, np.array(gts), meta


def choose_neighbours(mp: np.ndarray, gt: np.ndarray, scale: np.ndarray, k: int) -> np.ndarray:
    """(68, k) ids of the k MediaPipe points nearest each iBUG point (mean over renders)."""
    d = np.linalg.norm(mp[:, None, :, :] - gt[:, :, None, :], axis=-1) / scale[:, None, None]
    return np.argsort(d.mean(0), axis=1)[:, :k]


def fit_weights(mp: np.ndarray, gt: np.ndarray, scale: np.ndarray, idx: np.ndarray,
                offset: np.ndarray) -> np.ndarray:
    """Non-negative, sum-to-one weights per iBUG point (NNLS with a heavy sum row)."""
    from scipy.optimize import nnls

    k = idx.shape[1]
    W = np.zeros(idx.shape)
    for i in range(68):
        A = mp[:, idx[i], :] / scale[:, None, None]             # (r, k, 2)
        A = np.concatenate([A[:, :, 0], A[:, :, 1]], 0)          # (2r, k)
        b = (gt[:, i, :] - offset) / scale[:, None]
        b = np.concatenate([b[:, 0], b[:, 1]], 0)
        lam = 1e3
        A = np.vstack([A, lam * np.ones((1, k))])
        b = np.concatenate([b, [lam]])
        w, _ = nnls(A, b)
        W[i] = w / w.sum()
    return W


def fit_mapping(mp, gt, scale, k, iterations=4):
    idx = choose_neighbours(mp, gt, scale, k)
    offset = np.zeros(2)
    for _ in range(iterations):
        W = fit_weights(mp, gt, scale, idx, offset)
        pred = np.einsum("ik,rikd->rid", W, mp[:, idx, :])
        offset = (gt - pred).reshape(-1, 2).mean(0)
    return idx, W, offset


def errors(mapping_idx, W, offset, mp, gt):
    pred = np.einsum("ik,rikd->rid", W, mp[:, mapping_idx, :]) + offset
    return np.linalg.norm(pred - gt, axis=-1)                   # (r, 68) px


def check_photos(mapping: LandmarkMapping, shared: Path) -> dict:
    from mitsuface.io.landmarks import read_pts
    from mitsuface.landmarks.detect import choose_detection

    det = MediaPipeDetector(mapping=mapping)
    out = {}
    cases = [("einstein", shared / "images/einstein.jpg", shared / "images/einstein.pts", "ground truth"),
             ("astronaut", data_path("astronaut.png"), data_path("astronaut.pts"), "dlib-made")]
    for name, img_p, pts_p, kind in cases:
        if not Path(img_p).exists():
            continue
        with Image.open(img_p) as im:
            img = np.asarray(im.convert("RGB"))
        ref = read_pts(pts_p)
        found = det.detect(img)
        if not found:
            out[name] = {"reference": kind, "found": False}
            continue
        best, _ = choose_detection(found, img.shape)
        e = np.linalg.norm(best.points - ref, axis=1)
        out[name] = {"reference": kind, "mean_px": round(float(e.mean()), 3),
                     "mean_pct_iod": round(float(100 * e.mean() / iod(ref)), 2),
                     "median_px": round(float(np.median(e)), 3),
                     "jaw_mean_px": round(float(e[:17].mean()), 3),
                     "inner_mean_px": round(float(e[17:].mean()), 3),
                     "mean_offset_px": [round(float(v), 3) for v in (best.points - ref).mean(0)]}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=96, help="renders")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-yaw", type=float, default=30.0, help="degrees")
    ap.add_argument("--k", type=int, nargs="+", default=[3, 4, 6, 8, 12], help="neighbour counts to try")
    ap.add_argument("--cache", type=Path, default=None, help="npz of renders' points (reused if present)")
    ap.add_argument("--save-renders", type=Path, default=None, help="folder for the first renders (PNG)")
    ap.add_argument("--out", type=Path, default=ROOT / "mitsuface" / "data" / MAPPING_FILE)
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared" / "data")
    a = ap.parse_args(argv)

    t0 = time.perf_counter()
    if a.cache is not None and a.cache.exists():
        z = np.load(a.cache)
        mp, gt, res, n_renders = z["mp"], z["gt"], z["res"], int(z["n_renders"])
    else:
        images, gts, meta = make_renders(a.n, a.seed, a.max_yaw)
        det = MediaPipeDetector(mapping=LandmarkMapping(np.zeros((68, 1), int), np.ones((68, 1)), {}))
        mps, keep = [], []
        for i, img in enumerate(images):
            if a.save_renders is not None and i < 8:
                a.save_renders.mkdir(parents=True, exist_ok=True)
                Image.fromarray(img).save(a.save_renders / f"render_{i:02d}.png")
            faces = det.detect_mesh(img)
            if faces:
                mps.append(faces[0].points[:, :2])
                keep.append(i)
        n_renders = len(images)
        mp, gt = np.array(mps), gts[keep]
        res = np.array([meta[i]["res"] for i in keep])
        if a.cache is not None:
            np.savez(a.cache, mp=mp, gt=gt, res=res, n_renders=n_renders)
    print(f"renders: {n_renders}, MediaPipe found a face in {len(mp)} ({time.perf_counter() - t0:.0f} s)")
    if len(mp) < 16:
        raise SystemExit("too few renders with a detected face to fit the map")
    scale = np.array([iod(g) for g in gt])

    held = np.arange(len(mp)) % 4 == 3
    tr = ~held
    scores = {}
    for k in a.k:
        idx, W, off = fit_mapping(mp[tr], gt[tr], scale[tr], k)
        e = errors(idx, W, off, mp[held], gt[held]) / scale[held, None]
        scores[k] = float(100 * e.mean())
        print(f"K={k}: held-out mean error {scores[k]:.2f} % of the inter-ocular distance")
    k = min(scores, key=scores.get)
    idx, W, off = fit_mapping(mp, gt, scale, k)
    e = errors(idx, W, off, mp, gt)
    by_res = {int(r): round(float((e[res == r] / scale[res == r, None]).mean() * 100), 2) for r in np.unique(res)}
    pred = np.einsum("ik,rikd->rid", W, mp[:, idx, :]) + off
    off_by_res = {int(r): [round(float(v), 3) for v in (gt - pred)[res == r].reshape(-1, 2).mean(0)]
                  for r in np.unique(res)}
    fit = {"renders": int(n_renders), "renders_with_face": int(len(mp)), "seed": a.seed,
           "max_yaw_deg": a.max_yaw, "k": int(k),
           "held_out_mean_pct_iod_by_k": {str(kk): round(v, 2) for kk, v in scores.items()},
           "train_mean_px": round(float(e.mean()), 3),
           "train_mean_pct_iod": round(float(100 * (e / scale[:, None]).mean()), 2),
           "train_mean_pct_iod_by_resolution": by_res,
           "residual_offset_px_by_resolution": off_by_res,
           "per_point_mean_pct_iod": [round(float(v), 2) for v in 100 * (e / scale[:, None]).mean(0)]}
    bundle = data_path(MP_BUNDLE)
    model = load_default_model()
    meta = {"source": "scripts/derive_mediapipe_ibug68.py",
            "description": "iBUG-68 point i = sum_k weights[i][k] * MediaPipe point indices[i][k] "
                           "(internal pixel coordinates: MediaPipe's normalised x * width, y * height) "
                           "+ offset_px",
            "model_id": model.id, "bundle": MP_BUNDLE,
            "bundle_sha256": hashlib.sha256(bundle.read_bytes()).hexdigest(),
            "offset_px": [round(float(v), 4) for v in off], "fit": fit}
    mapping = LandmarkMapping(idx, W, meta)
    if a.shared.exists():
        meta["check_on_photos"] = check_photos(mapping, a.shared)
        mapping = LandmarkMapping(idx, W, meta)
    a.out.write_text(json.dumps(mapping.to_dict(), indent=1) + "\n")
    print(json.dumps({k: v for k, v in meta.items() if k != "fit"} | {"fit": {kk: vv for kk, vv in fit.items()
                                                                            if kk != "per_point_mean_pct_iod"}},
                     indent=1))
    print(f"wrote {a.out} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
