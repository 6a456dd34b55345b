"""The fit folder, the product of ``mitsuface fit``: its files, their formats, reading and checking.

One folder per fit (written as a set by :func:`mitsuface.results.write.write_fit_folder`):

* per photo ``i`` (suffix ``""`` for the first, ``_i`` after, :func:`image_file`):
  ``params.json`` (versioned render parameters with the model id), ``landmarks.pts`` (the
  fitted model's 68 landmarks in the photo's pixels, iBUG convention),
  ``input_landmarks.pts`` (the landmarks the fit was given or detected), ``fit.png`` (the
  render over the photo), ``fit.exr`` (linear, with albedo, normals, depth and mask
  channels), ``render.png``, ``residual.png``, ``novel_views.png``, ``report.png``;
* ``face.ply`` / ``face.obj`` (the fitted mesh, model frame, mm), ``shape_std.ply`` (the
  same mesh with a float vertex property ``std_mm``: the shape's posterior standard
  deviation along the normal, :mod:`mitsuface.fit.uncertainty`, and colours picturing it)
  and ``summary.json`` (:data:`SUMMARY_FORMAT`: stages, energies, times, per-photo landmark
  errors and skin fractions, the photos' paths, absolute; ``shape_from``: ``"image"``, or
  ``"landmarks"`` when a photo showed too little skin; ``shape_std_mm``: median and p90);
* the texture (models with a UV layout, :data:`TEXTURE_FILES`; all on the model's UV
  layout, row 0 at the top = v 1): ``albedo.exr`` (**linear** RGB float, R, G, B only so
  that Mitsuba's ``bitmap`` reads it), ``albedo.png`` (**sRGB** 8 bit), ``confidence.png``
  (the confidence in [0, 1] stored as the 8-bit value, no transfer curve), ``lit.png``
  (the photo as each texel sees it, sRGB), ``face.obj`` + ``face.mtl`` + ``face.png`` (the
  fitted mesh with the albedo texture, sRGB PNG as OBJ viewers expect), ``face.glb`` (the
  same as glTF binary), ``scene.xml`` + ``scene_face.ply`` (a Mitsuba 3 scene of the
  reconstruction, :func:`mitsuface.render.scene_export.write_fit_scene`), ``extras.exr``
  (the eyes', mouth cavity's and teeth's **linear** albedo, one colour per vertex of their
  meshes as a 1 x k image with a ``confidence`` channel) and ``texture.json``
  (:data:`TEXTURE_FORMAT`: model id, resolution, colour spaces, whether a grey photo gave
  only the luminance, the extraction settings and time).

:func:`read_fit_folder` reads it back as a :class:`FitFolder`; :func:`check_fit_folder`
says whether a path is one; :func:`is_complete` whether it holds a whole result.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.errors import InputFileError
from ..io.image import read_exr, read_image
from ..io.landmarks import read_pts
from ..model.morphable import MorphableModel
from ..params import RenderParameters, project_landmarks

__all__ = ["FitFolder", "read_fit_folder", "read_texture", "read_extras", "check_fit_folder", "image_file",
           "required_files", "is_complete", "fit_summary", "resolve_photo", "SUMMARY_FILE", "SUMMARY_FORMAT",
           "SUMMARY_VERSION", "TEXTURE_FORMAT", "TEXTURE_VERSION", "TEXTURE_FILES"]

SUMMARY_FILE = "summary.json"
SUMMARY_FORMAT = "mitsuface-fit-summary"
SUMMARY_VERSION = 1
TEXTURE_FORMAT = "mitsuface-texture"
TEXTURE_VERSION = 1
TEXTURE_FILES = ("albedo.exr", "albedo.png", "confidence.png", "lit.png", "face.obj", "face.mtl", "face.png",
                 "face.glb", "scene.xml", "scene_face.ply", "texture.json", "extras.exr")
"""The texture's files (``mitsuface texture`` replaces these and keeps the rest)."""


