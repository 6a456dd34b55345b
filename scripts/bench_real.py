"""Real-data benchmark of the photo fit: a real scan rendered from several views, and a real photo.

Real data decides: faces drawn from our own model and rendered by our own renderer cannot
show what goes wrong on real faces.  This script fits

* **the james scan** (``../shared/data/scans/james``: a real textured head scan in mm,
  its own topology, 68 annotated 3-D landmarks) rendered by Mitsuba's path tracer
  (principled BSDF with the scan's photo texture as albedo, a specular layer unlike the
  fitting renderer's) from the views of :data:`VIEWS` -- frontal, moderate and large yaw
  (beyond 40 degrees), each under its own light, one of them a strong side light -- at
  512x512 with the default camera of a photo of unknown focal length
  (:func:`~mitsuface.fit.landmark_fit.default_camera_for_image`), composited over grey.
  The input landmarks are the scan's 3-D landmarks projected into the image.
* **einstein.jpg** with its 68 ground-truth landmarks (a grey 1921 photograph).

and scores, per scan view, the full fit, its own landmark-only start, eos-py (the
landmark-only peer, with the Surrey Face Model from ``../shared/data/sfm``) and the
default model's mean face:

* ``now_median_mm`` -- NoW-style: the reconstruction is aligned to the scan by a
  similarity transform on 7 landmarks (eye corners, nose tip, mouth corners), then by
  rigid ICP; the error is the distance from every scan vertex within 95 mm of the scan's
  nose tip to the reconstruction's surface (median, mean, p90);
* ``now_by_region`` -- the NoW median over the scan points of each region (forehead, eyes
  and brows, nose, cheeks, mouth and chin; :func:`scan_regions`): where the image term
  helps and where the texture misleads it;
* ``camera_median_mm`` -- the same distances in the camera frame with no alignment at all
  (the fitted pose and scale as they are; not defined for eos' orthographic camera or the
  mean face); ``camera_true_size``, a diagnostic: the same after the fitted face is scaled
  about the camera's centre to the scan's size (``scale`` below) -- the same image, so
  what is left is the error that the size--depth ambiguity of one photo does not explain;
* ``psnr_db`` -- PSNR (peak 1, linear RGB) in the face region (the ground-truth
  landmarks' :func:`~mitsuface.imaging.face_region_mask`, where both the target and
  the fit cover the pixel) between the target and the fit re-rendered by the path tracer;
* ``psnr_textured_db`` (the fit only) -- the same PSNR for the reconstruction as ``mitsuface
  fit`` finishes it, with its illumination-corrected texture extracted from the same target
  (``mitsuface.texture``) instead of the colour model's albedo: how closely the textured
  reconstruction reproduces its photo (not an independent test of the texture: the target
  is the photo it was extracted from; new lights and poses are ``bench_texture.py``'s);
  ``psnr_textured_confident_db`` / ``psnr_textured_rest_db``, a diagnostic: the same split
  by the texture's confidence seen in the image (> 0.5: what the extraction took from the
  photo; the rest: what it declared hair, an occluder, unseen or too near the region's
  border and filled from the colour model), with ``confident_fraction`` of the pixels;
* ``max_expression`` -- the largest expression weight of the fit (the scan is neutral);
* ``scale`` -- the fitted face's size over the scan's (spread of the 51 inner landmarks);
* ``light_deg`` -- the angle between the fitted and the true directed light;
* stage energies -- whether any stage ended above its starting energy, and how many
  stages rose anywhere by more than 10 % above their start.

``--uniform-albedo`` is a control experiment: the scan's geometry rendered with one uniform
skin colour instead of its photo texture, so that what the texture does to the fit (its
stubble, hair and the capture's own shading) can be told from what the geometry does.

For einstein: the mean landmark error in px and in % of the inter-ocular distance (outer
eye corners) of the full fit, the landmark-only fit and eos-py, against the ground truth.

Two photos of one person: the pairs of views of :data:`PAIRS` (``--pairs``) are fitted
jointly, as ``mitsuface fit A B`` does (one identity, a pose, light, colour transform and
expression per photo), and scored NoW-style per photo beside their joint landmark-only
start and the single-view fits.

Usage::

    .venv/bin/python scripts/bench_real.py --json out/bench_real.json            # everything
    .venv/bin/python scripts/bench_real.py --views frontal --pairs --no-einstein  # one view, no pairs
    .venv/bin/python scripts/bench_real.py --views --no-einstein --pairs yaw+30,yaw-45  # one pair
    .venv/bin/python scripts/bench_real.py --schedule my.toml --renderer phong
    .venv/bin/python scripts/bench_real.py --views frontal --pairs --set fine.n_shape=30 --drop segments

The schedule options (``--schedule``, ``--schedule-scale``, ``--set STAGE.KEY=VALUE``,
``--drop STAGE``) are the benches' own (``benchkit.add_schedule_args``); the default is
``default_schedule(256)``.

Renders of the scan are cached in ``out/bench_real/cache`` (keyed by the view); the
pictures ``out/bench_real/<view>.png`` show target | landmark-only | fit | textured fit |
residual of the fit.
Needs ``../shared`` (exits with a message when it is absent) and, for the eos column,
``pip install eos-py`` (the column is left out without it).
"""
from __future__ import annotations

