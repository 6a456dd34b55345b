"""The textured outputs of a fit, written into a folder (the fit writer's temporary one).

Files (all on the model's UV layout, row 0 at the top = v 1):

* ``albedo.exr``  -- the extracted albedo, **linear** RGB float (R, G, B only, so that
  Mitsuba's ``bitmap`` reads it);
* ``albedo.png``  -- the same, **sRGB**-encoded 8 bit (for viewers);
* ``confidence.png`` -- the confidence in [0, 1] as grey (stored as is, no transfer curve);
* ``lit.png``     -- the raw lit texture: the photo as each texel sees it (sRGB);
* ``face.obj`` + ``face.mtl`` + ``face.png`` -- the fitted mesh (mm, model frame) with
  the albedo texture (sRGB PNG, as OBJ viewers expect);
* ``face.glb``    -- the same as glTF binary (base-colour texture, sRGB as glTF defines);
* ``scene.xml`` + ``scene_face.ply`` -- a Mitsuba 3 scene of the reconstruction (see
  :func:`mitsuface.render.scene_export.write_fit_scene`);
* ``extras.exr`` -- the albedo of the eyeballs, mouth cavity and teeth from the photo
  (:mod:`.extras`): one **linear** RGB colour per extra vertex as a 1 x k image, with a
  ``confidence`` channel (models with iBUG-68 landmarks only);
* ``texture.json`` -- format version, model id, resolution, colour spaces, whether the
  photo was grey (luminance only, model chroma kept), the extraction settings and time.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from ..model.morphable import MorphableModel
from .extract import ExtractionSettings, TextureExtraction, blend_extractions, extract_texture
from .extras import ExtrasAlbedo, blend_extras, extract_extras

__all__ = ["TEXTURE_FORMAT", "TEXTURE_VERSION", "extract_from_fit", "write_texture_files", "fit_texture",
           "read_texture", "read_extras", "extras_from_fit", "refine_from_fit"]

TEXTURE_FORMAT = "mitsuface-texture"
TEXTURE_VERSION = 1


def extract_from_fit(model: MorphableModel, images, params, landmarks, *, renderer: str = "pbr",
                     settings: ExtractionSettings = ExtractionSettings()) -> TextureExtraction:
    """Extract from each (photo, fitted parameters, landmarks) and blend by confidence."""
    items = [extract_texture(model, img, p, landmarks=lm, renderer=renderer, settings=settings, seed=i)
             for i, (img, p, lm) in enumerate(zip(images, params, landmarks))]
    return blend_extractions(items, model, settings)


REFINE_MAX_PX = 256
"""Longer side of the renders the refinement compares with the photos (photos are resized)."""


def refine_from_fit(model: MorphableModel, images, params, landmarks, texture: np.ndarray, *,
                    renderer: str = "pbr", iterations: int = 8, seed: int = 0) -> tuple[np.ndarray, list[float]]:
    """Refine ``texture`` by differentiable rendering against the photos
    (:func:`mitsuface.render.texture_refine.refine_texture`) inside each photo's landmark
    face region, the photos at up to REFINE_MAX_PX."""
    from ..fit.optimize import resize_image
    from ..fit.pipeline import face_region_mask
    from ..render.texture_refine import RefineSettings, refine_texture

    imgs, ps, masks = [], [], []
    for img, p, lm in zip(images, params, landmarks):
        H, W = img.shape[:2]
        sc = min(1.0, REFINE_MAX_PX / max(H, W))
        w, h = max(8, int(round(W * sc))), max(8, int(round(H * sc)))
        cam = p.camera.scaled(w, h)
        imgs.append(resize_image(np.asarray(img, np.float32), w, h))
        ps.append(p.replace(camera=cam))
        if lm is None:
            from ..fit.outputs import fitted_landmarks_px

            lm = fitted_landmarks_px(model, p)
        masks.append((face_region_mask(np.asarray(lm) * (w / W), w, h) > 0.5).astype(np.float32))
    return refine_texture(model, imgs, ps, masks, texture, renderer=renderer,
                          settings=RefineSettings(iterations=int(iterations)), seed=seed)


def extras_from_fit(model: MorphableModel, images, params, landmarks, *, renderer: str = "pbr",
                    settings: ExtractionSettings = ExtractionSettings(),
                    texture: np.ndarray | None = None) -> ExtrasAlbedo:
    """The eyes', mouth's and teeth's colours from each photo (corrected against a render
    with the face's ``texture`` when given), blended by confidence."""
    return blend_extras([extract_extras(model, img, p, landmarks=lm, renderer=renderer, settings=settings,
                                        texture=texture, seed=i)
                         for i, (img, p, lm) in enumerate(zip(images, params, landmarks))])


