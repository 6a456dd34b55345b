"""Writing a fit folder (:mod:`.folder` lists its files): parameters, meshes, renders, texture, report.

The results are replaced as a set (:func:`mitsuface.io.atomic.atomic_folder`): every
file, the caller's extra files such as ``summary.json`` included, is written into a fresh
folder beside ``out``, which is then swapped in; the earlier result is moved aside by the
swap and removed afterwards, so no stale file of an earlier fit (e.g. the ``*_1`` files of
a two-photo fit) survives, and a failure or a signal leaves the earlier result as it was.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import time
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from ..imaging import face_crop, resize_image
from ..io.atomic import atomic_folder
from ..io.image import read_image, srgb_decode, write_exr, write_png
from ..io.landmarks import read_pts, write_pts
from ..io.mesh import save_mesh
from ..model.morphable import MorphableModel
from ..params import LUMINANCE_WEIGHTS, RenderParameters, project_landmarks
from ..texture.extract import ExtractionSettings, TextureExtraction
from ..texture.extras import ExtrasAlbedo
from ..texture.multi import extract_from_fit, extras_from_fit, refine_from_fit
from .compose import as_photo
from .folder import SUMMARY_FILE, TEXTURE_FILES, TEXTURE_FORMAT, TEXTURE_VERSION, image_file, read_fit_folder
from .report import (NOVEL_VIEW_SPP_FACTOR, REPORT_TILE, novel_views, refresh_report, report_image, sigma_colors,
                     uncertainty_tiles, view_camera, view_sampling)

__all__ = ["write_fit_folder", "write_texture_files", "fit_texture", "redo_fit_texture", "shape_std_mm",
           "OUTPUT_RESOLUTION"]

OUTPUT_RESOLUTION = 512
"""Longer side of the output renders (px)."""


@contextmanager
def _timed(on_phase, name: str):
    """Report ``name`` and its wall time to ``on_phase`` once the block has run."""
    t0 = time.perf_counter()
    yield
    if on_phase is not None:
        on_phase(name, time.perf_counter() - t0)


def shape_std_mm(model: MorphableModel, pf) -> np.ndarray:
    """(n,) the fitted shape's posterior standard deviation per vertex along its normal (mm;
    :mod:`mitsuface.fit.uncertainty`: the landmarks of every photo and the prior, and the
    image's estimate where the schedule gated the shape with it)."""
    from ..fit.uncertainty import combined_covariance, shape_covariance, vertex_std_mm

    p0 = pf.result.params[0]
    cov = shape_covariance(model, pf.result.params, [lf.landmark_vertices for lf in pf.landmark_fits])
    gates = [s.shape_gate for s in pf.result.schedule.stages if s.shape_gate is not None]
    if gates:  # a photo without skin fitted no shape and ran no gate (fit.photos.without_geometry)
        cov = combined_covariance(cov, gates[-1])
    return vertex_std_mm(model, p0, cov)