import argparse
import hashlib
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import benchkit
from benchkit import psnr

SHARED = benchkit.SHARED_DATA
SCAN_DIR = benchkit.JAMES_DIR
SFM_DIR = SHARED / "sfm"
EINSTEIN = SHARED / "images" / "einstein.jpg"

IMAGE_SIZE = 512
TARGET_SPP = 512
"""Samples per pixel of the scan's renders.  The Monte Carlo noise of the path tracer is
no error of the fit: at 128 (target) and 64 (fit) spp it alone held the face region's
PSNR of the uniform-albedo control below about 28.7 dB (measured: a second 128-spp
render of the same view scored 30.5 dB against the first); at 512 and :data:`FIT_SPP`
the noise allows about 34 dB."""
FIT_SPP = 256
"""Samples per pixel of the fits' re-renders that ``psnr_db`` compares with the target."""
BACKGROUND = 0.18
CROP_RADIUS_MM = 95.0
NOW_LANDMARKS = (36, 39, 42, 45, 30, 48, 54)
"""iBUG ids of the 7 NoW alignment landmarks: eye corners, nose tip, mouth corners."""
@dataclass(frozen=True)
class View:
    name: str
    yaw_deg: float
    pitch_deg: float
    light_az_deg: float
    light_el_deg: float
    directed: tuple[float, float, float]
    ambient: tuple[float, float, float]
    distance_mm: float = 650.0


VIEWS = (
    View("frontal", 0.0, 0.0, 25.0, 30.0, (2.4, 2.4, 2.4), (0.35, 0.35, 0.35)),
    View("yaw+30", 30.0, -5.0, -40.0, 20.0, (2.6, 2.3, 2.0), (0.30, 0.30, 0.32)),
    View("yaw-45", -45.0, 5.0, 40.0, 35.0, (2.2, 2.2, 2.4), (0.30, 0.29, 0.27)),
    View("side-light", 15.0, 0.0, 80.0, 10.0, (3.6, 3.4, 3.2), (0.10, 0.10, 0.11)),
)
"""The scan's views: yaw beyond 40 degrees (yaw-45), a strong side light with little ambient
(side-light, light 80 degrees to the side), coloured lights."""
PAIRS = ("frontal,yaw+30", "yaw+30,yaw-45", "frontal,yaw-45")
"""Pairs of views fitted jointly by default (``--pairs``): two photos of one person."""


# ------------------------------------------------------------------ geometry helpers
def umeyama(src: np.ndarray, dst: np.ndarray, scale: bool = True):
    """Similarity (s, R, t) minimising |s R src + t - dst|^2 (:func:`mitsuface.model.rigid.umeyama`)."""
    from mitsuface.model.rigid import umeyama as _umeyama

    sim = _umeyama(src, dst, with_scale=scale)
    return sim.scale, sim.rotation, sim.translation


def point_to_mesh(points: np.ndarray, V: np.ndarray, T: np.ndarray, k: int = 12):
    """Exact distances (and closest points) from points to a triangle mesh's surface.

    Candidates are the ``k`` triangles with the nearest centroids (exact for a mesh of
    roughly even triangles, which morphable models are).
    """
    import trimesh
    from scipy.spatial import cKDTree

    tris = V[T]
    tree = cKDTree(tris.mean(1))
    _, cand = tree.query(points, k=k)
    P = np.repeat(points, k, axis=0)
    C = trimesh.triangles.closest_point(tris[cand.reshape(-1)], P)
    d = np.linalg.norm(C - P, axis=1).reshape(len(points), k)
    j = d.argmin(1)
    return d[np.arange(len(points)), j], C.reshape(len(points), k, 3)[np.arange(len(points)), j]


