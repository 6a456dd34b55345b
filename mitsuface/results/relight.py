"""``mitsuface relight``: a fit's textured reconstruction relit, re-posed and put back into the photo.

Outputs go into a folder replaced as a set (:func:`mitsuface.io.atomic.atomic_folder`).
The framing helpers here serve ``mitsuface edit FITDIR`` too (:mod:`.edit`).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from ..imaging import composite, crop_square, face_crop, resize_image
from ..io.atomic import atomic_folder
from ..io.image import write_exr, write_png
from ..model.morphable import MorphableModel
from ..params import Camera, Pose
from .compose import as_photo, ratio_transfer, soft_face_mask
from .folder import FitFolder

__all__ = ["parse_pose", "relight_fit", "MAX_RENDER_PX", "RECONSTRUCTION_SPP"]

MAX_RENDER_PX = 512
"""Longer side of relit/edited renders at the photo's framing (the photo is resized)."""
RECONSTRUCTION_SPP = 128
"""Default samples per pixel of ``relight`` and ``edit FITDIR``: at 64 the ambient light's
Monte Carlo noise left a visible grain on the textured skin of a 256² view (the demo's fit,
one light), at 128 it is faint and at 256 gone; 4.7 / 6.3 / 9.0 s for one relit pose with its
composite (2 cores).  As the fit's novel views (:data:`mitsuface.results.report.NOVEL_VIEW_SPP_FACTOR`)."""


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


def _posed(p, pose: dict[str, float]):
    ps = p.pose
    return p.replace(pose=Pose(math.radians(pose.get("yaw", math.degrees(ps.azimuth_rad))),
                               math.radians(pose.get("pitch", math.degrees(ps.elevation_rad))),
                               math.radians(pose.get("roll", math.degrees(ps.roll_rad))), ps.translation_mm))


def _framing(p):
    cam = p.camera
    s = min(1.0, MAX_RENDER_PX / max(cam.width_px, cam.height_px))
    return cam.scaled(max(1, int(round(cam.width_px * s))), max(1, int(round(cam.height_px * s)))), s


def _face_view(p, photo, lm):
    """The photo's square crop around the face (``face_crop``) at up to MAX_RENDER_PX:
    (camera of the crop, photo crop or None, landmarks in the crop or None)."""
    cam = p.camera
    if lm is None:
        c, s = _framing(p)
        return c, (None if photo is None else resize_image(photo, c.width_px, c.height_px)), None
    x0, y0, size = face_crop(lm, cam.width_px, cam.height_px)
    n = int(min(MAX_RENDER_PX, size))
    k = n / size
    cx, cy = cam.principal_point
    vcam = Camera(n, n, cam.focal_px * k, ((cx - x0) * k, (cy - y0) * k))
    crop = None if photo is None else resize_image(crop_square(photo, x0, y0, size)[0], n, n)
    return vcam, crop, (np.asarray(lm, np.float64) - np.array([x0, y0])) * k


def _photo_small(photo, cam):
    return resize_image(photo, cam.width_px, cam.height_px)


def _view_camera(model, p, size: int = 256):
    """A centred camera framing the face (its height ~85 % of the image) at the fitted distance."""
    extent = float(np.ptp(model.vertices(p.coefficients)[:, 1]))
    f = 0.85 * size * abs(p.pose.translation_mm[2]) / max(extent, 1.0)
    return Camera(size, size, f)


def _centred(p):
    return p.replace(pose=dataclasses.replace(p.pose, translation_mm=(0.0, 0.0, p.pose.translation_mm[2])))


