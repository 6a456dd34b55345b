"""The eyes, the mouth cavity and the teeth coloured from the photo where it sees them.

The extras (:func:`mitsuface.render.scene_file.head_extras`: eyeballs behind the eye
openings, the mouth cavity and the teeth behind the inner lips, placed from the fitted
shape and expression) are not part of the model's UV layout, so their albedo is one colour
per vertex, made like the texture's (:mod:`.extract`) but per vertex:

1. each vertex in the camera frame, its camera visibility through the fitted lids and lips
   and its shadow from the fitted light (Mitsuba ray queries against the face and the
   extras together);
2. the photo sampled at its projection and the fitted colour transform undone (a grey
   photo gives only the luminance: the default colour's chroma is kept);
3. the fitted directed light's shading (for ``pbr`` with the materials the relit renders
   give the extras, :meth:`mitsuface.render.shading.Shading.extras_materials`: glossy eyes
   and teeth, :data:`mitsuface.render.scene_parts.EXTRAS_MATERIAL`, and a matte cavity)
   and the ambient light times the vertex's ambient occlusion (where the shading occludes
   the ambient light) divided out;
4. a confidence: visible x viewing angle x shading magnitude x unclipped x how far inside
   the photo's eye or inner-lip outline (its landmarks) the vertex projects, so that lids,
   lashes and lips at the outline do not paint the eyeball or the teeth;
5. the colour blended with the extras' default colours by that confidence;
6. with the face's texture given, one correction: the textured head path traced at the
   photo's view, each seen vertex's albedo times photo / render.

Where no photo sees a vertex (the back of the eyeball, a closed mouth) it keeps its
default colour.  Several photos blend by confidence (:func:`blend_extras`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..imaging import widen_to_steps
from ..model.geometry import distance_to_polyline, inside_polygon, vertex_normals
from ..model.morphable import MorphableModel
from ..params import RenderParameters, project_landmarks, project_points
from .extract import LUM, ExtractionSettings, _clipped, _inverse_color_transform, _ramp, _undo_contrast, sample_bilinear

__all__ = ["ExtrasAlbedo", "extract_extras", "blend_extras", "OUTLINES"]

OUTLINES = {0: tuple(range(36, 42)), 1: tuple(range(42, 48)), 2: tuple(range(60, 68)), 3: tuple(range(60, 68))}
"""The iBUG-68 outline in the photo that each part (right eye, left eye, mouth cavity,
teeth) is seen through."""

WINDOW_STEP_PX = 16
"""The correction's render window has sides in multiples of this (see
:func:`mitsuface.imaging.widen_to_steps`)."""

OUTLINE_MARGIN = 0.25
"""Distance inside the outline (fraction of the opening's height: the lids' or the lips'
distance) at which the confidence reaches 1: the pixels at the outline are lid, lash or
lip, and the fit places the outline within a few pixels."""


@dataclass(frozen=True, eq=False)
class ExtrasAlbedo:
    """Per extra vertex (k of them): ``colors`` (k, 3) linear albedo (blended with the
    defaults), ``extracted`` (k, 3) the photo's albedo before blending, ``confidence`` (k,),
    ``defaults`` (k, 3), ``grey`` (luminance only), ``seconds``."""

    colors: np.ndarray
    extracted: np.ndarray
    confidence: np.ndarray
    defaults: np.ndarray
    grey: bool
    seconds: float


def _depth_inside(xy: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance (px) of points inside ``polygon`` to its outline; 0 outside."""
    return np.where(inside_polygon(xy, polygon), distance_to_polyline(xy, polygon, closed=True), 0.0)


def _extras_shading(shading, P: np.ndarray, N: np.ndarray, part: np.ndarray, lit: np.ndarray,
                    params: RenderParameters, occluders: tuple[np.ndarray, np.ndarray], seed: int):
    """The fitted lights' radiance at the extras' vertices, ``albedo * S + B``: S (k, 3)
    and B (k, 3) for points ``P`` and normals ``N`` (camera frame, mm), as ``shading`` (a
    :class:`~mitsuface.render.shading.Shading`) shades them; the ambient light occluded by
    ``occluders`` (vertices mm, triangles) where the shading occludes it."""
    from ..render.texture_queries import ambient_occlusion, directed_shading

    il = params.illumination
    materials = shading.extras_materials(params.material)
    if materials is None:
        S, B = directed_shading(P, N, il.direction, lit, il.directed_rgb, params.material, shading)
    else:  # eyes and teeth; the mouth cavity
        S, B = np.zeros((P.shape[0], 3), np.float32), np.zeros((P.shape[0], 3), np.float32)
        for sel, m in zip((part != 2, part == 2), materials):
            S[sel], B[sel] = directed_shading(P[sel], N[sel], il.direction, lit[sel], il.directed_rgb, m, shading)
    ao = (ambient_occlusion(*occluders, P, N, seed=seed) if shading.ambient_occluded else np.ones(P.shape[0]))
    return S + np.asarray(il.ambient_rgb, np.float64)[None] * ao[:, None], B


