"""Relighting, re-posing and editing a textured reconstruction, path traced with Mitsuba.

The face is the fitted mesh split along its UV seams (the unsplit surface's normals) with
the extracted albedo texture on a principled BSDF (the fitted roughness and specular
level), plus eyeballs and a dark mouth cavity placed from the fitted shape and expression
(:mod:`.scene_file`).  Their colours live in a small palette strip that
:func:`textured_head` paints into the texture's unused bottom rows (the default model's
layout leaves v < 0.06 empty), so one textured mesh carries all of it.

Lighting: directed lights (azimuth/elevation in degrees, camera frame as in
:mod:`mitsuface.params`, optional RGB irradiance), an environment map (lat-long EXR), or
a scene file with the ``$face`` hook (:mod:`.scene_file`: the hook shape is replaced by
the textured face, placed by the hook's ``to_world``).  The fitted ambient light is kept
unless an environment map or a scene replaces it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from ..model.morphable import MorphableModel
from ..params import Camera, RenderParameters, light_direction

__all__ = ["Light", "textured_head", "render_textured", "render_textured_in_scene", "PALETTE_ROWS"]

MM = 1.0e-3
PALETTE_ROWS = 0.04
"""Fraction of the texture's height (at the bottom) used for the eye/mouth palette."""


@dataclass(frozen=True)
class Light:
    """A directed light: direction towards it (degrees, camera frame) and RGB irradiance."""

    azimuth_deg: float
    elevation_deg: float
    irradiance_rgb: tuple[float, float, float] | None = (2.0, 2.0, 2.0)

    @staticmethod
    def parse(spec: str, default_rgb=None) -> "Light":
        """``"AZ,EL"`` or ``"AZ,EL,R,G,B"`` (degrees; irradiance; without RGB: ``default_rgb``,
        None = let the caller choose, e.g. the fitted light's intensity)."""
        try:
            v = [float(x) for x in spec.split(",")]
        except ValueError:
            raise ValueError(f"--light {spec!r}: expected AZ,EL[,R,G,B] numbers") from None
        if len(v) not in (2, 5) or not all(math.isfinite(x) for x in v):
            raise ValueError(f"--light {spec!r}: expected AZ,EL or AZ,EL,R,G,B")
        rgb = tuple(v[2:5]) if len(v) == 5 else (None if default_rgb is None else tuple(default_rgb))
        return Light(v[0], v[1], rgb)


@dataclass(frozen=True, eq=False)
class TexturedHead:
    """Vertices (mm, model frame), triangles, Mitsuba UVs (v down), normals, texture."""

    vertices_mm: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray
    normals: np.ndarray
    texture: np.ndarray
    n_face: int = field(default=0)


