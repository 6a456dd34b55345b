"""Rendering an arbitrary textured mesh (a scan) with the face renderer's conventions.

Benchmarks and registration need images of *real* geometry and texture -- a scan in its
own topology -- rendered by Mitsuba's path tracer under the same camera and light
conventions as :class:`~mitsuface.render.face_renderer.FaceRenderer` (camera at the
origin looking down -z, millimetres in, metres inside the scene, light directions
pointing towards the light, directed irradiance plus ambient radiance; see
:mod:`mitsuface.params`).  Not differentiable: these renders are targets.
"""
from __future__ import annotations

import mitsuba as mi
import numpy as np

from ..params import Camera, Illumination, light_direction

__all__ = ["render_textured_mesh"]

MM = 1.0e-3


def _split_uv_corners(triangles: np.ndarray, face_texcoords: np.ndarray):
    """One Mitsuba vertex per distinct (vertex, uv) corner: (vertex ids, uv ids, new triangles)."""
    pairs = np.stack([triangles.reshape(-1), face_texcoords.reshape(-1)], axis=1)
    uniq, inverse = np.unique(pairs, axis=0, return_inverse=True)
    return uniq[:, 0], uniq[:, 1], inverse.reshape(triangles.shape).astype(np.uint32)


def render_textured_mesh(vertices_cam_mm: np.ndarray, triangles: np.ndarray, texcoords: np.ndarray,
                         face_texcoords: np.ndarray, texture: np.ndarray, camera: Camera,
                         illumination: Illumination, *, spp: int = 64, integrator: str = "path",
                         max_depth: int = 4, roughness: float = 0.4, specular: float = 0.5,
                         seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Path-traced render of a textured mesh in the camera frame.

    Args:
        vertices_cam_mm: (n, 3) positions in the camera frame, mm (in front: z < 0).
        triangles: (F, 3) vertex ids, counter-clockwise seen from outside.
        texcoords: (T, 2) UVs, v up (OBJ convention); face_texcoords: (F, 3) ids into them.
        texture: (H, W, 3) linear RGB albedo image, row 0 at the top (v = 1).
        camera: the image's camera; illumination: its lights.
        spp, integrator, max_depth: Mitsuba settings (``path``, ``direct`` or ``prb``).
        roughness, specular: the principled BSDF's specular layer.
    Returns:
        ((H, W, 3) float32 linear RGB, (H, W) float32 coverage).
    """
    V = np.asarray(vertices_cam_mm, np.float64)
    T = np.asarray(triangles, np.int64)
    vid, tid, tri = _split_uv_corners(T, np.asarray(face_texcoords, np.int64))
    uv = np.asarray(texcoords, np.float64)[tid]
    uv = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)  # Mitsuba looks up row 0 at v = 0
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({
        "type": "principled", "roughness": float(roughness), "specular": float(specular),
        "base_color": {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(texture, np.float32)),
                       "raw": True, "filter_type": "bilinear"}})
    mesh = mi.Mesh("scan", len(vid), len(tri), props, has_vertex_normals=True, has_vertex_texcoords=True)
    mp = mi.traverse(mesh)
    mp["vertex_positions"] = mi.Float((V[vid] * MM).astype(np.float32).reshape(-1))
    mp["vertex_texcoords"] = mi.Float(uv.astype(np.float32).reshape(-1))
    mp["faces"] = mi.UInt32(tri.reshape(-1))
    mp.update()
    il = illumination
    cx, cy = camera.principal_point
    scene = mi.load_dict({
        "type": "scene",
        "integrator": ({"type": integrator, "hide_emitters": True} if integrator == "direct"
                       else {"type": integrator, "max_depth": int(max_depth), "hide_emitters": True}),
        "sensor": {
            "type": "perspective", "fov_axis": "x", "fov": camera.x_fov_deg,
            "principal_point_offset_x": (camera.width_px / 2 - cx) / camera.width_px,
            "principal_point_offset_y": (camera.height_px / 2 - cy) / camera.height_px,
            "near_clip": 0.01, "far_clip": 100.0,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=[0, 0, -1], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": camera.width_px, "height": camera.height_px,
                     "pixel_format": "rgba", "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": int(spp)},
        },
        "mesh": mesh,
        "sun": {"type": "directional",
                "direction": [float(-x) for x in light_direction(il.light_azimuth_rad, il.light_elevation_rad)],
                "irradiance": {"type": "rgb", "value": [float(x) for x in il.directed_rgb]}},
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": [float(x) for x in il.ambient_rgb]}},
    })
    img = np.asarray(mi.render(scene, spp=int(spp), seed=int(seed)).numpy(), np.float32)
    if not np.all(np.isfinite(img)):
        raise FloatingPointError("the scan render contains NaN/inf")
    return img[..., :3].copy(), img[..., 3].copy()