def relight_fit(model: MorphableModel, fd: FitFolder, out, *, lights=None, envmap=None, scene=None,
                poses=(), turntable: int = 0, spp: int = RECONSTRUCTION_SPP, seed: int = 0) -> dict[str, Path]:
    """Relit (and re-posed) renders of a fit's textured reconstruction; at the fitted pose
    also the composite into the photo (ratio transfer inside a soft face mask).

    Files: ``params.json`` (the fit's parameters), ``relit.png``/``relit.exr`` (fitted pose, framed as the photo's square crop
    around the face, up to MAX_RENDER_PX), ``composite.png`` (when
    the photo is there; ``composite_direct.png``: the render itself pasted in),
    ``pose_NNN.png`` per ``--pose`` and ``turntable.png`` + ``turn_NNN.png`` (centred,
    framed on the face, yaw swept over -75..+75 degrees: the model is a mask, open at the
    back), ``scene.png`` / ``scene_turn_NNN.png`` for a scene file.  Lights given without
    RGB get the fitted directed light's mean irradiance, white.
    """
    from ..render.relight import render_textured, render_textured_in_scene

    p = fd.params[0]
    cam, photo, lm = _face_view(p, fd.photos[0], fd.landmarks[0])
    tex = fd.texture
    kw = {"extra_colors": fd.extra_colors, **({"envmap": envmap} if envmap else {})}
    if lights:
        from ..render.relight import Light

        e = float(np.mean(p.illumination.directed_rgb))
        lights = [L if L.irradiance_rgb is not None else Light(L.azimuth_deg, L.elevation_deg, (e, e, e))
                  for L in lights]
    vcam = _view_camera(model, p)
    written = []
    with atomic_folder(out) as tmp:
        p.save(tmp / "params.json")  # the parameters relit (also marks the folder as a mitsuface result)
        if scene is not None:
            imgs = render_textured_in_scene(model, p.coefficients, tex, scene, material=p.material, spp=spp,
                                            turntable=turntable, seed=seed, extra_colors=fd.extra_colors)
            for i, im in enumerate(imgs):
                write_png(tmp / ("scene.png" if len(imgs) == 1 else f"scene_turn_{i:03d}.png"), im)
        else:
            rgb, alpha = render_textured(model, p, tex, lights=lights, camera=cam, spp=spp, seed=seed, **kw)
            write_exr(tmp / "relit.exr", rgb, {"alpha": alpha})
            write_png(tmp / "relit.png", rgb * alpha[..., None])
            if photo is not None:
                fitted, _ = render_textured(model, p, tex, camera=cam, spp=spp, seed=seed,  # the same samples:
                                            extra_colors=fd.extra_colors)              # their noise cancels
                mask = soft_face_mask(alpha, lm)
                write_png(tmp / "composite.png", ratio_transfer(photo, rgb, fitted, mask, p))
                write_png(tmp / "composite_direct.png", composite(photo, as_photo(rgb, p), mask))
            for i, pose in enumerate(poses):
                r, a = render_textured(model, _centred(_posed(p, pose)), tex, lights=lights, camera=vcam, spp=spp,
                                       seed=seed + 10 + i, **kw)
                write_png(tmp / f"pose_{i:03d}.png", r * a[..., None] + 0.18 * (1 - a[..., None]))
            if turntable > 0:
                views = []
                for i in range(turntable):
                    yaw = -75.0 + 150.0 * i / max(turntable - 1, 1) if turntable > 1 else 0.0
                    r, a = render_textured(model, _centred(_posed(p, {"yaw": yaw, "pitch": 0.0, "roll": 0.0})), tex,
                                           lights=lights, camera=vcam, spp=spp, seed=seed + 100 + i, **kw)
                    v = r * a[..., None] + 0.18 * (1 - a[..., None])
                    write_png(tmp / f"turn_{i:03d}.png", v)
                    views.append(v)
                cols = min(len(views), 6)
                rows = (len(views) + cols - 1) // cols
                h, w = views[0].shape[:2]
                sheet = np.full((rows * h, cols * w, 3), 0.18, np.float32)
                for i, v in enumerate(views):
                    sheet[(i // cols) * h:(i // cols + 1) * h, (i % cols) * w:(i % cols + 1) * w] = v
                write_png(tmp / "turntable.png", sheet)
        written = sorted(f.name for f in tmp.iterdir())
    return {n: Path(out) / n for n in written}