def write_texture_files(model: MorphableModel, ex: TextureExtraction, params, folder, *, renderer: str = "pbr",
                        settings: ExtractionSettings = ExtractionSettings(),
                        extras: ExtrasAlbedo | None = None, refined: dict | None = None) -> dict[str, Path]:
    """Write the files of the module docstring into ``folder``; returns name -> path.
    ``refined``: what a refinement did (recorded in ``texture.json``)."""
    from ..io.image import write_exr, write_png
    from ..io.mesh import save_mesh
    from ..render.scene_export import write_fit_scene

    folder = Path(folder)
    out: dict[str, Path] = {}
    out["albedo.exr"] = write_exr(folder / "albedo.exr", ex.albedo)
    out["albedo.png"] = write_png(folder / "albedo.png", ex.albedo)
    from ..io.image import srgb_decode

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


def read_texture(path, model: MorphableModel | None = None) -> np.ndarray:
    """Read a linear albedo texture (``albedo.exr``, or a PNG taken as sRGB).

    Raises:
        InputFileError: missing, unreadable or not an (R, R, 3) image; a ``texture.json``
            beside it naming another model.
    """
    from ..io.errors import InputFileError
    from ..io.image import read_exr, read_image

    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "an albedo texture (EXR or PNG)", "no such file")
    meta = path.parent / "texture.json"
    if model is not None and meta.is_file():
        try:
            mid = json.loads(meta.read_text()).get("model_id")
        except (ValueError, UnicodeDecodeError):
            raise InputFileError(meta, "texture metadata JSON", "invalid JSON") from None
        if mid and mid != model.id:
            raise InputFileError(path, f"a texture of model {model.id}", f"a texture of model {mid}")
    try:
        if path.suffix.lower() == ".exr":
            ch = read_exr(path)
            tex = ch.get("rgb")
            if tex is None:
                raise ValueError(f"channels {sorted(ch)}")
        else:
            tex = read_image(path)
    except InputFileError:
        raise
    except Exception as e:  # OpenEXR / PIL raise various errors for corrupt files
        raise InputFileError(path, "a readable EXR/PNG texture", str(e)[:200]) from None
    tex = np.asarray(tex, np.float32)
    if tex.ndim != 3 or tex.shape[2] != 3 or tex.shape[0] != tex.shape[1] or not np.all(np.isfinite(tex)):
        raise InputFileError(path, "a square RGB texture with finite values", f"shape {tex.shape}")
    return tex