def now_error(recon_V, recon_T, recon_lm7, scan_points, scan_lm7, icp_iterations: int = 10):
    """NoW-style distances (mm) from the cropped scan points to the aligned reconstruction."""
    s, R, t = umeyama(recon_lm7, scan_lm7, scale=True)
    V = s * recon_V @ R.T + t
    for _ in range(icp_iterations):
        _, closest = point_to_mesh(scan_points, V, recon_T)
        _, R2, t2 = umeyama(closest, scan_points, scale=False)
        V = V @ R2.T + t2
    d, _ = point_to_mesh(scan_points, V, recon_T)
    return d


def spread(landmarks: np.ndarray) -> float:
    """Mean distance of the 51 inner iBUG landmarks from their centroid (a face's size)."""
    x = np.asarray(landmarks, np.float64)[17:]
    return float(np.linalg.norm(x - x.mean(0), axis=1).mean())


def stats(d: np.ndarray) -> dict:
    d = np.asarray(d, np.float64)
    return {"median": float(np.median(d)), "mean": float(d.mean()), "p90": float(np.percentile(d, 90))}


# ------------------------------------------------------------------ the scan
class Scan:
    """The james scan rigidly aligned to the default model's frame (no scaling: the 51 inner
    landmarks onto the mean face's, every piece of the OBJ; ``benchkit.james_scan(model,
    "rigid_inner", fragments=True)``), its triangles wound outwards, the points within
    :data:`CROP_RADIUS_MM` of its nose tip (``crop``) and their regions."""

    def __init__(self, model):
        from mitsuface.io.mesh import orient_outward

        scan = benchkit.james_scan(model, "rigid_inner", fragments=True)
        self.vertices, self.landmarks = scan.vertices, scan.landmarks
        self.triangles, _ = orient_outward(self.vertices, scan.triangles)
        flip = not np.array_equal(self.triangles, scan.triangles)
        ft = scan.face_texcoords[:, [0, 2, 1]] if flip else scan.face_texcoords
        self.texcoords, self.face_texcoords = scan.texcoords, ft
        self.texture = scan.texture
        nose = self.landmarks[30]
        self.crop = self.vertices[np.linalg.norm(self.vertices - nose, axis=1) < CROP_RADIUS_MM]
        self.regions = scan_regions(self.crop, self.landmarks)


REGIONS = ("forehead", "eyes_brows", "nose", "cheeks", "mouth_chin")


def scan_regions(points: np.ndarray, lm: np.ndarray) -> np.ndarray:
    """(n,) region name of each cropped scan point, by height between its landmarks (model
    frame, y up): above the brows (forehead), between the brows and 8 mm below the eyes
    (eyes and brows), within 18 mm of the nose tip's x from there down to the nose base
    (nose), below the nose base (mouth and chin), the rest (cheeks)."""
    y = points[:, 1]
    y_brow, y_eye, y_base = lm[17:27, 1].mean() + 5.0, lm[36:48, 1].mean() - 8.0, lm[33, 1] - 3.0
    reg = np.full(len(points), "cheeks", object)
    reg[y > y_brow] = "forehead"
    reg[(y <= y_brow) & (y > y_eye)] = "eyes_brows"
    reg[(np.abs(points[:, 0] - lm[30, 0]) < 18.0) & (y <= y_eye) & (y > y_base)] = "nose"
    reg[y <= y_base] = "mouth_chin"
    return reg


def view_parameters(view: View):
    from mitsuface.fit.landmark_fit import default_camera_for_image
    from mitsuface.params import Illumination, Pose

    cam = default_camera_for_image(IMAGE_SIZE, IMAGE_SIZE)
    pose = Pose(math.radians(view.yaw_deg), math.radians(view.pitch_deg), 0.0, (0.0, 0.0, -view.distance_mm))
    il = Illumination(view.ambient, view.directed, math.radians(view.light_az_deg), math.radians(view.light_el_deg))
    return cam, pose, il


UNIFORM_ALBEDO = (0.55, 0.38, 0.30)
"""The control experiment's albedo (``--uniform-albedo``): a skin colour, the same everywhere."""