def write_fit_folder(model: MorphableModel, pf, out, *, renderer: str = "pbr", final_integrator: str = "path",
                     spp: int = 32, extra_files: Mapping[str, Callable[[Path], object]] | None = None,
                     on_phase: Callable[[str, float], None] | None = None,
                     std_mm: np.ndarray | None = None) -> dict[str, Path]:
    """Render and write all outputs of a :class:`mitsuface.fit.photos.PhotoFit` as the
    folder ``out`` (see the module docstring).

    Args:
        extra_files: name -> writer(path) of more files written inside the same atomic
            step (the CLI's ``summary.json``), after every other file.
        on_phase: ``on_phase(name, seconds)`` after each phase (texture, renders, novel
            views, report and files).
        std_mm: the shape's posterior standard deviation per vertex (default
            :func:`shape_std_mm`), written as ``shape_std.ply`` and pictured in the report.
    Returns:
        name -> final path of every file written.
    """
    from ..render.shading import shading_for

    out = Path(out)
    with atomic_folder(out) as tmp:
        p0 = pf.result.params[0]
        textured = None
        with _timed(on_phase, "meshes"):
            V, C = model.vertices(p0.coefficients), model.colors(p0.coefficients)
            save_mesh(tmp / "face.ply", V, model.triangles, colors=C)
            save_mesh(tmp / "face.obj", V, model.triangles, colors=C, texcoords=model.texcoords,
                      face_texcoords=model.face_texcoords)  # replaced by the textured one below, if any
        with _timed(on_phase, "shape uncertainty"):
            std = shape_std_mm(model, pf) if std_mm is None else std_mm
            save_mesh(tmp / "shape_std.ply", V, model.triangles, colors=sigma_colors(std),
                      vertex_scalars={"std_mm": std})
            sigma_pictures = uncertainty_tiles(model, p0, std)
        if model.texcoords is not None:  # albedo/confidence/lit textures, textured OBJ and GLB, scene.xml
            with _timed(on_phase, "texture extraction"):
                ex, extras = fit_texture(model, pf, renderer=renderer)
            with _timed(on_phase, "texture files and exports"):
                write_texture_files(model, ex, p0, tmp, renderer=renderer, extras=extras)
            textured = (ex.albedo, extras.colors if extras.colors.shape[0] else None)
        integrator = shading_for(renderer).final_integrator(final_integrator)
        for i, (photo, p) in enumerate(zip(pf.photos, pf.result.params)):
            files = _photo_files(model, photo, p, i, pf.result.history, renderer=renderer, integrator=integrator,
                                 spp=spp, textured=textured, on_phase=on_phase, uncertainty=sigma_pictures)
            with _timed(on_phase, "report and images"):
                for name, writer in files.items():
                    writer(tmp / image_file(name, i))
        for name, writer in (extra_files or {}).items():
            writer(tmp / name)
        names = sorted(e.name for e in tmp.iterdir())
    return {name: out / name for name in names}


def _photo_files(model: MorphableModel, photo, p: RenderParameters, i: int, history, *, renderer: str,
                 integrator: str, spp: int, textured, on_phase=None,
                 uncertainty=None) -> dict[str, Callable[[Path], object]]:
    """Photo ``i``'s files (name for the first photo -> writer): its parameters and
    landmarks, the fit's render over the photo, its residual, the novel views and the report.

    ``textured``: (albedo texture, the extras' colours or None) of the reconstruction, or
    None (a model without a UV layout): the novel views then show the colour model's albedo.
    """
    from ..render.face_renderer import FaceRenderer, RenderSettings

    h, w = photo.image.shape[:2]
    cam = p.camera.at_longer_side(min(OUTPUT_RESOLUTION, max(w, h)))
    pr = p.replace(camera=cam)
    with _timed(on_phase, "fit renders"):
        r = FaceRenderer(model, cam, RenderSettings(renderer=renderer, integrator=integrator, spp=spp,
                                                    pixel_filter="gaussian", segmented=p.coefficients.segmented))
        rgb, alpha = r.render_numpy(pr, spp=spp)
        aov = r.aovs_numpy(pr)
    photo_small = resize_image(photo.image, cam.width_px, cam.height_px)
    box = face_crop(photo.landmarks * cam.width_px / w, cam.width_px, cam.height_px)
    over = alpha[..., None] * rgb + (1 - alpha[..., None]) * photo_small
    resid = np.abs(rgb - photo_small) * alpha[..., None]
    t_views = time.perf_counter()
    if textured is not None:  # the reconstruction: extracted texture, eyes, mouth and teeth, path traced
        recon, views = textured_views(model, p, cam, box, *textured, spp=spp, seed=i)
    else:
        vcam = view_camera(model, p)
        view_spp = spp * NOVEL_VIEW_SPP_FACTOR
        recon, views = None, novel_views(partial(FaceRenderer(model, vcam, RenderSettings(
            renderer=renderer, integrator=integrator, spp=view_spp, pixel_filter="gaussian",
            segmented=p.coefficients.segmented)).render_numpy, spp=view_spp), p, vcam)
    if on_phase is not None:
        on_phase("novel views", time.perf_counter() - t_views)
    return {
        "params.json": lambda path: p.save(path),
        "landmarks.pts": lambda path: write_pts(path, project_landmarks(model, p)),
        "input_landmarks.pts": lambda path: write_pts(path, photo.landmarks),
        "fit.png": lambda path: write_png(path, over),
        "fit.exr": lambda path: write_exr(path, rgb, {"albedo": aov["albedo"], "normals": aov["normals"],
                                                      "depth": aov["depth"], "mask": alpha}),
        "render.png": lambda path: write_png(path, rgb * alpha[..., None]),
        "residual.png": lambda path: write_png(path, np.clip(resid * 4, 0, 1)),
        "novel_views.png": lambda path: write_png(path, np.concatenate(views, axis=1)),
        "report.png": lambda path: write_png(path, report_image(photo_small, rgb, alpha, views, history, box=box,
                                                                recon=recon, uncertainty=uncertainty)),
    }


