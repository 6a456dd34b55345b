"""The fit's report picture and its novel views of the reconstruction.

``report.png`` is input | the reconstruction in the photo's camera | the fit's overlay |
its residual on top, three novel views of the textured reconstruction (with its eyes and
teeth, path traced) and the energy curves per stage below (:func:`report_image`).
"""
from __future__ import annotations

import math

import numpy as np

from ..imaging import crop_square, resize_image
from ..io.image import srgb_decode
from ..model.morphable import MorphableModel
from ..params import Camera, Pose, RenderParameters

__all__ = ["report_image", "label_tile", "novel_view", "view_camera", "novel_views", "NOVEL_VIEW_AZIMUTHS_RAD",
           "REPORT_TILE", "NOVEL_VIEW_SPP_FACTOR", "DENOISED_VIEW_SPP_DIVISOR", "BACKGROUND", "view_sampling"]

BACKGROUND = 0.18
"""Linear grey behind the novel views."""
NOVEL_VIEW_SPP_FACTOR = 4
"""Without a denoiser (:func:`mitsuface.imaging.denoiser_available`) the novel views (three
report tiles) and the report's picture of the reconstruction are path-traced at this many
times the outputs' ``spp``: at the default 32 the fitted ambient light left visible grain on
the skin of the textured reconstruction (a sandpaper look); at 128 it is gone for +1.3 s per
tile on 2 cores (0.56 s -> 1.86 s, measured on the demo's fit)."""
DENOISED_VIEW_SPP_DIVISOR = 8
"""With the denoiser they are rendered at the outputs' ``spp`` / this, rounded up to a power
of 4 (4 at the default 32), and denoised (:func:`mitsuface.render.relight.render_textured`'s
``denoised``).  Measured on the demo's fit (SSIM against 1024 spp of the three views and the
reconstruction tile, scripts/bench_wall.py): 128 spp as before 0.961; denoised 4 spp 0.991,
16 spp 0.993; 2.6 s instead of 23 s for the four pictures on the loaded 2-core machine."""
REPORT_TILE = 256
"""Side of the report's tiles and of the novel views (px)."""
NOVEL_VIEW_AZIMUTHS_RAD = (-math.pi / 4, 0.0, math.pi / 4)
"""The novel views' azimuths."""


def view_sampling(output_spp: int, *, denoiser: bool) -> tuple[int, bool]:
    """(samples per pixel, denoised) of the novel views and the reconstruction's picture for
    the outputs' ``output_spp`` (see :data:`DENOISED_VIEW_SPP_DIVISOR`)."""
    if denoiser:
        return max(1, -(-int(output_spp) // DENOISED_VIEW_SPP_DIVISOR)), True
    return int(output_spp) * NOVEL_VIEW_SPP_FACTOR, False


def novel_view(p: RenderParameters, azimuth_rad: float) -> RenderParameters:
    """The fitted face seen from another azimuth, frontal elevation, centred."""
    dist = abs(p.pose.translation_mm[2])
    return p.replace(pose=Pose(azimuth_rad, 0.0, 0.0, (0.0, 0.0, -dist)))


def view_camera(model: MorphableModel, p: RenderParameters, size: int = REPORT_TILE) -> Camera:
    """A centred square camera framing the face of ``p`` at its fitted distance: the face's
    height fills about 85 % of the ``size`` px image."""
    extent = float(np.ptp(model.vertices(p.coefficients)[:, 1]))
    return Camera(size, size, 0.85 * size * abs(p.pose.translation_mm[2]) / max(extent, 1.0))


def novel_views(render, p: RenderParameters, camera: Camera) -> list[np.ndarray]:
    """The face of ``p`` from each of :data:`NOVEL_VIEW_AZIMUTHS_RAD` over the grey
    :data:`BACKGROUND`: ``render(params) -> (rgb, alpha)`` renders one view in ``camera``."""
    views = []
    for az in NOVEL_VIEW_AZIMUTHS_RAD:
        rgb, alpha = render(novel_view(p, az).replace(camera=camera))
        views.append(rgb * alpha[..., None] + BACKGROUND * (1.0 - alpha[..., None]))
    return views


def _tile(img: np.ndarray, size: int) -> np.ndarray:
    """``img`` shrunk to fit a ``size`` x ``size`` tile, centred on black."""
    h, w = img.shape[:2]
    s = size / max(h, w)
    small = resize_image(img, max(1, int(round(w * s))), max(1, int(round(h * s))))
    out = np.zeros((size, size, 3), np.float32)
    y0, x0 = (size - small.shape[0]) // 2, (size - small.shape[1]) // 2
    out[y0:y0 + small.shape[0], x0:x0 + small.shape[1]] = small
    return out


def _curves(history, width: int, height: int) -> np.ndarray:
    """Energy per iteration (log scale), one colour per stage, as a linear image."""
    from PIL import Image, ImageDraw

    im = Image.new("RGB", (width, height), (255, 255, 255))
    d = ImageDraw.Draw(im)
    if history:
        e = np.log10(np.maximum([h.energy for h in history], 1e-9))
        lo, hi = float(e.min()), float(e.max()) + 1e-9
        colours = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189)]
        n = len(e)
        pts = [(10 + (width - 20) * i / max(n - 1, 1), height - 20 - (height - 40) * (v - lo) / (hi - lo))
               for i, v in enumerate(e)]
        for i in range(1, n):
            d.line([pts[i - 1], pts[i]], fill=colours[history[i].stage_index % len(colours)], width=2)
        seen = set()
        for i, h in enumerate(history):
            if h.stage not in seen:
                seen.add(h.stage)
                d.text((pts[i][0] + 2, 4 + 12 * (len(seen) - 1)), h.stage,
                       fill=colours[h.stage_index % len(colours)])
        d.text((10, height - 16), f"log10 E: {lo:.2f} .. {hi:.2f}", fill=(0, 0, 0))
    return srgb_decode(np.asarray(im, np.float32) / 255.0).astype(np.float32)