def render_view(scan: Scan, view: View, cache: Path, uniform_albedo: bool = False):
    """(image over grey, alpha, landmarks px, camera, pose, illumination) of one view (cached).

    With ``uniform_albedo`` the scan's geometry is rendered with :data:`UNIFORM_ALBEDO`
    instead of its photo texture: what then remains of an error is the geometry's and
    the fitter's, not the texture's (stubble, hair, the capture's own shading)."""
    from mitsuface.params import project_points
    from mitsuface.render.mesh_render import render_textured_mesh

    cam, pose, il = view_parameters(view)
    key = hashlib.sha1(repr((view, IMAGE_SIZE, TARGET_SPP, 2) + (("uniform", UNIFORM_ALBEDO) if uniform_albedo else ())).encode()
                       ).hexdigest()[:12]
    path = cache / f"{view.name}{'_uniform' if uniform_albedo else ''}_{key}.npz"
    if path.exists():
        z = np.load(path)
        rgb, alpha = z["rgb"], z["alpha"]
    else:
        texture = (np.ones_like(scan.texture) * np.asarray(UNIFORM_ALBEDO, np.float32) if uniform_albedo
                   else scan.texture)
        rgb, alpha = render_textured_mesh(pose.transform(scan.vertices), scan.triangles, scan.texcoords,
                                          scan.face_texcoords, texture, cam, il, spp=TARGET_SPP, seed=7)
        cache.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, rgb=rgb, alpha=alpha)
    image = rgb + (1.0 - alpha[..., None]) * BACKGROUND
    lm = project_points(pose.transform(scan.landmarks), cam)
    return image.astype(np.float32), alpha, lm, cam, pose, il


# ------------------------------------------------------------------ eos-py
class Eos:
    """eos-py's landmark-only fit with the Surrey Face Model (3448 vertices)."""

    def __init__(self):
        import eos

        self.eos = eos
        shape = eos.morphablemodel.load_model(str(SFM_DIR / "sfm_shape_3448.bin"))
        blend = eos.morphablemodel.load_blendshapes(str(SFM_DIR / "expression_blendshapes_3448.bin"))
        self.model = eos.morphablemodel.MorphableModel(
            shape_model=shape.get_shape_model(), expression_model=blend, color_model=eos.morphablemodel.PcaModel(),
            vertex_definitions=None, texture_coordinates=shape.get_texture_coordinates())
        self.mapper = eos.core.LandmarkMapper(str(SFM_DIR / "ibug_to_sfm.txt"))
        self.edges = eos.morphablemodel.load_edge_topology(str(SFM_DIR / "sfm_3448_edge_topology.json"))
        self.contour_lm = eos.fitting.ContourLandmarks.load(str(SFM_DIR / "ibug_to_sfm.txt"))
        self.model_contour = eos.fitting.ModelContour.load(str(SFM_DIR / "sfm_model_contours.json"))
        self.triangles = np.asarray(shape.get_shape_model().get_triangle_list(), np.int64)
        self.lm_vertex = {i: int(self.mapper.convert(str(i + 1))) for i in NOW_LANDMARKS}

    def fit(self, landmarks_px: np.ndarray, width: int, height: int):
        """Returns (vertices (n, 3) mm, projected 68 landmarks or None)."""
        eos = self.eos
        lms = [eos.core.Landmark(str(i + 1), [float(x), float(y)]) for i, (x, y) in enumerate(landmarks_px)]
        mesh, rp, shape_c, blend_c = eos.fitting.fit_shape_and_pose(
            self.model, lms, self.mapper, width, height, self.edges, self.contour_lm, self.model_contour)
        V = np.asarray(mesh.vertices, np.float64)
        return V, rp

    def landmarks_2d(self, V: np.ndarray, rp, width: int, height: int) -> dict[int, np.ndarray]:
        """Projections of the mapped iBUG landmarks (id -> (x, y) px) under eos' camera."""
        P = np.asarray(self.eos.fitting.get_3x4_affine_camera_matrix(rp, width, height))
        out = {}
        for i in range(68):
            vid = self.mapper.convert(str(i + 1))
            if vid is not None:
                out[i] = P @ np.append(V[int(vid)], 1.0)
        return out


# ------------------------------------------------------------------ scoring
def stage_report(history) -> dict:
    """Per stage: start, best, last energy; whether it ended above its start; max rise."""
    stages: dict[str, list[float]] = {}
    for ev in history:
        stages.setdefault(ev.stage, []).append(ev.energy)
    out = {}
    for name, e in stages.items():
        e = np.asarray(e)
        out[name] = {"start": float(e[0]), "best": float(e.min()), "last": float(e[-1]),
                     "ended_higher": bool(e.min() > e[0] * (1 + 1e-9)),
                     "max_rise": float(e.max() / e[0] - 1.0)}
    return out