def textured_views(model: MorphableModel, p: RenderParameters, cam, box, tex: np.ndarray, extra, *, spp: int,
                   seed: int, reference: bool = False):
    """The textured reconstruction (extracted texture, eyes, mouth and teeth), path traced:
    (its picture in the report's tile, the face box's view in ``cam`` at
    :data:`~mitsuface.results.report.REPORT_TILE` px, as (rgb, alpha); the novel views).
    Both show the camera's offsets and contrast (a grey photo gives grey views).

    ``spp`` is the outputs' (:func:`~mitsuface.results.report.view_sampling` says how many
    the pictures get, and whether they are denoised); ``reference``: path traced at ``spp``
    itself, not denoised (the benchmark's reference)."""
    from ..imaging import denoiser_available
    from ..render.relight import render_textured

    vspp, denoised = (spp, False) if reference else view_sampling(spp, denoiser=denoiser_available())
    vcam = view_camera(model, p)

    def render(q, camera):
        return render_textured(model, q, tex, camera=camera, spp=vspp, seed=seed, extra_colors=extra,
                               denoised=denoised)

    def view(q):
        v_rgb, v_alpha = render(q, vcam)
        return as_photo(v_rgb, p), v_alpha

    r_rgb, r_alpha = render(p, cam.window(box[0], box[1], box[2], box[2]).scaled(REPORT_TILE))
    return (as_photo(r_rgb, p), r_alpha), novel_views(view, p, vcam)


def write_texture_files(model: MorphableModel, ex: TextureExtraction, params, folder, *, renderer: str = "pbr",
                        settings: ExtractionSettings = ExtractionSettings(),
                        extras: ExtrasAlbedo | None = None, refined: dict | None = None) -> dict[str, Path]:
    """Write the texture's files (:data:`mitsuface.results.folder.TEXTURE_FILES`) into
    ``folder``; returns name -> path.
    ``refined``: what a refinement did (recorded in ``texture.json``)."""
    from ..render.scene_export import write_fit_scene

    folder = Path(folder)
    out: dict[str, Path] = {}
    out["albedo.exr"] = write_exr(folder / "albedo.exr", ex.albedo)
    out["albedo.png"] = write_png(folder / "albedo.png", ex.albedo)
    # confidence stored as is (PNG value = confidence): pre-decode so write_png's sRGB
    # encoding gives back the linear number
    conf_rgb = np.repeat(np.clip(ex.confidence, 0, 1)[..., None], 3, -1)
    out["confidence.png"] = write_png(folder / "confidence.png", srgb_decode(conf_rgb).astype(np.float32))
    out["lit.png"] = write_png(folder / "lit.png", np.clip(ex.lit, 0, 1))
    c = params.coefficients
    V = model.vertices(c)
    out["face.obj"] = save_mesh(folder / "face.obj", V, model.triangles, texcoords=model.texcoords,
                                face_texcoords=model.face_texcoords, texture=ex.albedo)
    out["face.mtl"], out["face.png"] = folder / "face.mtl", folder / "face.png"
    out["face.glb"] = save_mesh(folder / "face.glb", V, model.triangles, texcoords=model.texcoords,
                                face_texcoords=model.face_texcoords, texture=ex.albedo)
    out.update(write_fit_scene(model, params, folder, texture_file="albedo.exr", renderer=renderer))
    if extras is not None and extras.colors.shape[0]:
        out["extras.exr"] = write_exr(folder / "extras.exr", extras.colors[None],
                                      {"confidence": extras.confidence[None]})
    meta = {"format": TEXTURE_FORMAT, "format_version": TEXTURE_VERSION, "model_id": model.id,
            "resolution": int(ex.albedo.shape[0]),
            "colour_spaces": {"albedo.exr": "linear Rec.709 RGB", "albedo.png": "sRGB", "face.png": "sRGB",
                              "lit.png": "sRGB (the photo as seen, colour transform not undone)",
                              "confidence.png": "confidence in [0, 1] stored as the 8-bit value (no transfer curve)",
                              "extras.exr": "linear Rec.709 RGB, one colour per eye/mouth/teeth vertex"},
            "grey_photo_luminance_only": bool(ex.grey), "renderer": renderer,
            "settings": {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(settings).items()},
            "extraction_seconds": round(float(ex.seconds), 3),
            "confident_fraction": float((ex.confidence[ex.covered] > 0.5).mean())}
    if refined is not None:
        meta["refine"] = refined
    if "extras.exr" in out:
        meta["extras"] = {"vertices": int(extras.colors.shape[0]),
                          "confident_fraction": float((extras.confidence > 0.5).mean()),
                          "seconds": round(float(extras.seconds), 3)}
    (folder / "texture.json").write_text(json.dumps(meta, indent=1))
    out["texture.json"] = folder / "texture.json"
    return out