def _outline_weight(landmarks, part: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(k,) per extra vertex: 0 outside its eye's or the inner lips' outline (from the
    landmarks), rising to 1 at :data:`OUTLINE_MARGIN` of the outline's height inside it."""
    L = np.asarray(landmarks, np.float64)
    w = np.ones(part.shape[0])
    for pid, ids in OUTLINES.items():
        sel = part == pid
        poly = L[list(ids)]
        height = float(np.ptp(poly[:, 1]))
        w[sel] = 0.0 if height <= 0 else _ramp(_depth_inside(xy[sel], poly) / (OUTLINE_MARGIN * height), 0.0, 1.0)
    return w


def _corrected(model, params: RenderParameters, texture, rho, conf, Cx, y, xy, grey: bool, spp: int, seed: int):
    """One correction step of the seen extras' albedo: the textured head with these colours
    path traced at the photo's view (``spp``), and each seen vertex's albedo multiplied by
    photo / render (clipped to [0.5, 2])."""
    from ..render.relight import render_textured

    cam, ct = params.camera, params.color_transform
    W, H = cam.width_px, cam.height_px
    # render the photo's own colours where it sees the extras (not the blend with the
    # defaults, which would make the ratio overshoot at partial confidence)
    seen_colors = np.where((conf > 0)[:, None], rho, Cx)
    # only the window around the seen vertices is rendered (the same camera, cropped), its
    # sides in steps of WINDOW_STEP_PX (one render kernel for most photos)
    sel = xy[conf > 0]
    x0, y0 = (int(max(0, np.floor(v) - 4)) for v in sel.min(0))
    x1, y1 = int(min(W, np.ceil(sel[:, 0].max()) + 4)), int(min(H, np.ceil(sel[:, 1].max()) + 4))
    (x0, w), (y0, h) = widen_to_steps(x0, x1 - x0, W, WINDOW_STEP_PX), widen_to_steps(y0, y1 - y0, H, WINDOW_STEP_PX)
    window = cam.window(x0, y0, w, h)
    rgb, _ = render_textured(model, params, texture, camera=window, spp=spp, seed=seed + 7, extra_colors=seen_colors)
    r = sample_bilinear(rgb, xy[:, 0] - x0, xy[:, 1] - y0) / np.asarray(ct.gains, np.float64)[None]
    if grey:
        ratio = np.repeat(((y @ LUM) / np.maximum(r @ LUM, 1e-6))[:, None], 3, 1)
    else:
        ratio = _undo_contrast(y, ct.contrast) / np.maximum(r, 1e-6)
    ratio = np.where(np.isfinite(ratio), np.clip(ratio, 0.5, 2.0), 1.0)
    return np.where((conf > 0)[:, None], np.clip(rho * ratio, 0.0, 1.0), rho)


def extract_extras(model: MorphableModel, image: np.ndarray, params: RenderParameters, *,
                   landmarks: np.ndarray | None = None, renderer: str = "pbr", settings=None,
                   texture: np.ndarray | None = None, refine_spp: int = 64, seed: int = 0) -> ExtrasAlbedo:
    """The extras' albedo from one photo (module docstring).

    Args:
        image: (H, W, 3) linear photo at ``params.camera``'s resolution.
        landmarks: (68, 2) the photo's landmarks (px); None: the fitted model's, projected.
        settings: :class:`~mitsuface.texture.extract.ExtractionSettings` (its viewing-angle
            ramp, clipping limits and grey threshold); None: the defaults.
        texture: the face's albedo texture: if given, one correction step follows: the
            textured head with these colours is path traced at the photo's view
            (``refine_spp``) and each seen vertex's albedo is multiplied by photo / render
            (clipped to [0.5, 2]), which removes what the shading estimate (step 3: the
            ambient as occlusion only, no light bounced inside the eye socket and the
            mouth) gets wrong.
    """
    from ..render.scene_file import head_extras
    from ..render.shading import shading_for
    from ..render.texture_queries import visibility_and_shadow
    t0 = time.perf_counter()
    s = settings or ExtractionSettings()
    img = np.asarray(image, np.float32)
    H, W = img.shape[:2]
    cam = params.camera
    if (cam.width_px, cam.height_px) != (W, H):
        raise ValueError(f"params.camera is {cam.width_px}x{cam.height_px}, the image {W}x{H}")
    c = params.coefficients
    V = np.asarray(model.vertices(c), np.float64)
    Vx, Tx, Cx, part = head_extras(model, V)
    k = Vx.shape[0]
    if k == 0:
        z = np.zeros((0, 3))
        return ExtrasAlbedo(z, z, np.zeros(0), z, False, time.perf_counter() - t0)
    V_cam, P = params.pose.transform(V), params.pose.transform(Vx)
    T = np.asarray(model.triangles, np.int64)
    N = vertex_normals(P, Tx, weighting="angle")
    il = params.illumination
    ldir = il.direction
    seen, lit = visibility_and_shadow(V_cam, T, P, N, ldir, tolerance_mm=0.3, extra=(P, Tx))
    xy = project_points(P, cam)
    seen &= (xy[:, 0] >= 0.5) & (xy[:, 0] <= W - 0.5) & (xy[:, 1] >= 0.5) & (xy[:, 1] <= H - 0.5)
    photo = sample_bilinear(img, xy[:, 0], xy[:, 1])
    # the ambient light is occluded by the lids and lips for pbr (the phong baseline's is not)
    S, B = _extras_shading(shading_for(renderer), P, N, part, lit, params,
                           (np.concatenate([V_cam, P]), np.concatenate([T, Tx + V_cam.shape[0]])), seed)
    ct = params.color_transform
    y = _inverse_color_transform(photo, ct)
    grey = ct.contrast < s.grey_contrast
    if grey:
        rho = Cx * (((y - B) @ LUM) / np.maximum((Cx * S) @ LUM, 1e-6))[:, None]
    else:
        rho = (_undo_contrast(y, ct.contrast) - B) / np.maximum(S, 1e-6)
    # confidence
    view = -P / np.maximum(np.linalg.norm(P, axis=1, keepdims=True), 1e-9)
    conf = seen * _ramp(np.einsum("ij,ij->i", N, view), *s.view_cos)
    # shading magnitude: relative to a white surface facing the light (the texture's ramp is
    # relative to the median of its seen texels, which here are mostly in the dark)
    full = (np.mean(il.directed_rgb) / np.pi + np.mean(il.ambient_rgb))
    conf *= _ramp((S @ LUM) / max(full, 1e-9), *s.shading_fraction)
    conf *= ~_clipped(img, xy, s.clip_low, s.clip_high)
    conf *= _outline_weight(project_landmarks(model, params) if landmarks is None else landmarks, part, xy)
    bad = ~np.all(np.isfinite(rho), axis=1)
    rho = np.where(bad[:, None], Cx, np.clip(rho, 0.0, 1.0))
    conf[bad] = 0.0
    colors = conf[:, None] * rho + (1.0 - conf[:, None]) * Cx
    if texture is not None and np.any(conf > 0):
        rho = _corrected(model, params, texture, rho, conf, Cx, y, xy, grey, refine_spp, seed)
        colors = conf[:, None] * rho + (1.0 - conf[:, None]) * Cx
    return ExtrasAlbedo(colors.astype(np.float32), rho.astype(np.float32), conf.astype(np.float32),
                        Cx.astype(np.float32), bool(grey), time.perf_counter() - t0)


def blend_extras(items: list[ExtrasAlbedo]) -> ExtrasAlbedo:
    """Several photos' extras blended by confidence (the defaults where none sees a vertex)."""
    if len(items) == 1:
        return items[0]
    w = np.stack([it.confidence for it in items]).astype(np.float64)
    rho = np.stack([it.extracted for it in items]).astype(np.float64)
    total = w.sum(0)
    mix = (w[..., None] * rho).sum(0) / np.maximum(total, 1e-12)[:, None]
    conf = w.max(0)
    d = items[0].defaults.astype(np.float64)
    colors = np.where((total > 0)[:, None], conf[:, None] * mix + (1 - conf[:, None]) * d, d)
    return ExtrasAlbedo(colors.astype(np.float32), mix.astype(np.float32), conf.astype(np.float32),
                        items[0].defaults, all(it.grey for it in items), sum(it.seconds for it in items))
