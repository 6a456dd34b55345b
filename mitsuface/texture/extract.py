"""Illumination-corrected texture extraction (Blanz & Vetter 1999, section 4).

For every texel of the model's UV layout (default 1024^2):

1. its surface point and normal on the fitted face (camera frame): the UV layout is
   rasterised by a Mitsuba ray query (:mod:`.maps`), the fitted vertices and their normals
   are interpolated with the texel's barycentrics;
2. camera visibility and shadowing by the fitted light: Mitsuba ray queries
   (:func:`mitsuface.render.texture_queries.visibility_and_shadow`);
3. the photo sampled (bilinearly) at the point's projection;
4. the fitted colour transform undone in closed form: with ``y = (I' - o) / g`` and
   ``L`` the luminance, ``I = (y - (1 - c) L(y)) / c``; for a grey photo (``c`` < 0.05)
   only the luminance ``L(I) = L(y)`` is known, so the albedo keeps the model's chroma and
   takes its luminance from the photo (``grey = True`` in the result);
5. the fitted specular ``B`` subtracted and the fitted shading ``S`` divided out:
   the renderer's radiance is affine in the albedo, ``I = albedo * S + B``, with ``S``
   and ``B`` the directed light (evaluated per texel with the renderer's own BSDF and the
   texel's shadow ray) plus the ambient light (``pbr``: rendered in image space with the
   directed light off and albedo 1 and 0, which includes the ambient occlusion;
   ``phong``: unoccluded, ``S = ambient``);
6. a confidence in [0, 1] per texel: camera visibility x viewing angle x distance to
   the silhouette x distance to the face-region border x shading magnitude x unclipped
   photo pixels (:class:`ExtractionSettings` sets the ramps);
7. the albedo blended with the fallback by the confidence, where the fallback is the
   colour model's albedo times a smooth tone field (the confidence-weighted log ratio
   photo/model, push-pull filled at low resolution, :mod:`.fill`), optionally first from
   the mirrored texel (``symmetric_fill``).  Where the photo agrees with the model the
   fallback is the model's albedo; texels no photo sees have no holes or seams.
   Before the blend, seen texels in regions much darker than the model (hair) lose their
   confidence, and so do the patches those regions cut off from the face where they
   reach the edge of what the photo shows (fair hair above a fringe's dark strands).

Several photos of one person are extracted separately and blended by confidence
(:func:`blend_extractions`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..imaging import box_blur, face_region_mask, soft_border
from ..model.geometry import vertex_normals
from ..model.morphable import MorphableModel
from ..params import LUMINANCE_WEIGHTS, RenderParameters, project_points
from .fill import downsample_weighted, push_pull, upsample
from .maps import bake_vertex_data, fill_empty_texels, texel_map
from .symmetry import mirror_texels

__all__ = ["ExtractionSettings", "TextureExtraction", "extract_texture", "blend_extractions",
           "sample_bilinear", "BilinearTaps", "model_albedo_texture"]

LUM = np.asarray(LUMINANCE_WEIGHTS, np.float64)


@dataclass(frozen=True)
class ExtractionSettings:
    """Options of the extraction (named defaults; see the module docstring).

    Attributes:
        resolution: texture side R (R x R texels).
        ambient_spp: samples per pixel of the ambient shading renders (``pbr``).
        ambient_max_px: longer side of those renders (px).
        view_cos: (start, full) of the viewing-angle ramp on cos(normal, view).
        border_fraction: distance to the silhouette and to the face-region border at which
            the confidence reaches 1, as a fraction of the face's size in the photo.
        shading_fraction: (start, full) of the shading-magnitude ramp, relative to the
            median shading of the seen texels.
        clip_high, clip_low: photo values (linear) at or beyond which a pixel is clipped.
        grey_contrast: colour contrast below which the photo is treated as grey.
        tone_resolution: side of the tone field's grid (low-pass of the fallback's tone).
        tone_reach: how far (a fraction of R, as a Gaussian's σ on that grid) the tone
            field carries the tone of the confident texels' edge before it tends to their
            median tone: the edge's tone is the least trustworthy (grazing views, the
            shadow under a fringe, the silhouette), and carried over the scalp and the
            far cheek it painted them orange or brown on the demo.  0: the edge's tone
            everywhere (push-pull alone).
        use_face_region: weight by the landmark face region (hair and background out).
        symmetric_fill: fill unseen texels from their mirror image first.
        outlier_ratio: a seen texel whose albedo luminance is below this fraction of the
            colour model's is dark beyond skin detail (hair over the forehead, a fringe,
            a beard's shadow, a dark occluder) ...
        outlier_radius: ... and such texels count where they make up a region: the
            fraction of dark texels within this radius (fraction of R) is taken, and
        outlier_fraction: (start, full) of that fraction at which the confidence falls
            to 0, so moles and freckles (small) stay and hair (large) goes; an
            ``outlier_ratio`` of 0 turns this off.
        detached_fraction: a patch of confident texels that the outliers cut off from
            the face's main patch, that reaches the outer edge of what the photo shows and
            whose confidence sums to less than this fraction of the main patch's is the
            occluder's own continuation -- fair hair above the dark strands of a fringe --
            and gets no confidence (:func:`detached_patches`); 0 turns this off.
        blend: ``"confidence"`` (the full method) or ``"none"`` (raw division wherever the
            camera sees the texel, model elsewhere: an ablation).
        detail_radius: if > 0 (a fraction of R), the photo's albedo is replaced by the model's
            times the tone field times exp(log(albedo / model) minus its confidence-weighted
            box mean of this radius).  Meant to keep only fine detail over the model, it
            acts as a band-stop: measured on a test pattern at R = 256 and R/64, a checker
            of 2-texel squares stays (99 %), Gaussian bumps of sigma 2 / 4 / 8 / 16 / 32
            texels keep 43 / 53 / 73 / 86 / 90 % of their height (the tone field restores
            the large ones).  On the benchmark (192^2 photos)
            it scored within 0.05-0.35 dB of the full division (real scan 20.29 vs 19.94 dB,
            16 synthetic faces 28.09 vs 28.04, lights relative to the photo's): not the
            default.  0: the full division.
    """

    resolution: int = 1024
    ambient_spp: int = 16
    ambient_max_px: int = 256
    view_cos: tuple[float, float] = (0.15, 0.45)
    border_fraction: float = 0.05
    shading_fraction: tuple[float, float] = (0.08, 0.3)
    clip_high: float = 0.985
    clip_low: float = 2e-4
    grey_contrast: float = 0.05
    tone_resolution: int = 32
    tone_reach: float = 0.06
    use_face_region: bool = True
    symmetric_fill: bool = False
    outlier_ratio: float = 0.35
    outlier_radius: float = 0.012
    outlier_fraction: tuple[float, float] = (0.25, 0.5)
    detached_fraction: float = 0.25
    detail_radius: float = 0.0
    blend: str = "confidence"

    def __post_init__(self) -> None:
        if self.resolution < 16:
            raise ValueError(f"resolution must be >= 16, got {self.resolution}")
        for k in ("outlier_ratio", "outlier_radius", "detached_fraction", "detail_radius", "tone_reach"):
            v = getattr(self, k)
            if not (np.isfinite(v) and 0 <= v < 1):
                raise ValueError(f"{k} must be in [0, 1), got {v!r}")
        lo, hi = self.outlier_fraction
        if not 0 <= lo < hi or not np.isfinite(hi):
            raise ValueError(f"outlier_fraction must be (start, full) with 0 <= start < full, got {self.outlier_fraction!r}")
        if self.blend not in ("confidence", "none"):
            raise ValueError(f"blend must be confidence or none, got {self.blend!r}")


@dataclass(frozen=True, eq=False)
class TextureExtraction:
    """The result of an extraction, all (R, R[, 3]) float32, row 0 at the top (v = 1).

    Attributes:
        albedo: the final linear albedo texture (blended, filled).
        extracted: the raw illumination-corrected albedo (0 where no confidence).
        confidence: per texel, in [0, 1].
        lit: the photo as seen by each texel (linear, colour transform not undone; 0 where
            the camera does not see it): the raw lit texture.
        model_albedo: the colour model's albedo on the layout (0 outside it).
        covered: texels inside the UV layout.
        grey: only the luminance came from the photo (grey input, model chroma kept).
        seconds: time of the extraction.
    """

    albedo: np.ndarray
    extracted: np.ndarray
    confidence: np.ndarray
    lit: np.ndarray
    model_albedo: np.ndarray
    covered: np.ndarray
    grey: bool
    seconds: float


class BilinearTaps:
    """The four taps and weights of bilinear samples at continuous pixel coordinates (pixel
    (i, j) has its centre at (j + 0.5, i + 0.5); clamped at the borders) of images of size
    ``(H, W)``, computed once for several images (the extraction samples four at the
    ambient render's positions of its texels)."""

    def __init__(self, size: tuple[int, int], x: np.ndarray, y: np.ndarray):
        H, W = size
        self.size = (int(H), int(W))
        fx = np.clip(np.asarray(x, np.float64) - 0.5, 0, W - 1)
        fy = np.clip(np.asarray(y, np.float64) - 0.5, 0, H - 1)
        x0, y0 = np.floor(fx), np.floor(fy)
        self.ax, self.ay = fx - x0, fy - y0
        self.x0, self.y0 = x0.astype(np.int32), y0.astype(np.int32)  # (int32: the taps are kept)

    def __call__(self, img: np.ndarray) -> np.ndarray:
        """The samples of (H, W[, C]) ``img``: (N[, C])."""
        I = np.asarray(img)
        H, W = self.size
        if I.shape[:2] != self.size:
            raise ValueError(f"an image of {I.shape[:2]} for taps of {self.size}")
        ax, ay = (self.ax[:, None], self.ay[:, None]) if I.ndim == 3 else (self.ax, self.ay)
        x0, y0 = self.x0, self.y0
        x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
        return ((I[y0, x0] * (1 - ax) + I[y0, x1] * ax) * (1 - ay) + (I[y1, x0] * (1 - ax) + I[y1, x1] * ax) * ay)


def sample_bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of (H, W[, C]) at continuous pixel coordinates (pixel (i, j) has
    its centre at (j + 0.5, i + 0.5)); clamped at the borders."""
    return BilinearTaps(np.asarray(img).shape[:2], x, y)(img)


def model_albedo_texture(model: MorphableModel, coefficients, resolution: int = 1024) -> np.ndarray:
    """The colour model's albedo of ``coefficients`` on the layout, (R, R, 3) linear."""
    return np.clip(bake_vertex_data(model, np.clip(model.colors(coefficients), 0, 1), resolution), 0, 1)


def _ramp(x, lo, hi):
    return np.clip((np.asarray(x, np.float64) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)


def _inverse_color_transform(I, ct):
    g = np.asarray(ct.gains, np.float64)
    o = np.asarray(ct.offsets, np.float64)
    return (np.asarray(I, np.float64) - o) / np.where(np.abs(g) < 1e-6, 1e-6, g)


def _undo_contrast(y: np.ndarray, contrast: float) -> np.ndarray:
    """The colour-contrast step of the colour transform undone: ``I`` from
    ``y = c I + (1 - c) L(I)`` (``L(y) = L(I)``), (N, 3); ``contrast`` must be > 0."""
    return (y - (1.0 - contrast) * (y @ LUM)[:, None]) / contrast


def extract_texture(model: MorphableModel, image: np.ndarray, params: RenderParameters, *,
                    landmarks: np.ndarray | None = None, renderer: str = "pbr",
                    settings: ExtractionSettings = ExtractionSettings(), seed: int = 0) -> TextureExtraction:
    """Extract the illumination-corrected albedo texture of one photo (module docstring).

    Args:
        model: the morphable model (with a UV layout).
        image: (H, W, 3) linear RGB photo; ``params.camera`` must be at its resolution.
        params: the fitted parameters for this photo.
        landmarks: (68, 2) the photo's landmarks (for the face-region weight), or None.
        renderer: the renderer of the fit (``pbr`` or ``phong``): its shading is divided out.
    """
    t0 = time.perf_counter()
    s = settings
    img = np.asarray(image, np.float32)
    H, W = img.shape[:2]
    cam = params.camera
    if (cam.width_px, cam.height_px) != (W, H):
        raise ValueError(f"params.camera is {cam.width_px}x{cam.height_px}, the image {W}x{H}")
    tm = texel_map(model, s.resolution)
    R, ids = tm.resolution, tm.ids
    c = params.coefficients
    P, N, seen, lit, xy, photo = _texel_geometry(model, params, tm, img)
    S, B, alpha, acam, taps = _texel_shading(model, params, P, N, lit, xy, (W, H), renderer, s, seed)
    M = np.clip(tm.interpolate(np.clip(model.colors(c), 0, 1), ids), 0, 1)
    # undo the colour transform
    ct = params.color_transform
    y = _inverse_color_transform(photo, ct)
    grey = ct.contrast < s.grey_contrast
    if grey:
        num = y @ LUM - B @ LUM
        den = np.maximum((M * S) @ LUM, 1e-6)
        rho = M * (num / den)[:, None]
    else:
        rho = (_undo_contrast(y, ct.contrast) - B) / np.maximum(S, 1e-6)
    conf = _texel_confidence(P, N, seen, S, alpha, acam, taps, landmarks, W, s)
    conf *= ~_clipped(img, xy, s.clip_low, s.clip_high)
    bad = ~np.all(np.isfinite(rho), axis=1)
    rho = np.where(bad[:, None], M, rho)
    conf[bad] = 0.0
    rho = np.clip(rho, 0.0, 1.0)
    del P, N, S, B, y, xy, taps, alpha  # (N, 3) float64 each: 19 MB at 1024^2, not needed below

    def full(values, dtype=np.float64):
        out = np.zeros((R * R,) + values.shape[1:], dtype)
        out[ids] = values
        return out

    extracted = full(rho * (conf > 0)[:, None])
    conf_full, lit_tex, Mtex, raw = full(conf), full(photo * seen[:, None]), full(M), full(rho)
    seen_full = full(seen, bool)
    if s.blend == "confidence":
        conf_full, extracted, raw = _confident_texels(model, tm, raw, conf_full, Mtex, extracted, s)
    albedo = _blend(raw.reshape(R, R, 3), conf_full.reshape(R, R), Mtex.reshape(R, R, 3), tm,
                    s, seen_full.reshape(R, R), model.shape.mean.reshape(-1, 3))
    return TextureExtraction(albedo.astype(np.float32), extracted.reshape(R, R, 3).astype(np.float32),
                             conf_full.reshape(R, R).astype(np.float32), lit_tex.reshape(R, R, 3).astype(np.float32),
                             Mtex.reshape(R, R, 3).astype(np.float32), tm.covered, bool(grey),
                             time.perf_counter() - t0)


def _texel_geometry(model: MorphableModel, params: RenderParameters, tm, img: np.ndarray):
    """Per seen-able texel (the layout's ``ids``): camera-frame points and unit normals, whether
    the camera sees it and the light reaches it, its image position and the photo there."""
    from ..render.texture_queries import visibility_and_shadow

    H, W = img.shape[:2]
    V_cam = params.pose.transform(model.vertices(params.coefficients))
    T = np.asarray(model.triangles, np.int64)
    N_cam = vertex_normals(V_cam, T, weighting="angle")
    P = tm.interpolate(V_cam, tm.ids)
    N = tm.interpolate(N_cam, tm.ids)
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    seen, lit = visibility_and_shadow(V_cam, T, P, N, params.illumination.direction)
    xy = project_points(P, params.camera)
    inside = (xy[:, 0] >= 0.5) & (xy[:, 0] <= W - 0.5) & (xy[:, 1] >= 0.5) & (xy[:, 1] <= H - 0.5)
    seen &= inside
    return P, N, seen, lit, xy, sample_bilinear(img, xy[:, 0], xy[:, 1])


def _texel_shading(model, params, P, N, lit, xy, size, renderer: str, s: ExtractionSettings, seed: int):
    """(S, B): the shading and the specular term per texel (the directed light per texel, the
    ambient in image space), the coverage of the ambient render, its camera and the texels'
    bilinear taps in it (:class:`BilinearTaps`)."""
    from ..render.texture_queries import ambient_shading_images, directed_shading

    W, H = size
    il = params.illumination
    S_dir, B_dir = directed_shading(P, N, il.direction, lit, il.directed_rgb, params.material, renderer)
    scale = min(1.0, s.ambient_max_px / max(W, H))
    acam = params.camera.scaled(max(1, int(round(W * scale))), max(1, int(round(H * scale))))
    S_amb_img, B_amb_img, alpha = ambient_shading_images(model, params, acam, renderer=renderer,
                                                         spp=s.ambient_spp, seed=seed)
    taps = BilinearTaps(alpha.shape, xy[:, 0] * acam.width_px / W, xy[:, 1] * acam.height_px / H)
    S = S_dir + taps(S_amb_img)
    B = B_dir + taps(B_amb_img)
    return S, B, alpha, acam, taps


def _texel_confidence(P, N, seen, S, alpha, acam, taps, landmarks, W: int, s: ExtractionSettings) -> np.ndarray:
    """The confidence of each texel's division: seen, facing the camera, away from the
    silhouette and the face region's border, and well lit (``taps``: the texels' bilinear
    taps in the ambient render, :class:`BilinearTaps`)."""
    v = -P / np.maximum(np.linalg.norm(P, axis=1, keepdims=True), 1e-9)
    conf = seen.astype(np.float64) * _ramp(np.einsum("ij,ij->i", N, v), *s.view_cos)
    face_px = _face_size_px(alpha, landmarks, acam.width_px / W)
    r_border = max(1, int(round(s.border_fraction * face_px)))
    conf *= taps(soft_border(alpha > 0.5, r_border))
    if s.use_face_region and landmarks is not None:
        region = face_region_mask(np.asarray(landmarks) * acam.width_px / W, acam.width_px, acam.height_px)
        conf *= taps(soft_border(region > 0.5, r_border))
    SL = S @ LUM
    med = float(np.median(SL[conf > 0])) if np.any(conf > 0) else 1.0
    return conf * _ramp(SL / max(med, 1e-9), *s.shading_fraction)


def _confident_texels(model: MorphableModel, tm, raw, conf_full, Mtex, extracted, s: ExtractionSettings):
    """The full method's confidence: dark outlier regions (hair) out, the face's own dark
    features kept, patches the outliers cut off the face dropped; (conf, extracted, raw)."""
    R, ids = tm.resolution, tm.ids
    w = _outlier_weight(raw.reshape(R, R, 3), conf_full.reshape(R, R), Mtex.reshape(R, R, 3), s).reshape(-1)
    if model.has_ibug68:  # lashes, the eyes' openings, nostrils and the mouth are dark by nature
        w[ids] = np.maximum(w[ids], _texel_feature_exemption(model, tm))
    seen_region = conf_full.reshape(R, R) > 0
    conf_full = conf_full * w
    if s.detached_fraction > 0:
        cut = detached_patches(conf_full.reshape(R, R), seen_region, s.detached_fraction).reshape(-1)
        conf_full[cut] = 0.0
    extracted = extracted * (conf_full > 0)[:, None]
    if s.detail_radius > 0:
        raw = _detail_only(raw.reshape(R, R, 3), conf_full.reshape(R, R), Mtex.reshape(R, R, 3),
                           tm.covered, s).reshape(-1, 3)
        extracted = raw * (conf_full > 0)[:, None]
    return conf_full, extracted, raw


def _face_size_px(alpha: np.ndarray, landmarks, scale: float) -> float:
    if landmarks is not None:
        lm = np.asarray(landmarks, np.float64) * scale
        return float(max(np.ptp(lm[:, 0]), np.ptp(lm[:, 1])))
    ys, xs = np.nonzero(alpha > 0.5)
    return float(max(np.ptp(xs), np.ptp(ys))) if xs.size else 1.0


def _clipped(img, xy, lo, hi):
    """A texel's photo sample touches a clipped pixel (any of its 4 bilinear taps)."""
    H, W = img.shape[:2]
    mx = img.max(axis=2)
    c = (mx >= hi) | (mx <= lo)
    d = c.copy()  # d[y, x]: any of c[y:y+2, x:x+2]
    d[:, :-1] |= c[:, 1:]
    d[:-1, :] |= d[1:, :].copy()
    x0 = np.floor(np.clip(xy[:, 0] - 0.5, 0, W - 1)).astype(np.int64)
    y0 = np.floor(np.clip(xy[:, 1] - 0.5, 0, H - 1)).astype(np.int64)
    return d[y0, x0]


def _outlier_weight(rho, conf, M, s: ExtractionSettings) -> np.ndarray:
    """(R, R) factor of the confidence: 0 inside regions of seen texels much darker than the
    colour model (``ExtractionSettings.outlier_*``), 1 elsewhere."""
    if s.outlier_ratio <= 0:
        return np.ones(conf.shape)
    seen = conf > 0
    dark = seen & ((rho @ LUM) < s.outlier_ratio * (M @ LUM))
    r = max(1, int(round(s.outlier_radius * conf.shape[0])))
    frac = box_blur(dark.astype(np.float64), r) / np.maximum(box_blur(seen.astype(np.float64), r), 1e-6)
    return 1.0 - _ramp(frac, *s.outlier_fraction)


TOUCH_FRACTION = 2.0 / 1024
"""How near (a fraction of the texture's side) a detached patch must come to what the photo
does not show to count as touching it (:func:`detached_patches`)."""


def detached_patches(conf: np.ndarray, seen_region: np.ndarray, max_fraction: float) -> np.ndarray:
    """(R, R) bool: the texels of the confident patches to drop (``ExtractionSettings.detached_fraction``).

    The patches are the connected components of ``conf > 0.05``; the main one is that of
    the largest summed confidence.  Another is dropped when its sum is below
    ``max_fraction`` of the main one's and it touches (within :data:`TOUCH_FRACTION` of the
    texture's side, 2 texels at 1024²) the outside of ``seen_region`` -- the texels seen
    before the outlier test, holes (eyes, nostrils, mouth) filled -- so that a patch walled
    in by outliers alone (an eye behind the frame of glasses) stays.  The reach scales with
    the resolution: a fixed 2 texels at 2048² kept the demo's fair hair above its fringe.
    """
    from scipy import ndimage

    touch = max(2, int(round(TOUCH_FRACTION * conf.shape[0])))
    lab, n = ndimage.label(conf > 0.05)
    if n < 2:
        return np.zeros(conf.shape, bool)
    idx = np.arange(1, n + 1)
    mass = np.asarray(ndimage.sum(conf, lab, index=idx))
    main = int(np.argmax(mass))
    outside = ndimage.binary_dilation(~ndimage.binary_fill_holes(seen_region), iterations=touch)
    touches = np.asarray(ndimage.maximum(outside, lab, index=idx)) > 0
    drop = touches & (mass < max_fraction * mass[main])
    drop[main] = False
    return np.concatenate([[False], drop])[lab]


FEATURE_LANDMARKS = tuple(range(17, 27)) + tuple(range(31, 48)) + tuple(range(60, 68))
"""iBUG-68 points (brows, nostrils, eyes, inner lips) near which dark texels are the face's
own features, not outliers (:func:`_outlier_weight` does not apply there)."""
FEATURE_RADIUS_MM = (4.0, 7.0)
"""The exemption is whole within the first distance of a feature landmark and fades to none
at the second (a hard edge at 7 mm drew dark discs on the demo's forehead where its fringe
of hair crossed the brows' ends: hair inside the circles kept full confidence, hair
outside it none)."""


_EXEMPTIONS: dict[tuple[str, int], np.ndarray] = {}
""":func:`feature_exemption` of the covered texels by (model id, resolution): it depends only
on the model's mean shape and the UV layout (0.3-0.7 s at 1024^2; a batch worker computes it once)."""


def _texel_feature_exemption(model: MorphableModel, tm) -> np.ndarray:
    key = (model.id, int(tm.resolution))
    if key not in _EXEMPTIONS:
        if len(_EXEMPTIONS) > 3:
            _EXEMPTIONS.clear()
        _EXEMPTIONS[key] = feature_exemption(model, tm.interpolate(model.shape.mean.reshape(-1, 3), tm.ids))
    return _EXEMPTIONS[key]


def feature_exemption(model: MorphableModel, points_mm: np.ndarray) -> np.ndarray:
    """(N,) in [0, 1]: how far mean-face points are exempt from the outlier test -- 1 within
    ``FEATURE_RADIUS_MM[0]`` of a :data:`FEATURE_LANDMARKS` vertex, 0 beyond
    ``FEATURE_RADIUS_MM[1]``, a linear ramp between."""
    from scipy.spatial import cKDTree

    L = model.shape.mean.reshape(-1, 3)[np.asarray(model.ibug68)[list(FEATURE_LANDMARKS)]]
    d, _ = cKDTree(L).query(points_mm)
    return 1.0 - _ramp(d, *FEATURE_RADIUS_MM)


def _detail_only(rho, conf, M, covered, s: ExtractionSettings) -> np.ndarray:
    """The model's albedo x the tone field x the high-pass of log(rho / M) (``detail_radius``;
    see :class:`ExtractionSettings` for what it does to each scale)."""
    r = max(1, int(round(s.detail_radius * rho.shape[0])))
    logr = np.log(np.maximum(rho, 1e-3)) - np.log(np.maximum(M, 1e-3))
    w = conf * covered
    low = box_blur(logr * w[..., None], r) / np.maximum(box_blur(w, r), 1e-6)[..., None]
    tone = _tone_field(rho, conf, M, covered, s.tone_resolution, s.tone_reach)
    return np.clip(M * tone * np.exp(logr - low), 0.0, 1.0)


def _tone_field(rho, conf, M, covered, tone_res, reach: float = 0.0):
    """exp of the low-pass, push-pull filled, confidence-weighted log(rho / M); with
    ``reach`` > 0 (a fraction of R) the fill tends to the face's median tone farther than
    about that from the confident texels instead of carrying the edge's tone everywhere."""
    R = rho.shape[0]
    logr = np.log(np.maximum(rho, 1e-3)) - np.log(np.maximum(M, 1e-3))
    x, w = logr, conf * covered
    while x.shape[0] > tone_res:
        x, w = downsample_weighted(x, w)
    wl = np.clip(w * 4.0, 0.0, 1.0)
    field = push_pull(x, wl)
    confident = conf > 0.5
    if reach > 0 and confident.any():
        from scipy import ndimage

        sig = reach * x.shape[0]
        support = np.clip(2.0 * ndimage.gaussian_filter(wl, sig, mode="constant"), 0.0, 1.0)[..., None]
        g = np.median(logr[confident], axis=0)
        field = support * field + (1.0 - support) * g
    return np.exp(upsample(field, (R, R)))


def _blend(rho, conf, M, tm, s: ExtractionSettings, seen, mean_vertices):
    covered = tm.covered
    if s.blend == "none":
        out = np.where(seen[..., None], rho, M)
        return fill_empty_texels(out, covered)
    fallback = M * _tone_field(rho, conf, M, covered, s.tone_resolution, s.tone_reach)
    if s.symmetric_fill:
        mids = mirror_texels(tm, mean_vertices)
        R = covered.shape[0]
        fr, fc = rho.reshape(-1, 3), conf.reshape(-1)
        mrho = np.where(mids[:, None] >= 0, fr[np.maximum(mids, 0)], 0.0)
        mconf = np.where(mids >= 0, fc[np.maximum(mids, 0)], 0.0)
        fb = fallback.reshape(-1, 3)
        fallback = (mconf[:, None] * mrho + (1 - mconf[:, None]) * fb).reshape(R, R, 3)
    out = conf[..., None] * rho + (1.0 - conf[..., None]) * fallback
    out = np.where(covered[..., None], np.clip(out, 0.0, 1.0), 0.0)
    return fill_empty_texels(out, covered)


def blend_extractions(items: list[TextureExtraction], model: MorphableModel,
                      settings: ExtractionSettings = ExtractionSettings()) -> TextureExtraction:
    """One texture from several photos of one person: the raw albedos averaged with
    their confidences as weights, the confidence ``1 - prod(1 - c_i)``, then blended
    with the fallback as for one photo."""
    if len(items) == 1:
        return items[0]
    tm = texel_map(model, settings.resolution)
    C = np.stack([e.confidence.astype(np.float64) for e in items])
    X = np.stack([e.extracted.astype(np.float64) for e in items])
    wsum = C.sum(0)
    rho = (C[..., None] * X).sum(0) / np.maximum(wsum[..., None], 1e-9)
    conf = 1.0 - np.prod(1.0 - C, axis=0)
    M = items[0].model_albedo
    rho = np.where(wsum[..., None] > 0, rho, M)
    seen = np.any(np.stack([e.lit.max(-1) > 0 for e in items]), axis=0)
    albedo = _blend(rho, conf, M, tm, settings, seen, model.shape.mean.reshape(-1, 3))
    lit = items[int(np.argmax([e.confidence.sum() for e in items]))].lit
    return TextureExtraction(albedo.astype(np.float32), (rho * (conf > 0)[..., None]).astype(np.float32),
                             conf.astype(np.float32), lit, M, items[0].covered,
                             all(e.grey for e in items), sum(e.seconds for e in items))
