"""Benchmark of the illumination-corrected texture on synthetic faces with detail the model
cannot hold, and on the real scan.

Each synthetic face: a random face of the default model (shape, colour, a little
expression), a skin tone from light to dark across the faces (the colour model's albedo
scaled towards dark skin, blue more than red), and a ground-truth albedo texture
(--truth-size, default 1024^2) = that albedo x detail: pores (fine noise), freckles,
moles, blotches (low-frequency redness) and eyebrow hair strokes along the brows.  The
face is path traced (``integrator="path"``) at --size px under a random light and yaw,
its true landmarks get 1 px noise, and it is fitted by mitsuface's own pipeline
(``fit_photos``, --schedule-scale x the default schedule ending at --fit-res).  Then the
texture (--tex-size) is made four ways:

* ``model``   -- the fitted colour model's albedo (what a fit gave before this issue);
* ``naive``   -- the photo unprojected as albedo where the camera sees a texel (colour
  transform undone, no shading division), the model elsewhere;
* ``divide``  -- the shading divided out wherever the camera sees the texel, no confidence
  weighting and no tone field (``ExtractionSettings(blend="none")``);
* ``full``    -- the full method, the default (confidence blending, tone-field fallback,
  push-pull fill);
* ``detail``  -- the full method with ``ExtractionSettings(detail_radius=1/64)`` (see there:
  in effect it softens the photo's structure of 2-4 texels at R = 256);
* ``refined`` -- the full method's texture refined by differentiable rendering against the
  photos (8 ISRA steps, :func:`mitsuface.texture.multi.refine_from_fit`);
* ``truth``   -- not a method but a bound: the ground-truth texture itself on the *fitted*
  face (shape, pose, light), scaled per colour channel to the full method's level in the
  texels it sees (the albedo's scale is the fitted light's to choose).  What a perfect
  extraction could give with the fit's geometry and light: the part of the relit error
  that no texture can remove.  (On the scan it is not computed: its texture lies on
  another mesh.)

(PSNR and SSIM are given as they are, after the best gain per colour channel in the face
region ("gain-aligned"): from one photo the albedo's scale cannot be told from the light's,
and "relative": each face -- the truth and the reconstruction alike -- relit by lights
scaled by its own photo's directed light (mean irradiance / 2.4; the environment map too),
as ``mitsuface relight`` scales a light given without RGB: the exposure of the photo, not
an absolute irradiance, is what one photo tells.)

Reported per method: the albedo error (mean abs, linear RGB) against the truth in the
*visible* texels (full method's confidence > 0.5) and in the *filled* ones (inside the
layout's inner island, confidence 0); relit PSNR (peak 1, linear) and SSIM (luminance,
7x7 box window) in the face region (both renders' alpha = 1, inside the landmark face
polygon) when the true face (true shape, true texture) and the reconstruction (fitted
shape, the method's texture), both path traced with ``render_textured``, are seen under
three new lights (a side light, a coloured light, the shipped sky environment map) and at
two new poses (yaw +35 / -30 degrees from the photo's, pitch 0 / 10).  The same for
Phong-baseline fits (the targets stay path traced; the relit renders of the reconstruction
use the path tracer), and for a two-photo fit (the face seen from -yaw as well, another
light) against the one-photo fit of the same faces.  Also the extraction time at 1024^2.

``--oracle``: the textures are extracted with the *true* parameters instead of a fit (what
the extraction gives when the fit is exact: separates the method from the fit's errors).

``--scan``: the real scan ``../shared/data/scans/james`` (its own texture is the truth)
rendered by the path tracer, fitted, textured, and the scan and the reconstruction
relit under the same new lights and poses (PSNR in the face region, model albedo against
the extracted texture).

The fits' schedule: ``default_schedule(--fit-res)``, or the benches' own schedule options
(``benchkit.add_schedule_args``: ``--schedule FILE.toml``, ``--schedule-scale F`` -- 0.3 with
``--quick`` --, ``--set STAGE.KEY=VALUE``, ``--drop STAGE``).

Usage::

    nice -n 5 .venv/bin/python scripts/bench_texture.py --n 16 --json out/bench_texture.json
    .venv/bin/python scripts/bench_texture.py --n 2 --quick        # smoke test
    .venv/bin/python scripts/bench_texture.py --n 2 --quick --set fine.iterations=0 --extraction tone_reach=0
"""
from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np

import benchkit
from benchkit import psnr, ssim_lum