def image_file(name: str, i: int) -> str:
    """The name of photo ``i``'s file ``name``: ``params.json`` for the first photo,
    ``params_1.json`` for the second, ..."""
    if i == 0:
        return name
    stem, dot, ext = name.rpartition(".")
    return f"{stem}_{i}.{ext}" if dot else f"{name}_{i}"


def required_files(n_images: int) -> list[str]:
    """The files whose presence makes a fit folder of ``n_images`` photos complete."""
    names = [SUMMARY_FILE, "face.ply"]
    for i in range(n_images):
        names += [image_file(f, i) for f in ("params.json", "report.png", "landmarks.pts")]
    return names


def is_complete(folder, n_images: int, model_id: str) -> bool:
    """Whether ``folder`` holds every required file of a fit of ``n_images`` photos, with
    parameters of model ``model_id``."""
    folder = Path(folder)
    if not all((folder / name).is_file() for name in required_files(n_images)):
        return False
    for i in range(n_images):
        try:
            p = json.loads((folder / image_file("params.json", i)).read_text())
        except (OSError, ValueError):
            return False
        if not isinstance(p, dict) or p.get("model_id") != model_id:
            return False
    return True


def fit_summary(model: MorphableModel, pf, seconds: float) -> dict:
    """``summary.json`` of a :class:`mitsuface.fit.photos.PhotoFit`: stages, energies, time,
    per-photo landmark errors and the photos' absolute paths."""
    per_image = []
    skin = pf.skin or (None,) * len(pf.photos)
    for ph, p, lf, sk in zip(pf.photos, pf.result.params, pf.landmark_fits, skin):
        lm = project_landmarks(model, p)
        per_image.append({
            "image": str(Path(ph.source).resolve()) if ph.source else ph.source, "grey": ph.grey,
            "landmark_error_px_mean": float(np.linalg.norm(lm - ph.landmarks, axis=1).mean()),
            "landmark_only_fit_rms_px": float(lf.rms_px),
            "landmark_check_iod": ph.landmark_check_iod,
            "skin_fraction": None if sk is None else round(float(sk), 3),
        })
    last = pf.result.history[-1] if pf.result.history else None
    stages = [{"name": e.stage.name, "start_energy": e.start_energy, "best_energy": e.best_energy,
               "backtracks": e.backtracks} for e in pf.result.stages]
    return {"format": SUMMARY_FORMAT, "version": SUMMARY_VERSION, "model_id": model.id,
            "schedule": pf.result.schedule.to_dict(), "stages": stages,
            "seconds": round(seconds, 2), "renderer": pf.result.renderer,
            "stage_seconds": {k: round(v, 2) for k, v in pf.result.stage_times_s.items()},
            "frozen_traces": int(getattr(pf.result, "traces", 0)),
            "final_energy": None if last is None else last.energy,
            "final_terms": None if last is None else last.terms, "images": per_image,
            "shape_from": pf.shape_from}


def resolve_photo(folder: Path, source: str | None) -> Path | None:
    """Where a photo named in a summary is: an absolute path as it is; a relative one (a
    summary written before the paths were absolute) relative to the fit folder, else to the
    current folder."""
    if not source:
        return None
    p = Path(source)
    if p.is_absolute():
        return p
    beside = Path(folder) / p
    return beside if beside.is_file() else p


@dataclass(frozen=True, eq=False)
class FitFolder:
    """What a fit folder holds.

    Attributes:
        path: the folder.
        params: fitted parameters per photo (camera at the photo's resolution).
        photos: (H, W, 3) linear photos (None where the photo file is gone).
        landmarks: (68, 2) per photo (the fitted model's, as written), or None.
        texture: (R, R, 3) linear albedo (None when the fit has none).
        renderer: ``pbr`` or ``phong``.
        extra_colors: (k, 3) linear colours of the eyes, mouth and teeth from the photo
            (``extras.exr``; None: the default colours).
    """

    path: Path
    params: tuple[RenderParameters, ...]
    photos: tuple[np.ndarray | None, ...]
    landmarks: tuple[np.ndarray | None, ...]
    texture: np.ndarray | None
    renderer: str
    extra_colors: np.ndarray | None = None