def render_fit(model, p, renderer: str, spp: int = FIT_SPP):
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    integ = "path" if renderer == "pbr" else "direct"
    seg = np.asarray(p.coefficients.shape).ndim == 2
    r = FaceRenderer(model, p.camera, RenderSettings(renderer=renderer, integrator=integ, spp=spp, segmented=seg))
    return r.render_numpy(p, seed=11)


def textured_render(model, pf, renderer: str, spp: int = FIT_SPP) -> tuple[np.ndarray, np.ndarray]:
    """The fit's reconstruction as ``mitsuface fit`` finishes it -- its illumination-corrected
    texture and the eyes' and teeth's colours extracted from this same photo
    (:func:`mitsuface.results.write.fit_texture`, default settings) -- path-traced under
    the fitted light and colour transform, composited over grey; and the texture's
    confidence seen in the image (:func:`confidence_in_image`)."""
    from mitsuface.render.relight import render_textured
    from mitsuface.results.compose import as_photo
    from mitsuface.results.write import fit_texture

    p = pf.result.params[0]
    tex, extras = fit_texture(model, pf, renderer=renderer)
    rgb, a = render_textured(model, p, tex.albedo, spp=spp, seed=13,
                             extra_colors=extras.colors if extras.colors.shape[0] else None)
    composite = as_photo(rgb, p) * a[..., None] + (1 - a[..., None]) * BACKGROUND
    return composite, confidence_in_image(model, p, tex.confidence)


def confidence_in_image(model, p, confidence: np.ndarray, spp: int = 32) -> np.ndarray:
    """(H, W) the texture's per-texel confidence as the photo's pixels see it: the face
    rendered with the confidence for albedo over the same render with albedo 1 (direct
    light only, the same samples, so that the shading cancels); 0 off the face and in
    unlit pixels."""
    from mitsuface.render.relight import render_textured

    c = np.repeat(np.clip(np.asarray(confidence, np.float32), 0, 1)[..., None], 3, -1)
    lit_c, _ = render_textured(model, p, c, spp=spp, seed=5, max_depth=2, extras=False)
    lit_1, _ = render_textured(model, p, np.ones_like(c), spp=spp, seed=5, max_depth=2, extras=False)
    num, den = lit_c.mean(-1), lit_1.mean(-1)
    return np.divide(num, den, out=np.zeros_like(num), where=den > 1e-4)


def expression_report(model, coeffs) -> dict:
    e = np.asarray(coeffs.expression, np.float64)
    names = list(model.expressions.names) if hasattr(model.expressions, "names") else [str(i) for i in range(len(e))]
    order = np.argsort(-np.abs(e))[:3]
    return {"max": float(np.abs(e).max()) if e.size else 0.0,
            "top": [(names[i], round(float(e[i]), 3)) for i in order]}


def picture(path: Path, tiles: list[np.ndarray]) -> None:
    from mitsuface.io.image import write_png

    write_png(path, np.concatenate([np.clip(t, 0, 1) for t in tiles], axis=1))