METHODS = ("model", "naive", "divide", "full", "detail", "refined", "truth")
DETAIL_RADIUS = 1.0 / 64
"""The ``detail`` method's ``ExtractionSettings.detail_radius``."""
REFERENCE_IRRADIANCE = 2.4
"""The relative protocol's unit: a new light of irradiance X is X / 2.4 times the photo's
directed light (the benchmark's photo lights are 1.8-3.0)."""
CONDITIONS = ("side", "coloured", "envmap", "pose_a", "pose_b")


# --------------------------------------------------------------------------- truth
def detail_texture(model, c, rng, size: int, tone: float) -> tuple[np.ndarray, np.ndarray]:
    """(truth albedo, the colour model's albedo with the same tone) at size^2."""
    from mitsuface.imaging import box_blur
    from mitsuface.model.uv import UVLayout
    from mitsuface.texture.extract import model_albedo_texture

    base = model_albedo_texture(model, c, size).astype(np.float64)
    toned = base * np.array([tone, tone ** 1.15, tone ** 1.35])
    R = size
    mult = np.ones((R, R, 3))
    # pores: fine noise
    pores = box_blur(rng.normal(0, 1, (R, R)), 1)
    mult *= (1.0 + 0.10 * pores / max(pores.std(), 1e-9))[..., None]
    # blotches: low-frequency redness
    bl = box_blur(box_blur(rng.normal(0, 1, (R // 8, R // 8)), 3), 2)
    bl = np.kron(bl / max(bl.std(), 1e-9), np.ones((8, 8)))[:R, :R]
    mult *= 1.0 + 0.06 * bl[..., None] * np.array([1.0, -0.6, -0.6])
    yy, xx = np.mgrid[0:R, 0:R]
    lay = UVLayout.from_model(model)

    def spot(cx, cy, r, factor):
        d2 = (xx - cx) ** 2 + (yy - cy) ** 2
        w = np.exp(-d2 / (2 * r * r))[..., None]
        return 1.0 - w * (1.0 - np.asarray(factor))

    # freckles and moles on the inner face (uv island of the face: u 0.2-0.8, v 0.3-0.85)
    for _ in range(int(rng.integers(40, 120))):
        cx, cy = rng.uniform(0.2, 0.8) * R, (1 - rng.uniform(0.3, 0.85)) * R
        mult *= spot(cx, cy, rng.uniform(1.0, 2.2) * R / 1024, (0.72, 0.66, 0.62))
    for _ in range(int(rng.integers(2, 5))):
        cx, cy = rng.uniform(0.25, 0.75) * R, (1 - rng.uniform(0.35, 0.8)) * R
        mult *= spot(cx, cy, rng.uniform(3.0, 5.0) * R / 1024, (0.3, 0.25, 0.22))
    # eyebrow hair: short dark strokes along the brow landmarks' UVs
    uv_of_vertex = np.zeros((model.n_vertices, 2))
    uv_of_vertex[lay.uv_vertex] = lay.uv
    brows = uv_of_vertex[model.ibug68[17:27]]
    hair = np.zeros((R, R))
    for k in range(2):
        pts = brows[5 * k:5 * k + 5]
        for _ in range(260):
            t = rng.uniform(0, 4)
            i = int(t)
            p = pts[i] + (pts[min(i + 1, 4)] - pts[i]) * (t - i)
            p = p + rng.normal(0, 0.006, 2)
            ang = rng.uniform(-0.5, 0.5) + (0.3 if k == 0 else -0.3)
            for s in np.linspace(0, 0.012, 10):
                q = p + s * np.array([math.cos(ang), math.sin(ang)])
                jx, iy = int(q[0] * R), int((1 - q[1]) * R)
                if 0 <= jx < R and 0 <= iy < R:
                    hair[iy, jx] = 1.0
    hair = np.clip(box_blur(hair, max(1, R // 1024)) * 2.0, 0, 1)
    mult *= (1.0 - 0.8 * hair)[..., None]
    truth = np.clip(toned * mult, 0.0, 1.0)
    return truth.astype(np.float32), np.clip(toned, 0, 1).astype(np.float32)


def sample_case(model, seed: int, i: int, n: int, args):
    from mitsuface.fit.landmark_fit import default_camera_for_image
    from mitsuface.model.synthesis import random_face
    from mitsuface.params import ColorTransform, Illumination, Pose, RenderParameters

    rng = np.random.default_rng(seed)
    c = random_face(model, rng, expression_scale=0.2)
    c = c.replace(expression=np.clip(c.expression, 0.0, 0.6))
    tone = float(np.linspace(1.0, 0.28, max(n, 2))[i % max(n, 2)])
    truth_tex, toned = detail_texture(model, c, rng, args.truth_size, tone)
    d2r = math.pi / 180
    cam = default_camera_for_image(args.size, args.size)
    yaw = rng.uniform(-30, 30) * d2r
    pose = Pose(yaw, rng.uniform(-6, 6) * d2r, rng.uniform(-4, 4) * d2r,
                (rng.uniform(-10, 10), rng.uniform(-10, 10), -rng.uniform(440, 480)))
    il = Illumination((rng.uniform(0.2, 0.45),) * 3, (rng.uniform(1.8, 3.0),) * 3,
                      rng.uniform(-50, 50) * d2r, rng.uniform(-10, 40) * d2r)
    ct = ColorTransform(gains=tuple(rng.uniform(0.9, 1.1, 3)))
    truth = RenderParameters(c, pose, cam, il, color_transform=ct, model_id=model.id)
    second = truth.replace(pose=Pose(-0.8 * yaw - 0.3 * np.sign(yaw), pose.elevation_rad, -pose.roll_rad,
                                     pose.translation_mm),
                           illumination=Illumination(il.ambient_rgb, il.directed_rgb, -il.light_azimuth_rad * 0.7,
                                                     il.light_elevation_rad))
    noise = rng.normal(0, 1.0, (2, 68, 2))
    return truth, second, truth_tex, tone, noise


def photo_of(model, p, tex, noise, spp, seed):
    from mitsuface.fit.photos import Photo
    from mitsuface.params import project_points
    from mitsuface.render.albedo_source import TextureAlbedo
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    r = FaceRenderer(model, p.camera, RenderSettings(renderer="pbr", integrator="path", spp=spp),
                     albedo=TextureAlbedo(tex))
    rgb, alpha = r.render_numpy(p, seed=seed)
    img = rgb * alpha[..., None] + 0.2 * (1 - alpha[..., None])
    lm = project_points(p.pose.transform(model.vertices(p.coefficients)[model.ibug68]), p.camera) + noise
    return Photo(np.clip(img, 0, None).astype(np.float32), lm, f"face_{seed}")


# --------------------------------------------------------------------------- new lights and poses
def conditions(p, d2r=math.pi / 180, scale: float = 1.0):
    """The new lights and poses; ``scale`` multiplies every light (and the environment map)."""
    from mitsuface.params import Pose
    from mitsuface.render.relight import Light

    env = str(benchkit.ROOT / "scenes" / "sky_envmap.exr")
    ps = p.pose

    def posed(dyaw, pitch):
        return Pose(ps.azimuth_rad + dyaw * d2r, pitch * d2r, 0.0, ps.translation_mm)

    def light(az, el, rgb):
        return Light(az, el, tuple(scale * x for x in rgb))

    return {
        "side": (None, dict(lights=[light(75, 10, (2.5, 2.5, 2.5))])),
        "coloured": (None, dict(lights=[light(-35, 25, (2.8, 1.8, 1.0))])),
        "envmap": (None, dict(lights=[], envmap=env, envmap_scale=scale)),
        "pose_a": (posed(35, 0), dict(lights=[light(20, 20, (2.2, 2.2, 2.2))])),
        "pose_b": (posed(-30, 10), dict(lights=[light(-10, 30, (2.2, 2.2, 2.2))])),
    }


def relative_scale(p) -> float:
    return float(np.mean(p.illumination.directed_rgb)) / REFERENCE_IRRADIANCE


def relit_scores(model, truth, truth_tex, fitted, textures, args, seed):
    """PSNR/SSIM per condition and method."""
    from mitsuface.imaging import face_region_mask
    from mitsuface.params import project_points
    from mitsuface.render.relight import render_textured

    cam = truth.camera.scaled(args.eval_size)
    out = {m: {} for m in textures}
    ct, cf = conditions(truth), conditions(fitted)
    ct_rel, cf_rel = conditions(truth, scale=relative_scale(truth)), conditions(fitted, scale=relative_scale(fitted))
    for k, (pose_t, kw) in ct.items():
        pose_f = cf[k][0]
        t = truth if pose_t is None else truth.replace(pose=pose_t)
        f = fitted if pose_f is None else fitted.replace(pose=pose_f)
        gt, ga = render_textured(model, t, truth_tex, camera=cam, spp=args.eval_spp, seed=seed, extras=False, **kw)
        gt_rel, _ = render_textured(model, t, truth_tex, camera=cam, spp=args.eval_spp, seed=seed + 2,
                                    extras=False, **ct_rel[k][1])
        lm = project_points(t.pose.transform(model.vertices(t.coefficients)[model.ibug68]), cam)
        region = face_region_mask(lm, cam.width_px, cam.height_px) > 0.5
        for m, tex in textures.items():
            rr, ra = render_textured(model, f.replace(camera=cam), tex, camera=cam, spp=args.eval_spp,
                                     seed=seed + 1, extras=False, **kw)
            rr_rel, _ = render_textured(model, f.replace(camera=cam), tex, camera=cam, spp=args.eval_spp,
                                        seed=seed + 3, extras=False, **cf_rel[k][1])
            mask = region & (ga > 0.999) & (ra > 0.999)
            # the best gain per channel: one photo cannot tell the albedo's scale from the
            # light's (a darker face under a brighter light looks the same), so every
            # method's relit image carries that global factor
            g = (gt[mask] * rr[mask]).sum(0) / np.maximum((rr[mask] ** 2).sum(0), 1e-12)
            out[m][k] = {"psnr": psnr(gt, rr, mask), "ssim": ssim_lum(gt, rr, mask),
                         "psnr_aligned": psnr(gt, rr * g, mask), "ssim_aligned": ssim_lum(gt, rr * g, mask),
                         "psnr_relative": psnr(gt_rel, rr_rel, mask), "ssim_relative": ssim_lum(gt_rel, rr_rel, mask)}
    return out


def method_textures(model, photos, fitted_params, renderer, args):
    from mitsuface.texture.extract import ExtractionSettings, model_albedo_texture
    from mitsuface.texture.multi import extract_from_fit

    R = args.tex_size
    base = {"resolution": R, "ambient_spp": args.ambient_spp, **args.extraction}
    s_full = ExtractionSettings(**base)
    s_none = ExtractionSettings(**{**base, "blend": "none"})
    imgs = [ph.image for ph in photos]
    lms = [ph.landmarks for ph in photos]
    t0 = time.perf_counter()
    full = extract_from_fit(model, imgs, fitted_params, lms, renderer=renderer, settings=s_full)
    t_full = time.perf_counter() - t0
    none = extract_from_fit(model, imgs, fitted_params, lms, renderer=renderer, settings=s_none)
    detail = extract_from_fit(model, imgs, fitted_params, lms, renderer=renderer,
                              settings=ExtractionSettings(**{**base, "detail_radius": DETAIL_RADIUS}))
    M = model_albedo_texture(model, fitted_params[0].coefficients, R)
    # naive: the photo where seen, colour transform undone (gains/offsets), model elsewhere
    g = np.asarray(fitted_params[0].color_transform.gains)
    o = np.asarray(fitted_params[0].color_transform.offsets)
    seen = full.lit.max(-1) > 0
    naive = np.where(seen[..., None], np.clip((full.lit - o) / g, 0, 1), M)
    from mitsuface.texture.maps import fill_empty_texels

    naive = fill_empty_texels(np.where(full.covered[..., None], naive, 0), full.covered)
    from mitsuface.texture.multi import refine_from_fit

    refined, _ = refine_from_fit(model, imgs, fitted_params, lms, full.albedo, renderer=renderer)
    return ({"model": M, "naive": naive, "divide": none.albedo, "full": full.albedo, "detail": detail.albedo,
             "refined": refined}, full, t_full)


def truth_at(truth_tex, R):
    """The true texture at the methods' resolution R^2 (box average)."""
    f = truth_tex.shape[0] // R
    return truth_tex.reshape(R, f, R, f, 3).mean(axis=(1, 3))


def truth_at_fit_scale(truth_tex, full, R):
    """The bound ``truth``: the true texture at R^2, times the per-channel ratio of the full
    method's albedo to it over the texels the photo sees well."""
    T = truth_at(truth_tex, R)
    vis = full.confidence > 0.5
    k = np.median(full.albedo[vis] / np.maximum(T[vis], 1e-4), axis=0) if vis.any() else np.ones(3)
    return np.clip(T * k, 0.0, 1.0).astype(np.float32)


def albedo_errors(textures, full, truth_tex, model, R):
    T = truth_at(truth_tex, R)
    inner = np.zeros((R, R), bool)
    inner[int(0.13 * R):int(0.87 * R), int(0.12 * R):int(0.88 * R)] = True  # the face island's box
    vis = full.confidence > 0.5
    filled = full.covered & (full.confidence == 0) & inner
    return {m: {"visible": float(np.abs(t - T)[vis].mean()),
                "filled": float(np.abs(t - T)[filled].mean()) if filled.any() else float("nan")}
            for m, t in textures.items()}


def fit_one(model, photos, renderer, schedule, seed):
    from mitsuface.fit.photos import fit_photos

    t0 = time.perf_counter()
    pf = fit_photos(model, photos, renderer=renderer, schedule=schedule, seed=seed)
    return pf, time.perf_counter() - t0


def run_face(model, i, args, renderer, schedule, two_photo=False):
    seed = 1000 * args.seed + i
    truth, second, truth_tex, tone, noise = sample_case(model, seed, i, args.n, args)
    photos = [photo_of(model, truth, truth_tex, noise[0], args.spp, seed)]
    if two_photo:
        photos.append(photo_of(model, second, truth_tex, noise[1], args.spp, seed + 7))
    if args.oracle:  # the true parameters as the "fit": the method's ceiling, free of fit errors
        fitted, t_fit = (truth, second)[:len(photos)], 0.0
    else:
        pf, t_fit = fit_one(model, photos, renderer, schedule, seed)
        fitted = pf.result.params
    textures, full, t_ex = method_textures(model, photos, fitted, renderer, args)
    textures["truth"] = truth_at_fit_scale(truth_tex, full, args.tex_size)
    res = {"face": i, "tone": tone, "renderer": renderer, "photos": len(photos), "fit_s": round(t_fit, 1),
           "extract_s": round(t_ex, 2), "albedo": albedo_errors(textures, full, truth_tex, model, args.tex_size),
           "relit": relit_scores(model, truth, truth_tex, fitted[0], textures, args, seed + 11)}
    if args.save_dir and i < 4:
        from mitsuface.io.image import write_png

        d = Path(args.save_dir)
        d.mkdir(parents=True, exist_ok=True)
        tag = f"{renderer}_{len(photos)}_{i:02d}"
        T = truth_at(truth_tex, args.tex_size)
        write_png(d / f"{tag}_textures.png", np.concatenate([T] + [textures[m] for m in METHODS], axis=1))
        write_png(d / f"{tag}_photo.png", photos[0].image)
    return res


def summarise(rows):
    out = {}
    for m in METHODS:
        s = {"albedo_visible": float(np.median([r["albedo"][m]["visible"] for r in rows])),
             "albedo_filled": float(np.nanmedian([r["albedo"][m]["filled"] for r in rows]))}
        allp = [np.mean([r["relit"][m][k]["psnr"] for k in CONDITIONS]) for r in rows]
        s["relit_psnr_median"] = float(np.median(allp))
        s["relit_psnr_aligned_median"] = float(np.median(
            [np.mean([r["relit"][m][k]["psnr_aligned"] for k in CONDITIONS]) for r in rows]))
        s["relit_ssim_aligned_median"] = float(np.median(
            [np.mean([r["relit"][m][k]["ssim_aligned"] for k in CONDITIONS]) for r in rows]))
        s["relit_ssim_median"] = float(np.median([np.mean([r["relit"][m][k]["ssim"] for k in CONDITIONS]) for r in rows]))
        for q in ("psnr", "ssim"):
            s[f"relit_{q}_relative_median"] = float(np.median(
                [np.mean([r["relit"][m][k][f"{q}_relative"] for k in CONDITIONS]) for r in rows]))
        for k in CONDITIONS:
            s[f"psnr_{k}"] = float(np.median([r["relit"][m][k]["psnr"] for r in rows]))
        out[m] = s
    gain = [np.mean([r["relit"]["full"][k]["psnr"] - r["relit"]["model"][k]["psnr"] for k in CONDITIONS]) for r in rows]
    out["full_minus_model_psnr_median"] = float(np.median(gain))
    gain_a = [np.mean([r["relit"]["full"][k]["psnr_aligned"] - r["relit"]["model"][k]["psnr_aligned"]
                       for k in CONDITIONS]) for r in rows]
    out["full_minus_model_psnr_aligned_median"] = float(np.median(gain_a))
    for m in ("full", "detail", "refined", "truth"):
        out[f"{m}_minus_model_psnr_relative_median"] = float(np.median(
            [np.mean([r["relit"][m][k]["psnr_relative"] - r["relit"]["model"][k]["psnr_relative"]
                      for k in CONDITIONS]) for r in rows]))
    return out


def print_table(title, summ):
    print(f"\n## {title}")
    print("| method | albedo err visible | albedo err filled | relit PSNR | relit SSIM | relit PSNR gain-aligned | "
          "relit SSIM gain-aligned | relit PSNR relative | relit SSIM relative | "
          + " | ".join(f"PSNR {k}" for k in CONDITIONS) + " |")
    print("|---" * (9 + len(CONDITIONS)) + "|")
    for m in METHODS:
        s = summ[m]
        print(f"| {m} | {s['albedo_visible']:.4f} | {s['albedo_filled']:.4f} | {s['relit_psnr_median']:.2f} | "
              f"{s['relit_ssim_median']:.4f} | {s['relit_psnr_aligned_median']:.2f} | {s['relit_ssim_aligned_median']:.4f} | "
              f"{s['relit_psnr_relative_median']:.2f} | {s['relit_ssim_relative_median']:.4f} | "
              + " | ".join(f"{s['psnr_' + k]:.2f}" for k in CONDITIONS) + " |")
    print(f"full - model relit PSNR, median over faces: {summ['full_minus_model_psnr_median']:+.2f} dB "
          f"(gain-aligned {summ['full_minus_model_psnr_aligned_median']:+.2f} dB, relative "
          f"{summ['full_minus_model_psnr_relative_median']:+.2f} dB; relative, detail - model "
          f"{summ['detail_minus_model_psnr_relative_median']:+.2f} dB, refined - model "
          f"{summ['refined_minus_model_psnr_relative_median']:+.2f} dB; the bound, the true texture on the fitted "
          f"face, - model {summ['truth_minus_model_psnr_relative_median']:+.2f} dB)")


def time_extraction(model, args):
    """Extraction at 1024^2 on the first face's one-photo PBR fit-free case (true params)."""
    from mitsuface.texture.extract import ExtractionSettings, extract_texture

    truth, _, tex, _, noise = sample_case(model, 1000 * args.seed, 0, args.n, args)
    ph = photo_of(model, truth, tex, noise[0], 16, 0)
    s = ExtractionSettings(**{"resolution": 1024, "ambient_spp": args.ambient_spp, **args.extraction})
    extract_texture(model, ph.image, truth, landmarks=ph.landmarks, settings=s)  # warm: raster cache, kernels
    times = []
    for k in range(3):
        t0 = time.perf_counter()
        extract_texture(model, ph.image, truth, landmarks=ph.landmarks, settings=s, seed=k)
        times.append(time.perf_counter() - t0)
    return {"extract_1024_s_median": float(np.median(times)), "times": times}


# --------------------------------------------------------------------------- the real scan
def scan_in_model_frame(model):
    """The james scan moved into the model frame (mm) by the similarity that maps its 68
    landmarks onto the model's mean landmarks (``benchkit.james_scan(model, "similarity_68")``:
    the scan reader's main component); its (T, 2) UVs, triangles split per UV."""
    from mitsuface.model.uv import split_uv_seams

    scan = benchkit.james_scan(model, "similarity_68")
    T, FT = np.asarray(scan.triangles, np.int64), np.asarray(scan.face_texcoords, np.int64)
    vid, uvid, tri = split_uv_seams(T, FT)
    return {"V": scan.vertices[vid], "UV": scan.texcoords[uvid], "T": tri,
            "texture": scan.texture, "landmarks": scan.landmarks}


def render_scan(sc, pose, cam, il, ct_gains, spp, seed, *, lights=None, envmap=None):
    """Path-trace the scan (its texture, principled BSDF of the default Material as the face
    renderer's), through mitsuface.render.mesh_render (gaussian filter, lights times the gains)."""
    from mitsuface.params import Material
    from mitsuface.render.mesh_render import render_textured_mesh
    from mitsuface.render.relight import Light

    if lights is None:
        lights = [Light(math.degrees(il.light_azimuth_rad), math.degrees(il.light_elevation_rad), il.directed_rgb)]
    V = sc["V"] @ pose.rotation.T + np.asarray(pose.translation_mm)  # camera frame, mm
    return render_textured_mesh(V, sc["T"], sc["UV"], sc["T"], np.clip(sc["texture"], 0, 1), cam, il, spp=spp,
                                seed=seed, material=Material(), pixel_filter="gaussian", gains=ct_gains,
                                directed=[(L.direction, L.irradiance_rgb) for L in lights], envmap=envmap)


def run_scan(model, args, schedule):
    """The real scan: rendered, fitted, textured; relit PSNR of model albedo vs extracted."""
    from mitsuface.fit.landmark_fit import default_camera_for_image
    from mitsuface.fit.photos import Photo
    from mitsuface.imaging import face_region_mask
    from mitsuface.params import Illumination, Pose, project_points
    from mitsuface.render.relight import render_textured

    sc = scan_in_model_frame(model)
    cam = default_camera_for_image(args.size, args.size)
    d2r = math.pi / 180
    pose = Pose(0.25, 0.05, 0.0, (0.0, 0.0, -460.0))
    il = Illumination((0.3, 0.3, 0.3), (2.4, 2.4, 2.4), -30 * d2r, 20 * d2r)
    g = (1.0, 1.0, 1.0)
    rgb, alpha = render_scan(sc, pose, cam, il, g, args.spp, 1)
    img = rgb * alpha[..., None] + 0.2 * (1 - alpha[..., None])
    lm = project_points(pose.transform(sc["landmarks"]), cam)
    ph = Photo(img.astype(np.float32), lm, "james")
    pf, t_fit = fit_one(model, [ph], "pbr", schedule, 5)
    fitted = pf.result.params[0]
    textures, full, t_ex = method_textures(model, [ph], [fitted], "pbr", args)
    ecam = cam.scaled(args.eval_size)
    from mitsuface.params import RenderParameters

    truth_stub = RenderParameters(fitted.coefficients, pose, cam, il, model_id=model.id)
    res = {m: {} for m in textures}
    ct, cf = conditions(truth_stub), conditions(fitted)
    cf_rel = conditions(fitted, scale=relative_scale(fitted) / relative_scale(truth_stub))  # the scan's light is 2.4
    for k, (pose_t, kw) in ct.items():
        pt = pose if pose_t is None else pose_t
        gt, ga = render_scan(sc, pt, ecam, il, g, args.eval_spp, 21, lights=kw.get("lights"), envmap=kw.get("envmap"))
        lmk = project_points(pt.transform(sc["landmarks"]), ecam)
        region = face_region_mask(lmk, ecam.width_px, ecam.height_px) > 0.5
        f = fitted if cf[k][0] is None else fitted.replace(pose=cf[k][0])
        for m, tex in textures.items():
            rr, ra = render_textured(model, f.replace(camera=ecam), tex, camera=ecam, spp=args.eval_spp, seed=22,
                                     extras=False, **kw)
            mask = region & (ga > 0.999) & (ra > 0.999)
            gg = (gt[mask] * rr[mask]).sum(0) / np.maximum((rr[mask] ** 2).sum(0), 1e-12)
            rr_rel, _ = render_textured(model, f.replace(camera=ecam), tex, camera=ecam, spp=args.eval_spp, seed=23,
                                        extras=False, **cf_rel[k][1])
            res[m][k] = {"psnr": psnr(gt, rr, mask), "psnr_aligned": psnr(gt, rr * gg, mask),
                         "ssim": ssim_lum(gt, rr, mask), "psnr_relative": psnr(gt, rr_rel, mask)}
    if args.save_dir:
        from mitsuface.io.image import write_png

        Path(args.save_dir).mkdir(parents=True, exist_ok=True)
        write_png(Path(args.save_dir) / "scan_photo.png", img)
        write_png(Path(args.save_dir) / "scan_textures.png", np.concatenate([textures[m] for m in textures], 1))
    print("\n## real scan (james)")
    print("| method | " + " | ".join(f"PSNR {k}" for k in CONDITIONS) + " | mean | mean gain-aligned | mean relative |")
    print("|---" * (4 + len(CONDITIONS)) + "|")
    for m in res:
        v = [res[m][k]["psnr"] for k in CONDITIONS]
        va = [res[m][k]["psnr_aligned"] for k in CONDITIONS]
        vr = [res[m][k]["psnr_relative"] for k in CONDITIONS]
        print(f"| {m} | " + " | ".join(f"{x:.2f}" for x in v) + f" | {np.mean(v):.2f} | {np.mean(va):.2f} | "
              f"{np.mean(vr):.2f} |")
    return {"fit_s": t_fit, "extract_s": t_ex, "relit": res}


def parse_extraction(ap, items: list[str]) -> dict:
    """``--extraction KEY=VALUE`` items as ExtractionSettings fields (values as Python literals)."""
    import ast
    import dataclasses

    from mitsuface.texture.extract import ExtractionSettings

    names = {f.name for f in dataclasses.fields(ExtractionSettings)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in names:
            ap.error(f"--extraction {item!r}: expected KEY=VALUE with KEY one of {sorted(names)}")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    try:
        ExtractionSettings(**out)
    except (TypeError, ValueError) as e:
        ap.error(f"--extraction: {e}")
    return out


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=int, default=256, help="photo size (px)")
    ap.add_argument("--spp", type=int, default=64, help="path-tracer samples of the photos")
    ap.add_argument("--truth-size", type=int, default=1024)
    ap.add_argument("--tex-size", type=int, default=512)
    ap.add_argument("--fit-res", type=int, default=256, help="the default schedule's final resolution")
    ap.add_argument("--eval-size", type=int, default=160)
    ap.add_argument("--eval-spp", type=int, default=48)
    ap.add_argument("--ambient-spp", type=int, default=32)
    ap.add_argument("--renderers", nargs="+", default=["pbr", "phong"])
    ap.add_argument("--two-photo", type=int, default=4, help="faces also fitted from two photos (PBR)")
    ap.add_argument("--quick", action="store_true", help="small sizes and the schedule scaled by 0.3 (smoke test)")
    ap.add_argument("--scan", action="store_true", help="also the real scan ../shared/data/scans/james")
    ap.add_argument("--no-timing", action="store_true")
    ap.add_argument("--oracle", action="store_true",
                    help="extract with the true parameters instead of fitting (the method's ceiling)")
    ap.add_argument("--extraction", action="append", default=[], metavar="KEY=VALUE",
                    help="an ExtractionSettings field for every method (repeatable), e.g. tone_reach=0")
    ap.add_argument("--json", default=None)
    ap.add_argument("--save-dir", default=None, help="write texture strips of the first faces here")
    benchkit.add_schedule_args(ap)
    args = ap.parse_args(argv)
    args.extraction = parse_extraction(ap, args.extraction)
    if args.quick:
        args.size, args.truth_size, args.tex_size, args.fit_res = 128, 512, 256, 128
        args.schedule_scale, args.eval_size, args.eval_spp, args.spp = 0.3, 96, 16, 16
    return args


def run_synthetic(model, args, schedule, report: dict, t_start: float) -> dict:
    """The synthetic faces, one photo per renderer, then two photos: their rows (tables in ``report``)."""
    rows = {}
    for ren in (args.renderers if args.n > 0 else []):
        rows[ren] = []
        for i in range(args.n):
            r = run_face(model, i, args, ren, schedule)
            rows[ren].append(r)
            print(f"[{time.perf_counter() - t_start:7.1f}s] {ren} face {i} tone {r['tone']:.2f} fit {r['fit_s']}s "
                  f"full {np.mean([r['relit']['full'][k]['psnr'] for k in CONDITIONS]):.2f} dB "
                  f"model {np.mean([r['relit']['model'][k]['psnr'] for k in CONDITIONS]):.2f} dB", flush=True)
        report["tables"][ren] = summarise(rows[ren])
        print_table(f"{ren} fits, one photo ({args.n} faces)", report["tables"][ren])
    if args.two_photo > 0 and "pbr" in rows and rows["pbr"]:
        two = []
        for i in range(min(args.two_photo, args.n)):
            two.append(run_face(model, i, args, "pbr", schedule, two_photo=True))
            print(f"[{time.perf_counter() - t_start:7.1f}s] two-photo face {i}", flush=True)
        report["tables"]["pbr_two_photo"] = summarise(two)
        report["tables"]["pbr_one_photo_same_faces"] = summarise(rows["pbr"][:len(two)])
        print_table(f"pbr, two photos ({len(two)} faces)", report["tables"]["pbr_two_photo"])
        print_table(f"pbr, one photo, the same {len(two)} faces", report["tables"]["pbr_one_photo_same_faces"])
        rows["pbr_two"] = two
    return rows


def main(argv=None):
    args = parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from mitsuface.data import load_default_model
    from mitsuface.render.variant import choose_variant

    choose_variant()
    model = load_default_model()
    schedule = benchkit.schedule_from_args(args, args.fit_res)
    run = benchkit.run_header()
    report = {"commit": run["commit"], "args": vars(args), "tables": {}, "run": run,
              "schedule": schedule.to_dict()}
    t_start = time.perf_counter()
    rows = run_synthetic(model, args, schedule, report, t_start)
    if args.scan:
        report["scan"] = run_scan(model, args, schedule)
    if not args.no_timing:
        report["timing"] = time_extraction(model, args)
        print(f"\nextraction at 1024^2: {report['timing']['extract_1024_s_median']:.2f} s median "
              f"({', '.join(f'{t:.2f}' for t in report['timing']['times'])})")
    report["rows"] = rows
    report["seconds"] = round(time.perf_counter() - t_start, 1)
    if args.json:
        benchkit.write_result(args.json, report)
    return report


if __name__ == "__main__":
    main()