def _palette(texture: np.ndarray, colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Paint ``colours`` (k, 3) as blocks in the bottom strip; returns (texture, (k, 2) Mitsuba UVs
    of the block centres)."""
    tex = np.array(texture, np.float32, copy=True)
    R = tex.shape[0]
    rows = max(2, int(PALETTE_ROWS * R))
    k = colours.shape[0]
    width = max(1, R // max(k, 1))
    uv = np.zeros((k, 2), np.float32)
    for i, c in enumerate(colours):
        tex[R - rows:, i * width:(i + 1) * width] = c
        uv[i] = ((i + 0.5) * width / R, 1.0 - 0.5 * rows / R)  # Mitsuba v down: row = v * R
    return tex, uv


def textured_head(model: MorphableModel, coefficients, texture: np.ndarray, *, extras: bool = True) -> TexturedHead:
    """The textured face mesh (model frame) with eyeballs and mouth cavity (``extras``)."""
    from ..texture.layout import UVLayout
    from .scene_file import add_eyeballs, add_mouth_interior
    from .texture_queries import vertex_normals

    lay = UVLayout.from_model(model)
    V = np.asarray(model.vertices(coefficients), np.float64)
    N = vertex_normals(V, model.triangles)
    Vf, Nf = V[lay.uv_vertex], N[lay.uv_vertex]
    uv = np.stack([lay.uv[:, 0], 1.0 - lay.uv[:, 1]], 1).astype(np.float32)
    T = lay.triangles
    tex = np.asarray(texture, np.float32)
    if not extras or not model.has_ibug68:
        return TexturedHead(Vf, T, uv, Nf, tex, Vf.shape[0])
    n = model.n_vertices
    Ve, Te, Ce = add_eyeballs(model, V, np.zeros((0, 3), np.int64), np.zeros((n, 3)))
    Ve, Te, Ce = add_mouth_interior(model, Ve, Te, Ce)
    Vx, Cx, Tx = Ve[n:], Ce[n:], Te - n
    # quantise the extra colours to a small palette
    q = np.round(np.clip(Cx, 0, 1) * 63).astype(np.int64)
    keys, inv = np.unique(q[:, 0] * 4096 + q[:, 1] * 64 + q[:, 2], return_inverse=True)
    pal = np.stack([keys // 4096, (keys // 64) % 64, keys % 64], 1) / 63.0
    if pal.shape[0] > 256:
        raise ValueError("too many extra colours for the palette")
    tex, puv = _palette(tex, pal.astype(np.float32))
    Nx = vertex_normals(Vx, Tx)
    return TexturedHead(np.concatenate([Vf, Vx]), np.concatenate([T, Tx + Vf.shape[0]]),
                        np.concatenate([uv, puv[inv.reshape(-1)]]), np.concatenate([Nf, Nx]), tex, Vf.shape[0])


def _mesh(head: TexturedHead, world_m: np.ndarray, normals: np.ndarray, bsdf: mi.BSDF) -> mi.Mesh:
    props = mi.Properties()
    props["bsdf"] = bsdf
    mesh = mi.Mesh("face", world_m.shape[0], head.triangles.shape[0], props, has_vertex_normals=True,
                   has_vertex_texcoords=True)
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(world_m.astype(np.float32).reshape(-1))
    p["faces"] = mi.UInt32(head.triangles.astype(np.uint32).reshape(-1))
    p["vertex_texcoords"] = mi.Float(head.uv.astype(np.float32).reshape(-1))
    p["vertex_normals"] = mi.Float(normals.astype(np.float32).reshape(-1))
    p.update()
    return mesh


def _bsdf(texture: np.ndarray, material) -> mi.BSDF:
    return mi.load_dict({"type": "principled",
                         "base_color": {"type": "bitmap", "bitmap": mi.Bitmap(np.clip(texture, 0, 1).astype(np.float32)),
                                        "raw": True, "filter_type": "bilinear", "wrap_mode": "clamp"},
                         "roughness": float(material.roughness), "specular": float(material.specular)})


def _sensor(cam: Camera, spp: int) -> dict:
    cx, cy = cam.principal_point
    return {"type": "perspective", "fov_axis": "x", "fov": cam.x_fov_deg,
            "principal_point_offset_x": (cam.width_px / 2 - cx) / cam.width_px,
            "principal_point_offset_y": (cam.height_px / 2 - cy) / cam.height_px,
            "near_clip": 0.01, "far_clip": 100.0,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=[0, 0, -1], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": cam.width_px, "height": cam.height_px, "pixel_format": "rgba",
                     "rfilter": {"type": "gaussian"}},
            "sampler": {"type": "independent", "sample_count": int(spp)}}


def render_textured(model: MorphableModel, params: RenderParameters, texture: np.ndarray, *,
                    lights: list[Light] | None = None, envmap: str | None = None, envmap_scale: float = 1.0,
                    ambient: bool = True, camera: Camera | None = None, spp: int = 64, seed: int = 0,
                    max_depth: int = 4, extras: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Path-trace the textured reconstruction at ``params``' pose and camera.

    Args:
        lights: directed lights (None: the fitted one, with the fitted irradiance).
        envmap: lat-long EXR (replaces the ambient light); ``ambient`` False drops the
            fitted ambient otherwise.
        camera: the image (None: ``params.camera``).
    Returns:
        (H, W, 3) linear RGB (the colour transform's gains applied, as the fit saw the
        photo) and (H, W) coverage.
    """
    cam = camera or params.camera
    head = textured_head(model, params.coefficients, texture, extras=extras)
    R = params.pose.rotation
    world = (head.vertices_mm @ R.T + np.asarray(params.pose.translation_mm)) * MM
    normals = head.normals @ R.T
    il = params.illumination
    g = np.asarray(params.color_transform.gains, np.float64)
    d = {"type": "scene", "integrator": {"type": "path", "max_depth": int(max_depth), "hide_emitters": True},
         "sensor": _sensor(cam, spp), "face": _mesh(head, world, normals, _bsdf(head.texture, params.material))}
    if lights is None:
        lights = [Light(math.degrees(il.light_azimuth_rad), math.degrees(il.light_elevation_rad), il.directed_rgb)]
    for i, L in enumerate(lights):
        if L.irradiance_rgb is None:
            L = Light(L.azimuth_deg, L.elevation_deg, tuple(il.directed_rgb))
        l = light_direction(math.radians(L.azimuth_deg), math.radians(L.elevation_deg))
        d[f"light_{i}"] = {"type": "directional", "direction": (-l).tolist(),
                           "irradiance": {"type": "rgb", "value": (np.asarray(L.irradiance_rgb) * g).tolist()}}
    if envmap is not None:
        d["env"] = {"type": "envmap", "filename": str(envmap), "scale": float(envmap_scale)}
    elif ambient:
        d["ambient"] = {"type": "constant", "radiance": {"type": "rgb", "value": (np.asarray(il.ambient_rgb) * g).tolist()}}
    scene = mi.load_dict(d)
    with dr.suspend_grad():
        img = np.asarray(mi.render(scene, spp=int(spp), seed=int(seed)).numpy(), np.float32)
    return np.ascontiguousarray(img[..., :3]), np.ascontiguousarray(img[..., 3])


def render_textured_in_scene(model: MorphableModel, coefficients, texture: np.ndarray, scene_path, *, material,
                             spp: int = 64, width: int | None = None, height: int | None = None,
                             turntable: int = 0, seed: int = 0) -> list[np.ndarray]:
    """The textured face in a scene file with the ``$face`` hook (the hook shape replaced by
    the textured mesh under the hook's ``to_world``; see :func:`.scene_file.render_in_scene`)."""
    import tempfile
    from pathlib import Path

    from .scene_file import FACE_ID, _rotation_y, load_face_scene, write_face_ply

    head = textured_head(model, coefficients, texture)
    V = head.vertices_mm * MM
    with tempfile.TemporaryDirectory(prefix="mitsuface-scene-") as tmp:
        ply = write_face_ply(Path(tmp) / "face.ply", V, head.triangles, np.full(V.shape, 0.5))
        scene = load_face_scene(scene_path, ply, spp=spp, width=width, height=height)
    hook = [s for s in scene.shapes() if s.id() == FACE_ID][0]
    world = np.asarray(mi.traverse(hook)["vertex_positions"].numpy(), np.float64).reshape(-1, 3)
    Vh = np.concatenate([V, np.ones((V.shape[0], 1))], 1)
    A, *_ = np.linalg.lstsq(Vh, world, rcond=None)
    others = {f"shape_{i}": s for i, s in enumerate(scene.shapes()) if s.id() != FACE_ID}
    emitters = {f"emitter_{i}": e for i, e in enumerate(scene.emitters()) if not e.is_environment()}
    env = scene.environment()
    bsdf = _bsdf(head.texture, material)
    images = []
    n_views = max(1, turntable)
    for i in range(n_views):
        Rv = _rotation_y(2.0 * math.pi * i / n_views)
        Vr = V @ Rv.T
        moved = np.concatenate([Vr, np.ones((V.shape[0], 1))], 1) @ A
        Nw = (head.normals @ Rv.T) @ np.linalg.inv(A[:3, :3]).T  # normals by the inverse transpose
        Nw /= np.maximum(np.linalg.norm(Nw, axis=1, keepdims=True), 1e-12)
        d = {"type": "scene", "integrator": scene.integrator(), "sensor": scene.sensors()[0],
             "face": _mesh(head, moved, Nw, bsdf), **others, **emitters}
        if env is not None:
            d["environment"] = env
        sc = mi.load_dict(d)
        with dr.suspend_grad():
            img = np.asarray(mi.render(sc, spp=int(spp), seed=int(seed) + i).numpy(), np.float32)
        images.append(np.ascontiguousarray(img[..., :3]))
    return images