def run_view(model, scan: Scan, view: View, args, eos_fit, out_dir: Path) -> dict:
    from mitsuface.fit.photos import Photo, fit_photos
    from mitsuface.imaging import face_region_mask

    image, alpha, lm, cam, pose, il = render_view(scan, view, out_dir / "cache", args.uniform_albedo)
    t0 = time.perf_counter()
    pf = fit_photos(model, [Photo(image, lm, view.name)], renderer=args.renderer, schedule=args.schedule_obj,
                    seed=args.seed)
    t_fit = time.perf_counter() - t0
    scan_cam = pose.transform(scan.crop)
    row = {"view": view.name, "fit_s": round(t_fit, 2)}
    region = face_region_mask(lm, IMAGE_SIZE, IMAGE_SIZE)
    renders, masks = {}, {}
    for label, p in (("landmarks", pf.initial[0]), ("fit", pf.result.params[0])):
        c = p.coefficients
        V = model.vertices(c).astype(np.float64)
        d = scan_now_error(model, scan, V)
        Vc = p.pose.transform(V)
        dc, _ = point_to_mesh(scan_cam, Vc, model.triangles)
        size = spread(V[model.ibug68]) / spread(scan.landmarks)
        dcs, _ = point_to_mesh(scan_cam, Vc / size, model.triangles)  # same image, the scan's size
        rgb, a = render_fit(model, p, args.renderer)
        renders[label] = rgb + (1 - a[..., None]) * BACKGROUND
        m = masks[label] = region * (alpha > 0.99) * (a > 0.99)
        row[label] = {"now": stats(d), "now_by_region": {k: float(np.median(d[scan.regions == k])) for k in REGIONS},
                      "camera": stats(dc), "camera_true_size": stats(dcs),
                      "psnr_db": psnr(renders[label], image, m),
                      "expression": expression_report(model, c),
                      "scale": size,
                      "depth_mm": float(p.pose.translation_mm[2]),
                      "light_deg": benchkit.angle_deg(p.illumination.direction, il.direction)}
    textured, conf_px = textured_render(model, pf, args.renderer)
    row["fit"]["psnr_textured_db"] = psnr(textured, image, masks["fit"])  # the fit's mask, as its psnr_db
    trusted = masks["fit"] * (conf_px > 0.5)
    row["fit"]["psnr_textured_confident_db"] = psnr(textured, image, trusted)
    row["fit"]["psnr_textured_rest_db"] = psnr(textured, image, masks["fit"] * (conf_px <= 0.5))
    row["fit"]["confident_fraction"] = float(trusted.sum() / max(masks["fit"].sum(), 1))
    row["true_depth_mm"] = float(pose.translation_mm[2])
    row["stages"] = stage_report(pf.result.history)
    mean = model.mean_coefficients()
    row["mean_face"] = {"now": stats(scan_now_error(model, scan, model.vertices(mean).astype(np.float64)))}
    if eos_fit is not None:
        Ve, _ = eos_fit.fit(lm, IMAGE_SIZE, IMAGE_SIZE)
        lm7 = np.array([Ve[eos_fit.lm_vertex[i]] for i in NOW_LANDMARKS])
        row["eos"] = {"now": stats(now_error(Ve, eos_fit.triangles, lm7, scan.crop,
                                             scan.landmarks[list(NOW_LANDMARKS)]))}
    picture(out_dir / f"{view.name}.png", [image, renders["landmarks"], renders["fit"], textured,
                                           np.abs(renders["fit"] - image) * 4 * region[..., None]])
    return row


def scan_now_error(model, scan: Scan, V: np.ndarray) -> np.ndarray:
    """NoW-style distances (mm) from the cropped scan to the model mesh with vertices ``V``."""
    return now_error(V, model.triangles, V[model.ibug68][list(NOW_LANDMARKS)], scan.crop,
                     scan.landmarks[list(NOW_LANDMARKS)])


def run_pair(model, scan: Scan, names: tuple[str, ...], args, out_dir: Path) -> dict:
    """Two (or more) of the scan's views fitted jointly, as ``mitsuface fit A B`` does: one
    identity (shape and colour) shared by the photos, a pose, light, colour transform and
    expression per photo.  Scored per photo (its identity with its expression), NoW-style
    as the single views, beside the joint landmark-only start."""
    from mitsuface.fit.photos import Photo, fit_photos

    photos = []
    for name in names:
        view = next(v for v in VIEWS if v.name == name)
        image, _, lm, _, _, _ = render_view(scan, view, out_dir / "cache", args.uniform_albedo)
        photos.append(Photo(image, lm, name))
    t0 = time.perf_counter()
    pf = fit_photos(model, photos, renderer=args.renderer, schedule=args.schedule_obj, seed=args.seed)
    row = {"views": list(names), "fit_s": round(time.perf_counter() - t0, 2)}
    for label, params in (("landmarks", pf.initial), ("fit", pf.result.params)):
        row[label] = []
        for p in params:
            d = scan_now_error(model, scan, model.vertices(p.coefficients).astype(np.float64))
            row[label].append({"now": stats(d), "expression": expression_report(model, p.coefficients)})
    row["stages"] = stage_report(pf.result.history)
    return row