def label_tile(img: np.ndarray, text: str, bar_px: int = 22) -> np.ndarray:
    """``img`` (linear RGB) with a dark bar above it holding ``text``."""
    from PIL import Image, ImageDraw

    w = img.shape[1]
    bar = Image.new("RGB", (w, bar_px), (24, 24, 24))
    ImageDraw.Draw(bar).text((6, 5), text[: max(1, w // 6)], fill=(235, 235, 235))
    return np.concatenate([srgb_decode(np.asarray(bar, np.float32) / 255.0).astype(np.float32),
                           np.asarray(img, np.float32)], axis=0)


def report_image(photo: np.ndarray, fit_rgb: np.ndarray, alpha: np.ndarray, views: list[np.ndarray],
                 history, tile: int = REPORT_TILE, box: tuple[int, int, int] | None = None,
                 recon: tuple[np.ndarray, np.ndarray] | None = None,
                 uncertainty: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """input | fit (or the reconstruction) | overlay | residual on top, novel views and energy
    curves below; with ``uncertainty`` (front and side pictures of :func:`uncertainty_tiles`)
    a fifth column: where the shape is reliable and where it is the prior's guess.

    ``box`` = (x0, y0, size) crops the top row to the face (see :func:`mitsuface.imaging.face_crop`).
    ``recon`` = (rgb, alpha): the reconstruction in the photo's camera (extracted texture,
    eyes, mouth and teeth) shown as the second picture instead of the fit's render, whose
    mesh has openings there; the overlay and the residual stay the fit's.  It is rendered
    already framed as the tile (the camera of ``box``, at ``tile`` px): at the outputs' 32
    spp a 512² render cropped and shrunk kept the sandpaper grain of the novel views.
    """
    def crop(a):
        return a if box is None else crop_square(a, *box)[0]

    photo, fit_rgb, alpha = crop(photo), crop(fit_rgb), crop(alpha)
    shown = fit_rgb * alpha[..., None] if recon is None else recon[0] * recon[1][..., None]
    overlay = alpha[..., None] * fit_rgb + (1 - alpha[..., None]) * photo
    resid = np.abs(fit_rgb - photo).mean(axis=-1) * alpha
    resid_rgb = np.stack([np.clip(resid * 4, 0, 1)] * 3, -1) * np.array([1.0, 0.35, 0.1], np.float32)
    top = np.concatenate([_tile(photo, tile), _tile(shown, tile), _tile(overlay, tile),
                          _tile(resid_rgb, tile)], axis=1)
    bottom_tiles = [_tile(v, tile) for v in views[:3]]
    while len(bottom_tiles) < 3:
        bottom_tiles.append(np.zeros((tile, tile, 3), np.float32))
    bottom = np.concatenate(bottom_tiles + [_curves(history, tile, tile)], axis=1)
    if uncertainty is not None:
        top = np.concatenate([top, _tile(uncertainty[0], tile)], axis=1)
        bottom = np.concatenate([bottom, _tile(uncertainty[1], tile)], axis=1)
    return np.concatenate([top, bottom], axis=0)


SIGMA_SCALE_MM = 4.0
"""The colour scale of the uncertainty pictures: dark blue at 0, yellow at this σ and above."""


def sigma_colors(std_mm: np.ndarray, scale_mm: float = SIGMA_SCALE_MM) -> np.ndarray:
    """(n, 3) linear RGB of per-vertex standard deviations: blue (sure) -> green -> yellow (the prior's guess)."""
    t = np.clip(np.asarray(std_mm, np.float64) / scale_mm, 0.0, 1.0)[:, None]
    stops = np.array([[0.02, 0.03, 0.25], [0.0, 0.35, 0.35], [0.15, 0.6, 0.1], [0.9, 0.8, 0.05]])
    x = t * (len(stops) - 1)
    i = np.minimum(x.astype(int), len(stops) - 2)[:, 0]
    f = x - i[:, None]
    return (1 - f) * stops[i] + f * stops[i + 1]


def uncertainty_tiles(model: MorphableModel, p: RenderParameters, std_mm: np.ndarray,
                      tile: int = REPORT_TILE) -> tuple[np.ndarray, np.ndarray]:
    """Front and side (yaw 60 degrees) pictures of the fitted face coloured by the shape's
    posterior standard deviation per vertex, labelled with the scale."""
    from ..model.preview import render_preview

    V = model.vertices(p.coefficients)
    col = sigma_colors(std_mm)
    pics = [render_preview(V, model.triangles, col, size=tile, yaw_deg=yaw) for yaw in (0.0, 60.0)]
    med = float(np.median(std_mm))
    return (label_tile(pics[0][: tile - 22], f"shape sigma: median {med:.1f} mm")[:tile],
            label_tile(pics[1][: tile - 22], f"blue 0 .. yellow {SIGMA_SCALE_MM:g} mm")[:tile])


def refresh_report(report: np.ndarray, recon: tuple[np.ndarray, np.ndarray], views: list[np.ndarray],
                   tile: int = REPORT_TILE) -> np.ndarray:
    """A report picture (of :func:`report_image`) with its picture of the reconstruction (the
    top row's second tile) and its novel views (the bottom row's first three) replaced."""
    out = np.array(report, np.float32, copy=True)
    out[:tile, tile:2 * tile] = _tile(recon[0] * recon[1][..., None], tile)
    for k, v in enumerate(views[:3]):
        out[tile:2 * tile, k * tile:(k + 1) * tile] = _tile(v, tile)
    return out