def read_fit_folder(path, model: MorphableModel, *, need_texture: bool = True, need_photo: bool = False,
                    image: str | None = None) -> FitFolder:
    """Read a fit folder.

    Args:
        need_texture: read ``albedo.exr`` (and ``extras.exr`` when there).
        need_photo: the first photo must be found (where ``summary.json`` says, or ``image``).
        image: the first photo's path, instead of the summary's.
    Raises:
        InputFileError: not a folder, no ``params.json``, parameters of another model, a
            corrupt texture, or a missing photo when ``need_photo``.
    """
    d = Path(path)
    if not d.is_dir():
        raise InputFileError(d, "a fit folder written by `mitsuface fit`", "no such folder" if not d.exists() else "a file")
    if not (d / "params.json").is_file():
        raise InputFileError(d, "a fit folder with params.json", f"files {sorted(p.name for p in d.iterdir())[:8]}")
    files = [d / "params.json"] + sorted(d.glob("params_*.json"), key=lambda p: p.stem)
    params = []
    for f in files:
        p = RenderParameters.load(f)
        if p.model_id and p.model_id != model.id:
            raise InputFileError(f, f"parameters of model {model.id}", f"parameters of model {p.model_id}")
        params.append(p)
    summary = {}
    if (d / SUMMARY_FILE).is_file():
        try:
            summary = json.loads((d / SUMMARY_FILE).read_text())
        except (ValueError, UnicodeDecodeError):
            raise InputFileError(d / SUMMARY_FILE, "the fit's summary JSON", "invalid JSON") from None
    renderer = str(summary.get("renderer", "pbr"))
    sources = [resolve_photo(d, im.get("image")) for im in summary.get("images", [])
               if isinstance(im, dict)] if isinstance(summary.get("images"), list) else []
    if image is not None:
        sources = [Path(image)] + sources[1:]
    photos, lms = [], []
    for i, p in enumerate(params):
        src = sources[i] if i < len(sources) else None
        ph = None
        if src is not None and src.is_file():
            ph = read_image(src, allow_grey=True)
            if ph.shape[:2] != (p.camera.height_px, p.camera.width_px):
                raise InputFileError(src, f"the fitted photo ({p.camera.width_px}x{p.camera.height_px})",
                                     f"an image of {ph.shape[1]}x{ph.shape[0]}")
        elif need_photo:
            raise InputFileError(src or d / SUMMARY_FILE, "the fitted photo (named in summary.json, or --image)",
                                 "no such file" if src else "no photo named")
        photos.append(ph)
        lf = d / image_file("landmarks.pts", i)
        lms.append(read_pts(lf, expected=68) if lf.is_file() else None)
    tex = extra = None
    if need_texture:
        tex = read_texture(d / "albedo.exr", model)
        if (d / "extras.exr").is_file():
            extra = read_extras(d / "extras.exr", model)
    return FitFolder(d, tuple(params), tuple(photos), tuple(lms), tex, renderer, extra)


def read_texture(path, model: MorphableModel | None = None) -> np.ndarray:
    """Read a linear albedo texture (``albedo.exr``, or a PNG taken as sRGB).

    Raises:
        InputFileError: missing, unreadable or not an (R, R, 3) image; a ``texture.json``
            beside it naming another model.
    """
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



def check_fit_folder(arg: str, path) -> Path:
    """A folder written by ``mitsuface fit`` (it holds ``params.json``); raises InputFileError
    naming the argument ``arg`` otherwise."""
    p = Path(path)
    what = "a fit result folder (written by mitsuface fit, with params.json)"
    if not p.exists():
        raise InputFileError(p, what, f"no such folder (given as {arg})")
    if not p.is_dir():
        raise InputFileError(p, what, f"a file (given as {arg})")
    if not (p / "params.json").is_file():
        raise InputFileError(p, what, "a folder without params.json")
    return p