def run_einstein(model, args, eos_fit, out_dir: Path) -> dict:
    from mitsuface.fit.photos import fit_photos, load_photo
    from mitsuface.params import project_landmarks

    ph = load_photo(EINSTEIN, EINSTEIN.with_suffix(".pts"), allow_grey=True)
    gt = ph.landmarks
    iod = float(np.linalg.norm(gt[36] - gt[45]))
    t0 = time.perf_counter()
    pf = fit_photos(model, [ph], renderer=args.renderer, schedule=args.schedule_obj, seed=args.seed)
    row = {"fit_s": round(time.perf_counter() - t0, 2), "iod_px": iod}
    for label, p in (("landmarks", pf.initial[0]), ("fit", pf.result.params[0])):
        e = np.linalg.norm(project_landmarks(model, p) - gt, axis=1)
        row[label] = {"lm_px": float(e.mean()), "lm_iod_pct": float(100 * e.mean() / iod),
                      "expression": expression_report(model, p.coefficients)}
    row["stages"] = stage_report(pf.result.history)
    if eos_fit is not None:
        h, w = ph.image.shape[:2]
        Ve, rp = eos_fit.fit(gt, w, h)
        proj = eos_fit.landmarks_2d(Ve, rp, w, h)
        # eos' camera matrix maps to OpenGL-style window coordinates (y up): flip to image rows
        e = [np.linalg.norm(np.array([q[0], h - q[1]]) - gt[i]) for i, q in proj.items()]
        e_noflip = [np.linalg.norm(np.array([q[0], q[1]]) - gt[i]) for i, q in proj.items()]
        e = e if np.mean(e) < np.mean(e_noflip) else e_noflip
        row["eos"] = {"lm_px": float(np.mean(e)), "lm_iod_pct": float(100 * np.mean(e) / iod),
                      "n_landmarks": len(e)}
    return row


