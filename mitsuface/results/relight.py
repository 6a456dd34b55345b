"""``mitsuface relight``: a fit's textured reconstruction relit, re-posed and put back into the photo.

The face is rendered in the photo's square crop around it (:class:`FaceFrame`, up to
:data:`MAX_RENDER_PX` px) and put back into the whole photo at the photo's own size
(:func:`in_photo`), so a composite is the photo relit, not a crop of it.  Outputs go into a
folder replaced as a set (:func:`mitsuface.io.atomic.atomic_folder`), or, when ``--out``
names an image file, into that one image.  The framing helpers serve ``mitsuface edit
FITDIR`` too (:mod:`.edit`).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..imaging import composite, crop_square, face_crop, paste_square, resize_image
from ..io.atomic import atomic_folder
from ..io.image import write_exr, write_png
from ..model.morphable import MorphableModel
from ..params import Camera, Pose, RenderParameters
from .compose import as_photo, ratio_transfer, soft_face_mask
from .folder import FitFolder
from .report import BACKGROUND, view_camera

__all__ = ["parse_pose", "relight_fit", "FaceFrame", "face_frame", "in_photo", "IMAGE_SUFFIXES", "MAX_RENDER_PX",
           "RECONSTRUCTION_SPP"]

MAX_RENDER_PX = 512
"""Longer side of relit/edited renders of the face (the photo's crop around it is resized)."""
RECONSTRUCTION_SPP = 128
"""Default samples per pixel of ``relight`` and ``edit FITDIR``: at 64 the ambient light's
Monte Carlo noise left a visible grain on the textured skin of a 256² view (the demo's fit,
one light), at 128 it is faint and at 256 gone; 4.7 / 6.3 / 9.0 s for one relit pose with its
composite (2 cores).  As the fit's novel views (:data:`mitsuface.results.report.NOVEL_VIEW_SPP_FACTOR`)."""
IMAGE_SUFFIXES = (".png", ".exr")
"""``--out`` names one image (the composite) when it ends in one of these."""
TURNTABLE_YAW_DEG = 75.0
"""The turntable sweeps the yaw over +-this (the model is a mask, open at the back)."""


def parse_pose(spec: str) -> dict[str, float]:
    """``"yaw=30,pitch=-10[,roll=0]"`` (degrees) -> dict."""
    out = {}
    for part in spec.split(","):
        k, eq, v = part.partition("=")
        k = k.strip()
        if not eq or k not in ("yaw", "pitch", "roll"):
            raise ValueError(f"--pose {spec!r}: expected yaw=DEG,pitch=DEG[,roll=DEG]")
        try:
            out[k] = float(v)
        except ValueError:
            raise ValueError(f"--pose {spec!r}: {v!r} is not a number") from None
    return out


def _posed(p: RenderParameters, pose: dict[str, float]) -> RenderParameters:
    ps = p.pose
    return p.replace(pose=Pose(math.radians(pose.get("yaw", math.degrees(ps.azimuth_rad))),
                               math.radians(pose.get("pitch", math.degrees(ps.elevation_rad))),
                               math.radians(pose.get("roll", math.degrees(ps.roll_rad))), ps.translation_mm))


def _centred(p: RenderParameters) -> RenderParameters:
    return p.replace(pose=dataclasses.replace(p.pose, translation_mm=(0.0, 0.0, p.pose.translation_mm[2])))


@dataclass(frozen=True, eq=False)
class FaceFrame:
    """Where the face of a fit sits in its photo, and the camera that renders it there.

    Attributes:
        camera: renders the photo's square crop around the face (:func:`mitsuface.imaging.face_crop`)
            at up to :data:`MAX_RENDER_PX` px; without landmarks, the whole photo at up to that size.
        box: ``(x0, y0, size)`` of that crop in the photo's pixels (None: the whole photo).
        photo: the whole photo, (H, W, 3) linear (None when the fit folder's photo is gone).
        crop: the photo as ``camera`` sees it (None without a photo).
        landmarks: (68, 2) in ``camera``'s pixels, or None.
    """

    camera: Camera
    box: tuple[int, int, int] | None
    photo: np.ndarray | None
    crop: np.ndarray | None
    landmarks: np.ndarray | None


def face_frame(p: RenderParameters, photo: np.ndarray | None, landmarks: np.ndarray | None) -> FaceFrame:
    """The :class:`FaceFrame` of a fit's parameters ``p`` (camera at the photo's size)."""
    cam = p.camera
    if landmarks is None:
        c = cam.at_most(MAX_RENDER_PX, min_px=1)
        return FaceFrame(c, None, photo, None if photo is None else resize_image(photo, c.width_px, c.height_px),
                         None)
    x0, y0, size = face_crop(landmarks, cam.width_px, cam.height_px)
    n = int(min(MAX_RENDER_PX, size))
    k = n / size
    cx, cy = cam.principal_point
    vcam = Camera(n, n, cam.focal_px * k, ((cx - x0) * k, (cy - y0) * k))
    crop = None if photo is None else resize_image(crop_square(photo, x0, y0, size)[0], n, n)
    return FaceFrame(vcam, (x0, y0, size), photo, crop, (np.asarray(landmarks, np.float64) - np.array([x0, y0])) * k)


def in_photo(frame: FaceFrame, blend: Callable[[np.ndarray, Callable], np.ndarray]) -> np.ndarray | None:
    """The whole photo at its own size with the face's crop replaced by ``blend(crop, up)``:
    ``crop`` is the photo's crop at full resolution and ``up(image)`` brings an image of
    ``frame.camera``'s size (a render, a mask) to the crop's resolution (bilinear).  None
    without a photo."""
    if frame.photo is None:
        return None
    if frame.box is None:
        H, W = frame.photo.shape[:2]
        return blend(frame.photo, lambda a: a if a.shape[:2] == (H, W) else resize_image(a, W, H, method="bilinear"))
    x0, y0, size = frame.box
    crop = crop_square(frame.photo, x0, y0, size)[0]
    patch = blend(crop, lambda a: a if a.shape[0] == size else resize_image(a, size, size, method="bilinear"))
    return paste_square(frame.photo, patch, x0, y0)


def _white_lights(lights, p: RenderParameters):
    """Lights given without RGB get the fitted directed light's mean irradiance, white."""
    if not lights:
        return lights
    from ..render.relight import Light

    e = float(np.mean(p.illumination.directed_rgb))
    return [L if L.irradiance_rgb is not None else Light(L.azimuth_deg, L.elevation_deg, (e, e, e)) for L in lights]


def relight_fit(model: MorphableModel, fd: FitFolder, out, *, lights=None, envmap=None, scene=None,
                poses=(), turntable: int = 0, spp: int = RECONSTRUCTION_SPP, seed: int = 0) -> dict[str, Path]:
    """Relit (and re-posed) renders of a fit's textured reconstruction; at the fitted pose
    also the composite into the photo (ratio transfer inside a soft face mask).

    Files (``out`` a folder): ``params.json`` (the fit's parameters), ``relit.png`` /
    ``relit.exr`` (the face at the fitted pose, framed as the photo's square crop around it),
    ``composite.png`` (the photo at its own size, relit: Blanz & Vetter's ratio transfer),
    ``composite_direct.png`` (the render itself pasted in), ``composite_face.png`` (the
    composite's crop around the face, at the render's resolution), ``pose_NNN.png`` per
    ``poses`` and ``turntable.png`` + ``turn_NNN.png`` (centred, framed on the face, yaw
    swept over +-:data:`TURNTABLE_YAW_DEG`), ``scene.png`` / ``scene_turn_NNN.png`` for a
    scene file.  ``out`` an image file (:data:`IMAGE_SUFFIXES`): only the composite (the relit
    render when the photo is gone; the scene render with ``scene``).
    """
    p = fd.params[0]
    lights = _white_lights(lights, p)
    single = Path(out).suffix.lower() in IMAGE_SUFFIXES
    if single and (poses or turntable):
        raise ValueError(f"--out {out}: --pose and --turntable write several images; give a folder")
    images = (_scene_images(model, fd, scene, spp=spp, seed=seed, turntable=0 if single else turntable)
              if scene is not None else
              _relit_images(model, fd, lights, envmap, poses, turntable, spp=spp, seed=seed))
    if single:
        main = next(iter(images.values())) if scene is not None else \
            images.get("composite.png", images["relit.png"])
        (write_exr if Path(out).suffix.lower() == ".exr" else write_png)(out, main)  # each written atomically
        return {Path(out).name: Path(out)}
    with atomic_folder(out) as tmp:
        p.save(tmp / "params.json")  # the parameters relit (also marks the folder as a mitsuface result)
        for name, img in images.items():
            if name == "relit.exr":
                write_exr(tmp / name, *img)
            else:
                write_png(tmp / name, img)
        written = sorted(f.name for f in tmp.iterdir())
    return {n: Path(out) / n for n in written}


def _scene_images(model, fd: FitFolder, scene, *, spp: int, seed: int, turntable: int) -> dict[str, np.ndarray]:
    from ..render.relight import render_textured_in_scene

    p = fd.params[0]
    imgs = render_textured_in_scene(model, p.coefficients, fd.texture, scene, material=p.material, spp=spp,
                                    turntable=turntable, seed=seed, extra_colors=fd.extra_colors)
    return {("scene.png" if len(imgs) == 1 else f"scene_turn_{i:03d}.png"): im for i, im in enumerate(imgs)}


def _relit_images(model, fd: FitFolder, lights, envmap, poses, turntable: int, *, spp: int, seed: int) -> dict:
    """name -> image of every relit output (``relit.exr`` -> (rgb, channels))."""
    from ..render.relight import render_textured

    p, tex = fd.params[0], fd.texture
    frame = face_frame(p, fd.photos[0], fd.landmarks[0])
    kw = {"extra_colors": fd.extra_colors, **({"envmap": envmap} if envmap else {})}
    rgb, alpha = render_textured(model, p, tex, lights=lights, camera=frame.camera, spp=spp, seed=seed, **kw)
    out = {"relit.exr": (rgb, {"alpha": alpha}), "relit.png": rgb * alpha[..., None]}
    if frame.photo is not None:
        fitted, _ = render_textured(model, p, tex, camera=frame.camera, spp=spp, seed=seed,  # the same samples:
                                    extra_colors=fd.extra_colors)                         # their noise cancels
        mask = soft_face_mask(alpha, frame.landmarks)
        out["composite.png"] = in_photo(frame, lambda ph, up: ratio_transfer(ph, up(rgb), up(fitted), up(mask), p))
        out["composite_direct.png"] = in_photo(frame, lambda ph, up: composite(ph, up(as_photo(rgb, p)), up(mask)))
        out["composite_face.png"] = ratio_transfer(frame.crop, rgb, fitted, mask, p)
    vcam = view_camera(model, p)

    def view(q, s):
        r, a = render_textured(model, _centred(q), tex, lights=lights, camera=vcam, spp=spp, seed=s, **kw)
        return r * a[..., None] + BACKGROUND * (1 - a[..., None])

    for i, pose in enumerate(poses):
        out[f"pose_{i:03d}.png"] = view(_posed(p, pose), seed + 10 + i)
    if turntable > 0:
        views = []
        for i in range(turntable):
            yaw = -TURNTABLE_YAW_DEG + 2 * TURNTABLE_YAW_DEG * i / max(turntable - 1, 1) if turntable > 1 else 0.0
            views.append(view(_posed(p, {"yaw": yaw, "pitch": 0.0, "roll": 0.0}), seed + 100 + i))
            out[f"turn_{i:03d}.png"] = views[-1]
        out["turntable.png"] = contact_sheet(views)
    return out


def contact_sheet(views: list[np.ndarray], columns: int = 6, background: float = BACKGROUND) -> np.ndarray:
    """Equal-sized images in rows of ``columns`` over ``background``."""
    cols = min(len(views), columns)
    rows = (len(views) + cols - 1) // cols
    h, w = views[0].shape[:2]
    sheet = np.full((rows * h, cols * w, 3), background, np.float32)
    for i, v in enumerate(views):
        sheet[(i // cols) * h:(i // cols + 1) * h, (i % cols) * w:(i % cols + 1) * w] = v
    return sheet