def read_extras(path, model: MorphableModel) -> np.ndarray:
    """Read ``extras.exr``: (k, 3) linear colours of the model's extras' vertices
    (:func:`mitsuface.render.scene_file.head_extras`; the fit folder's ``texture.json``,
    checked with the texture, names the model).

    Raises:
        InputFileError: unreadable, or not a 1 x k RGB image of finite values in [0, 1].
    """
    from ..io.errors import InputFileError
    from ..io.image import read_exr
    from ..render.scene_file import head_extras

    n_vertices = head_extras(model, model.shape.mean.reshape(-1, 3))[0].shape[0]
    path = Path(path)
    try:
        rgb = read_exr(path).get("rgb")
    except InputFileError:
        raise
    except Exception as e:  # OpenEXR raises various errors for corrupt files
        raise InputFileError(path, "the extras' colours (EXR)", str(e)[:200]) from None
    want = f"a 1 x {n_vertices} RGB image (this model's eyes, mouth and teeth)"
    if rgb is None or rgb.ndim != 3 or rgb.shape[0] != 1 or rgb.shape[2] != 3:
        raise InputFileError(path, want, "no RGB channels" if rgb is None else f"shape {rgb.shape}")
    if rgb.shape[1] != n_vertices:
        raise InputFileError(path, want, f"{rgb.shape[1]} colours")
    if not np.all(np.isfinite(rgb)):
        raise InputFileError(path, want + " with finite values", "NaN or infinite values")
    if rgb.min() < 0 or rgb.max() > 1:
        raise InputFileError(path, want + " with values in [0, 1]", f"values from {rgb.min():.3g} to {rgb.max():.3g}")
    return np.asarray(rgb[0], np.float32)


def fit_texture(model: MorphableModel, pf, *, renderer: str = "pbr",
                settings: ExtractionSettings = ExtractionSettings()) -> tuple[TextureExtraction, ExtrasAlbedo]:
    """The texture and the extras' colours of a :class:`mitsuface.fit.pipeline.PhotoFit`
    (all its photos, blended)."""
    views = ([ph.image for ph in pf.photos], pf.result.params, [ph.landmarks for ph in pf.photos])
    ex = extract_from_fit(model, *views, renderer=renderer, settings=settings)
    return ex, extras_from_fit(model, *views, renderer=renderer, settings=settings, texture=ex.albedo)


TEXTURE_FILES = ("albedo.exr", "albedo.png", "confidence.png", "lit.png", "face.obj", "face.mtl", "face.png",
                 "face.glb", "scene.xml", "scene_face.ply", "texture.json", "extras.exr")


def redo_fit_texture(model: MorphableModel, fit_dir, *, settings: ExtractionSettings = ExtractionSettings(),
                     image: str | None = None, refine: int = 0) -> dict[str, Path]:
    """Extract the texture of an earlier fit again (other settings) and replace the fit
    folder's texture files; the folder is replaced as a set (:func:`mitsuface.io.atomic.atomic_folder`),
    so a failure leaves it as it was.  ``refine``: that many steps of differentiable
    refinement of the texture against the photos (:func:`refine_from_fit`; 0: none).

    Raises:
        InputFileError: not a fit folder, another model's parameters, the photo missing.
    """
    import shutil

    from ..io.atomic import atomic_folder
    from .reconstruction import load_fit_dir

    fd = load_fit_dir(fit_dir, model, need_texture=False, need_photo=True, image=image)
    lms = list(fd.landmarks)
    views = (list(fd.photos), list(fd.params), lms)
    ex = extract_from_fit(model, *views, renderer=fd.renderer, settings=settings)
    refined = None
    if refine > 0:
        tex, errors = refine_from_fit(model, *views, ex.albedo, renderer=fd.renderer, iterations=refine)
        kept = errors[-1] < errors[0]  # a refinement that did not lower the error is not kept
        refined = {"iterations": int(refine), "image_errors": [round(e, 7) for e in errors], "kept": bool(kept)}
        if kept:
            ex = dataclasses.replace(ex, albedo=tex)
    extras = extras_from_fit(model, *views, renderer=fd.renderer, settings=settings, texture=ex.albedo)
    fit_dir = Path(fit_dir)
    with atomic_folder(fit_dir) as tmp:
        for f in fit_dir.iterdir():
            if f.is_file() and f.name not in TEXTURE_FILES:
                shutil.copy2(f, tmp / f.name)
        written = write_texture_files(model, ex, fd.params[0], tmp, renderer=fd.renderer, settings=settings,
                                      extras=extras, refined=refined)
    return {name: fit_dir / name for name in written}