def fit_texture(model: MorphableModel, pf, *, renderer: str = "pbr",
                settings: ExtractionSettings = ExtractionSettings()) -> tuple[TextureExtraction, ExtrasAlbedo]:
    """The texture and the extras' colours of a :class:`mitsuface.fit.photos.PhotoFit`
    (all its photos, blended)."""
    views = ([ph.image for ph in pf.photos], pf.result.params, [ph.landmarks for ph in pf.photos])
    ex = extract_from_fit(model, *views, renderer=renderer, settings=settings)
    return ex, extras_from_fit(model, *views, renderer=renderer, settings=settings, texture=ex.albedo)


def recorded_settings(fit_dir) -> dict:
    """The extraction settings ``texture.json`` of a fit folder records (its ExtractionSettings
    fields only, tuples restored), or {} without one."""
    try:
        rec = json.loads((Path(fit_dir) / "texture.json").read_text()).get("settings", {})
    except (OSError, ValueError, AttributeError):
        return {}
    fields = {f.name: f for f in dataclasses.fields(ExtractionSettings)}
    return {k: tuple(v) if isinstance(v, list) else v for k, v in rec.items() if k in fields}


def redo_fit_texture(model: MorphableModel, fit_dir, *, overrides: dict | None = None, image: str | None = None,
                     refine: int = 0) -> dict[str, Path]:
    """Extract the texture of an earlier fit again and replace the fit folder's texture files,
    its novel views and its report's pictures of the reconstruction; the folder is replaced as a
    set (:func:`mitsuface.io.atomic.atomic_folder`), so a failure leaves it as it was.

    Args:
        overrides: :class:`~mitsuface.texture.extract.ExtractionSettings` fields to change;
            the others are the ones the folder's ``texture.json`` records (so ``texture
            --symmetric`` then ``texture --refine 8`` keeps the symmetric fill).
        refine: that many steps of differentiable refinement of the texture against the
            photos (:func:`~mitsuface.texture.multi.refine_from_fit`; 0: none).
    Raises:
        InputFileError: not a fit folder, another model's parameters, the photo missing.
    """
    fd = read_fit_folder(fit_dir, model, need_texture=False, need_photo=True, image=image)
    settings = ExtractionSettings(**{**recorded_settings(fit_dir), **(overrides or {})})
    views = (list(fd.photos), list(fd.params), list(fd.landmarks))
    ex = extract_from_fit(model, *views, renderer=fd.renderer, settings=settings)
    refined = None
    if refine > 0:
        tex, errors = refine_from_fit(model, *views, ex.albedo, renderer=fd.renderer, iterations=refine)
        speckle = (speckle_fraction(ex.albedo), speckle_fraction(tex))
        kept = errors[-1] < errors[0] and speckle[1] <= speckle[0] + SPECKLE_TOLERANCE
        refined = {"iterations": int(refine), "image_errors": [round(e, 7) for e in errors],
                   "speckle_fraction": [round(v, 5) for v in speckle], "kept": bool(kept)}
        if kept:  # a refinement that did not lower the error, or that left isolated texels, is not kept
            ex = dataclasses.replace(ex, albedo=tex)
    extras = extras_from_fit(model, *views, renderer=fd.renderer, settings=settings, texture=ex.albedo)
    fit_dir = Path(fit_dir)
    with atomic_folder(fit_dir) as tmp:
        for f in fit_dir.iterdir():
            if f.is_file() and f.name not in TEXTURE_FILES:
                shutil.copy2(f, tmp / f.name)
        written = write_texture_files(model, ex, fd.params[0], tmp, renderer=fd.renderer, settings=settings,
                                      extras=extras, refined=refined)
        written.update(_refresh_pictures(model, fd, tmp, ex.albedo, extras.colors if extras.colors.shape[0] else None))
    return {name: fit_dir / name for name in written}