def print_table(rows: list[dict], einstein: dict | None, pairs: list[dict] = ()) -> None:
    if rows:
        print()
        print(f"{'view':<11} {'method':<10} {'NoW med':>8} {'mean':>6} {'p90':>6} {'cam med':>8} {'PSNR':>6} {'PSNRtx':>6} "
              f"{'max expr':>9} {'scale':>6} {'depth':>7} {'light':>6}")
    for r in rows:
        for label in ("mean_face", "eos", "landmarks", "fit"):
            if label not in r:
                continue
            x = r[label]
            cam = f"{x['camera']['median']:8.2f}" if "camera" in x else f"{'-':>8}"
            ps = f"{x['psnr_db']:6.2f}" if "psnr_db" in x else f"{'-':>6}"
            pt = f"{x['psnr_textured_db']:6.2f}" if "psnr_textured_db" in x else f"{'-':>6}"
            ex = f"{x['expression']['max']:9.2f}" if "expression" in x else f"{'-':>9}"
            sc = f"{x['scale']:6.3f}" if "scale" in x else f"{'-':>6}"
            dp = f"{x['depth_mm']:7.0f}" if "depth_mm" in x else f"{r['true_depth_mm']:7.0f}" if label == "mean_face" else f"{'-':>7}"
            li = f"{x['light_deg']:6.1f}" if label == "fit" and "light_deg" in x else f"{'-':>6}"
            print(f"{r['view']:<11} {label:<10} {x['now']['median']:8.3f} {x['now']['mean']:6.2f} "
                  f"{x['now']['p90']:6.2f} {cam} {ps} {pt} {ex} {sc} {dp} {li}")
        for label in ("landmarks", "fit"):
            print(f"{'':<11} {label} NoW median by region: " + ", ".join(
                f"{k} {v:.3f}" for k, v in r[label]["now_by_region"].items()))
        print(f"{'':<11} camera-frame median at the scan's size (the same image): " + ", ".join(
            f"{label} {r[label]['camera_true_size']['median']:.2f} mm" for label in ("landmarks", "fit")))
        f = r["fit"]
        print(f"{'':<11} textured PSNR where the texture is confident (> 0.5; {100 * f['confident_fraction']:.0f} % "
              f"of the face region): {f['psnr_textured_confident_db']:.2f} dB, the rest "
              f"(hair, eyes, nostrils, the region's border): {f['psnr_textured_rest_db']:.2f} dB")
        rises = sum(1 for s in r["stages"].values() if s["max_rise"] > 0.10)
        ended = [n for n, s in r["stages"].items() if s["ended_higher"]]
        print(f"{'':<11} stages ended higher: {ended or 'none'}; rose >10 % anywhere: {rises}; "
              f"fit {r['fit_s']} s; expression top {r['fit']['expression']['top']}")
    if pairs:
        print()
        print("views fitted jointly (one identity; NoW median per photo, mm): landmark-only -> fit")
        one = {x["view"]: x["fit"]["now"]["median"] for x in rows}
        for r in pairs:
            cells = [f"{v} {a['now']['median']:.3f} -> {b['now']['median']:.3f}"
                     + (f" (alone {one[v]:.3f})" if v in one else "")
                     for v, a, b in zip(r["views"], r["landmarks"], r["fit"])]
            rises = sum(1 for s in r["stages"].values() if s["max_rise"] > 0.10)
            print(f"  {' + '.join(r['views']):<20} " + "; ".join(cells) + f"; {r['fit_s']} s; stages rose >10 %: {rises}")
    if einstein:
        print()
        print(f"einstein (IOD {einstein['iod_px']:.1f} px): landmark error mean px (% IOD)")
        for label in ("eos", "landmarks", "fit"):
            if label in einstein:
                x = einstein[label]
                print(f"  {label:<10} {x['lm_px']:6.2f} px  ({x['lm_iod_pct']:.2f} %)")
        print(f"  fit / landmark-only = {einstein['fit']['lm_px'] / einstein['landmarks']['lm_px']:.3f}; "
              f"fit {einstein['fit_s']} s; stages rose >10 %: "
              f"{sum(1 for s in einstein['stages'].values() if s['max_rise'] > 0.10)}; ended higher: "
              f"{[n for n, s in einstein['stages'].items() if s['ended_higher']] or 'none'}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", nargs="*", default=[v.name for v in VIEWS], help="which scan views")
    ap.add_argument("--pairs", nargs="*", default=list(PAIRS), metavar="VIEW,VIEW",
                    help="views fitted jointly, comma-separated (default: %(default)s; none: --pairs with no value)")
    ap.add_argument("--no-einstein", action="store_true")
    ap.add_argument("--no-eos", action="store_true")
    ap.add_argument("--renderer", default="pbr", choices=("pbr", "phong"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--uniform-albedo", action="store_true",
                    help="control: render the scan with one uniform albedo instead of its texture")
    ap.add_argument("--out", default=str(benchkit.OUT / "bench_real"))
    ap.add_argument("--json", default=None)
    benchkit.add_schedule_args(ap)
    args = ap.parse_args(argv)
    known = {v.name for v in VIEWS}
    for pair in args.pairs:
        names = pair.split(",")
        if len(names) < 2 or len(set(names)) < len(names) or not set(names) <= known:
            ap.error(f"--pairs: expected two or more distinct views of {sorted(known)} joined by commas, found {pair!r}")
    if not SCAN_DIR.is_dir():
        print(f"bench_real: {SCAN_DIR} is absent: this benchmark needs ../shared/data", file=sys.stderr)
        return 2
    from mitsuface.data import load_default_model
    from mitsuface.render import choose_variant

    choose_variant()
    args.schedule_obj = benchkit.schedule_from_args(args, 256)
    model = load_default_model()
    eos_fit = None
    if not args.no_eos:
        try:
            eos_fit = Eos()
        except ImportError:
            print("bench_real: eos-py is not installed (pip install eos-py): no eos column", file=sys.stderr)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    scan = Scan(model)
    rows = []
    for view in VIEWS:
        if view.name in args.views:
            rows.append(run_view(model, scan, view, args, eos_fit, out_dir))
            print(f"{view.name}: NoW {rows[-1]['landmarks']['now']['median']:.3f} -> "
                  f"{rows[-1]['fit']['now']['median']:.3f} mm, {rows[-1]['fit_s']} s", flush=True)
    pairs = []
    for pair in args.pairs:
        names = tuple(pair.split(","))
        pairs.append(run_pair(model, scan, names, args, out_dir))
        print(f"{' + '.join(names)}: NoW " + ", ".join(f"{x['now']['median']:.3f}" for x in pairs[-1]["fit"])
              + f" mm, {pairs[-1]['fit_s']} s", flush=True)
    einstein = None if args.no_einstein else run_einstein(model, args, eos_fit, out_dir)
    print_table(rows, einstein, pairs)
    if args.json:
        run = benchkit.run_header()
        payload = {"views": rows, "pairs": pairs, "einstein": einstein, "renderer": args.renderer,
                   "uniform_albedo": bool(args.uniform_albedo),
                   "schedule": args.schedule_obj.to_dict(), "model_id": model.id,
                   "machine": run["platform"], "time": run["time"], "run": run}
        benchkit.write_result(args.json, payload)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
