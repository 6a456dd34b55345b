"""Rendering an arbitrary textured mesh (a scan) with the face renderer's conventions.

Benchmarks and registration need images of *real* geometry and texture -- a scan in its
own topology -- rendered by Mitsuba's path tracer under the same camera and light
conventions as :class:`~mitsuface.render.face_renderer.FaceRenderer` (camera at the
origin looking down -z, millimetres in, metres inside the scene, light directions
pointing towards the light, directed irradiance plus ambient radiance; see
:mod:`mitsuface.params`).  The scene is assembled from :mod:`.scene_parts`.  Not
differentiable: these renders are targets.
"""
from __future__ import annotations

from collections.abc import Sequence

import mitsuba as mi
import numpy as np

from ..model.uv import split_uv_seams
from ..params import Camera, Illumination, Material
from .scene_parts import MM, SCAN_MATERIAL, bitmap, lights, mesh, principled, sensor
from .scene_parts import integrator as integrator_dict

__all__ = ["render_textured_mesh"]


def render_textured_mesh(vertices_cam_mm: np.ndarray, triangles: np.ndarray, texcoords: np.ndarray,
                         face_texcoords: np.ndarray, texture: np.ndarray, camera: Camera,
                         illumination: Illumination, *, spp: int = 64, integrator: str = "path",
                         max_depth: int = 4, material: Material = SCAN_MATERIAL, seed: int = 0,
                         pixel_filter: str = "box", gains=(1.0, 1.0, 1.0), directed: Sequence | None = None,
                         envmap: str | None = None, envmap_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Path-traced render of a textured mesh in the camera frame.

    Args:
        vertices_cam_mm: (n, 3) positions in the camera frame, mm (in front: z < 0).
        triangles: (F, 3) vertex ids, counter-clockwise seen from outside.
        texcoords: (T, 2) UVs, v up (OBJ convention); face_texcoords: (F, 3) ids into them.
        texture: (H, W, 3) linear RGB albedo image, row 0 at the top (v = 1).
        camera: the image's camera; illumination: its lights.
        spp, integrator, max_depth: Mitsuba settings (``path``, ``direct`` or ``prb``).
        material: the principled BSDF's specular layer (roughness, specular level;
            default :data:`~.scene_parts.SCAN_MATERIAL`).
        pixel_filter: the film's filter (``box`` or ``gaussian``).
        gains: RGB factors of every light (a colour transform's gains).
        directed: (direction towards the light (3,), irradiance RGB) pairs replacing the
            illumination's directed light (camera frame).
        envmap, envmap_scale: a lat-long EXR replacing the ambient light.
    Returns:
        ((H, W, 3) float32 linear RGB, (H, W) float32 coverage).
    """
    V = np.asarray(vertices_cam_mm, np.float64)
    vid, tid, tri = split_uv_seams(np.asarray(triangles, np.int64), np.asarray(face_texcoords, np.int64))
    uv = np.asarray(texcoords, np.float64)[tid]
    uv = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)  # Mitsuba looks up row 0 at v = 0
    scan = mesh("scan", V[vid] * MM, tri, bsdf=principled(bitmap(texture), material), uv=uv)
    scene = mi.load_dict({
        "type": "scene", "integrator": integrator_dict(integrator, max_depth),
        "sensor": sensor(camera, spp, pixel_filter=pixel_filter), "mesh": scan,
        **lights(illumination, gains, directed=directed, envmap_file=envmap, envmap_scale=envmap_scale)})
    img = np.asarray(mi.render(scene, spp=int(spp), seed=int(seed)).numpy(), np.float32)
    if not np.all(np.isfinite(img)):
        raise FloatingPointError("the scan render contains NaN/inf")
    return img[..., :3].copy(), img[..., 3].copy()
