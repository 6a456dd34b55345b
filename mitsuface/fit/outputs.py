"""Writing a fit's results: parameters, meshes, renders, residuals, novel views, report.

The results are replaced as a set (:func:`mitsuface.io.atomic.atomic_folder`): every
file, the caller's extra files such as ``summary.json`` included, is written into a fresh
folder beside ``out``, which is then swapped in; the earlier result is moved aside by the
swap and removed afterwards, so no stale file of an earlier fit (e.g. the ``*_1`` files of
a two-photo fit) survives, and a failure or a signal leaves the earlier result as it was.
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from ..model.morphable import MorphableModel
from ..params import Pose, RenderParameters, project_points
from .optimize import stage_camera
from .pipeline import PhotoFit

__all__ = ["write_fit_outputs", "novel_view", "report_image", "fitted_landmarks_px", "OUTPUT_RESOLUTION"]

OUTPUT_RESOLUTION = 512
"""Longer side of the output renders (px)."""
BACKGROUND = 0.18
"""Linear grey behind the novel views."""
NOVEL_VIEW_SPP_FACTOR = 4
"""The novel views (three report tiles) and the report's picture of the reconstruction are
path-traced at this many times the outputs' ``spp``: at the default 32 the fitted ambient
light left visible grain on the skin of the textured reconstruction (a sandpaper look); at
128 it is gone for +1.3 s per tile on 2 cores (0.56 s -> 1.86 s, measured on the demo's fit)."""


REPORT_TILE = 256
"""Side of the report's tiles and of the novel views (px)."""


def novel_view(p: RenderParameters, azimuth_rad: float) -> RenderParameters:
    """The fitted face seen from another azimuth, frontal elevation, centred."""
    dist = abs(p.pose.translation_mm[2])
    return p.replace(pose=Pose(azimuth_rad, 0.0, 0.0, (0.0, 0.0, -dist)))


def _tile(img: np.ndarray, size: int) -> np.ndarray:
    from .optimize import resize_image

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
    from ..io.image import srgb_decode

    return srgb_decode(np.asarray(im, np.float32) / 255.0).astype(np.float32)


def report_image(photo: np.ndarray, fit_rgb: np.ndarray, alpha: np.ndarray, views: list[np.ndarray],
                 history, tile: int = REPORT_TILE, box: tuple[int, int, int] | None = None,
                 recon: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """input | fit (or the reconstruction) | overlay | residual on top, novel views and energy
    curves below.

    ``box`` = (x0, y0, size) crops the top row to the face (see ``pipeline.face_crop``).
    ``recon`` = (rgb, alpha): the reconstruction in the photo's camera (extracted texture,
    eyes, mouth and teeth) shown as the second picture instead of the fit's render, whose
    mesh has openings there; the overlay and the residual stay the fit's.  It is rendered
    already framed as the tile (the camera of ``box``, at ``tile`` px): at the outputs' 32
    spp a 512² render cropped and shrunk kept the sandpaper grain of the novel views.
    """
    from .pipeline import _crop

    def crop(a):
        return a if box is None else _crop(a, *box)[0]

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
    return np.concatenate([top, bottom], axis=0)


def write_fit_outputs(model: MorphableModel, pf: PhotoFit, out, *, renderer: str = "pbr",
                      final_integrator: str = "path", spp: int = 32,
                      extra_files: Mapping[str, Callable[[Path], object]] | None = None) -> dict[str, Path]:
    """Render and write all outputs of a fit as folder ``out`` (see the module docstring).

    Args:
        extra_files: name -> writer(path) of more files written inside the same atomic
            step (the CLI's ``summary.json``).
    Returns:
        name -> final path of every file written.
    """
    from ..io.atomic import atomic_folder
    from ..io.image import write_exr, write_png
    from ..io.landmarks import write_pts
    from ..io.mesh import save_mesh
    from ..render.face_renderer import FaceRenderer, RenderSettings

    out = Path(out)
    written: dict[str, str] = {}
    with atomic_folder(out) as tmp:
        integ = final_integrator if renderer == "pbr" else "direct"
        p0 = pf.result.params[0]
        V = model.vertices(p0.coefficients)
        C = model.colors(p0.coefficients)
        save_mesh(tmp / "face.ply", V, model.triangles, colors=C)
        save_mesh(tmp / "face.obj", V, model.triangles, colors=C, texcoords=model.texcoords,
                  face_texcoords=model.face_texcoords)  # replaced by the textured one below, if any
        written["face.ply"] = "face.ply"
        written["face.obj"] = "face.obj"
        tex = extra = None
        if model.texcoords is not None:  # albedo/confidence/lit textures, textured OBJ and GLB, scene.xml
            from ..texture.outputs import fit_texture, write_texture_files

            ex, extras = fit_texture(model, pf, renderer=renderer)
            write_texture_files(model, ex, p0, tmp, renderer=renderer, extras=extras)
            tex = ex.albedo
            extra = extras.colors if extras.colors.shape[0] else None
        for i, (photo, p) in enumerate(zip(pf.photos, pf.result.params)):
            sfx = "" if i == 0 else f"_{i}"
            h, w = photo.image.shape[:2]
            cam = stage_camera(p.camera, min(OUTPUT_RESOLUTION, max(w, h)))
            pr = p.replace(camera=cam)
            r = FaceRenderer(model, cam, RenderSettings(renderer=renderer, integrator=integ, spp=spp,
                                                        pixel_filter="gaussian", segmented=p.coefficients.segmented))
            rgb, alpha = r.render_numpy(pr, spp=spp)
            aov = r.aovs_numpy(pr)
            from .optimize import resize_image

            photo_small = resize_image(photo.image, cam.width_px, cam.height_px)
            from .pipeline import face_crop

            box = face_crop(photo.landmarks * cam.width_px / w, cam.width_px, cam.height_px)
            composite = alpha[..., None] * rgb + (1 - alpha[..., None]) * photo_small
            resid = np.abs(rgb - photo_small) * alpha[..., None]
            # frame the face: its height fills ~85 % of the tile at the fitted distance
            extent = float(np.ptp(model.vertices(p.coefficients)[:, 1]))
            f_view = 0.85 * REPORT_TILE * abs(p.pose.translation_mm[2]) / max(extent, 1.0)
            vcam = dataclasses.replace(cam, width_px=REPORT_TILE, height_px=REPORT_TILE, focal_px=f_view,
                                       principal_point_px=None)
            view_spp = spp * NOVEL_VIEW_SPP_FACTOR
            if tex is not None:  # the reconstruction: extracted texture, eyes, mouth and teeth, path traced
                from ..render.relight import render_textured
                from ..texture.reconstruction import as_photo

                def view(q, p=p, i=i):
                    v_rgb, v_alpha = render_textured(model, q, tex, camera=vcam, spp=view_spp, seed=i,
                                                     extra_colors=extra)
                    return as_photo(v_rgb, p), v_alpha  # the camera's offsets and contrast: grey photo, grey views
            else:
                view = partial(FaceRenderer(model, vcam, RenderSettings(
                    renderer=renderer, integrator=integ, spp=view_spp, pixel_filter="gaussian",
                    segmented=p.coefficients.segmented)).render_numpy, spp=view_spp)
            recon = None
            if tex is not None:  # rendered in the report's tile: the face box's view at 256², view_spp
                from .pipeline import _shift_camera

                tcam = _shift_camera(cam, -box[0], -box[1], box[2], box[2]).scaled(REPORT_TILE)
                r_rgb, r_alpha = render_textured(model, p, tex, camera=tcam, spp=view_spp, seed=i,
                                                 extra_colors=extra)
                recon = (as_photo(r_rgb, p), r_alpha)
            views = []
            for az in (-math.pi / 4, 0.0, math.pi / 4):
                v_rgb, v_alpha = view(novel_view(p, az).replace(camera=vcam))
                views.append(v_rgb * v_alpha[..., None] + BACKGROUND * (1.0 - v_alpha[..., None]))
            files = {
                f"params{sfx}.json": lambda path, p=p: p.save(path),
                f"landmarks{sfx}.pts": lambda path, p=p: write_pts(path, fitted_landmarks_px(model, p)),
                f"fit{sfx}.png": lambda path: write_png(path, composite),
                f"fit{sfx}.exr": lambda path: write_exr(path, rgb, {"albedo": aov["albedo"], "normals": aov["normals"],
                                                                    "depth": aov["depth"], "mask": alpha}),
                f"render{sfx}.png": lambda path: write_png(path, rgb * alpha[..., None]),
                f"residual{sfx}.png": lambda path: write_png(path, np.clip(resid * 4, 0, 1)),
                f"novel_views{sfx}.png": lambda path: write_png(path, np.concatenate(views, axis=1)),
                f"report{sfx}.png": lambda path: write_png(path, report_image(photo_small, rgb, alpha, views,
                                                                             pf.result.history, box=box, recon=recon)),
            }
            for name, writer in files.items():
                writer(tmp / name)
                written[name] = name
        for name, writer in (extra_files or {}).items():
            writer(tmp / name)
        names = sorted(e.name for e in tmp.iterdir())
    return {name: out / name for name in names}


def fitted_landmarks_px(model: MorphableModel, p: RenderParameters) -> np.ndarray:
    """The fitted model's 68 landmarks projected into the input image (internal coords)."""
    V = model.vertices(p.coefficients)[model.ibug68]
    return project_points(p.pose.transform(V), p.camera)