SPECKLE_TOLERANCE = 0.001
"""A refined texture may have at most this fraction more isolated texels (:func:`speckle_fraction`)
than the extracted one.  On the demo's fit, 8 steps took it from 0.0001 to 0.0043 (dark and
bright texels around the brows and nostrils; the image error fell from 0.00122 to 0.00098),
so that refinement is not kept; summing the update over 5 x 5 texels was tried and left
out (0.0036, and the image error rose above its start after the first step)."""


def speckle_fraction(texture: np.ndarray, *, ratio: float = 1.2) -> float:
    """The fraction of texels whose luminance differs from the median of their 3 x 3
    neighbours by more than the factor ``ratio``: isolated dark or bright texels (salt and
    pepper), which no skin has at one texel's scale (every texel counts: a refinement
    changes the filled ones too)."""
    from scipy.ndimage import median_filter

    lum = np.maximum(np.asarray(texture, np.float64) @ np.asarray(LUMINANCE_WEIGHTS), 1e-4)
    med = median_filter(lum, size=3, mode="nearest")
    return float((np.abs(np.log(lum / med)) > np.log(ratio)).mean())


def _refresh_pictures(model: MorphableModel, fd, folder: Path, tex: np.ndarray, extra) -> dict[str, Path]:
    """The novel views and the report's pictures of the reconstruction, rendered again with a
    new texture (the fit's own pictures and its energy curves stay as they are)."""
    out = {}
    try:
        summary = json.loads((Path(fd.path) / SUMMARY_FILE).read_text())
    except (OSError, ValueError):
        summary = {}
    spp = int(summary.get("output_spp", 32))
    for i, (photo, p) in enumerate(zip(fd.photos, fd.params)):
        report_path = folder / image_file("report.png", i)
        if photo is None or not report_path.is_file():
            continue
        h, w = photo.shape[:2]
        cam = p.camera.at_longer_side(min(OUTPUT_RESOLUTION, max(w, h)))
        lm_file = Path(fd.path) / image_file("input_landmarks.pts", i)
        lm = read_pts(lm_file, expected=68) if lm_file.is_file() else fd.landmarks[i]
        if lm is None:
            continue
        box = face_crop(lm * cam.width_px / w, cam.width_px, cam.height_px)
        recon, views = textured_views(model, p, cam, box, tex, extra, spp=spp, seed=i)
        out[report_path.name] = write_png(report_path, refresh_report(read_image(report_path), recon, views))
        nv = folder / image_file("novel_views.png", i)
        out[nv.name] = write_png(nv, np.concatenate(views, axis=1))
    return out
