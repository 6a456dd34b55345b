"""The parts of a Mitsuba scene, written once: camera, lights, materials, meshes.

Every scene mitsuface builds from its own parameters (the differentiable face of
:mod:`.face_renderer`, the relit reconstruction of :mod:`.relight`, scans in
:mod:`.mesh_render`, the exported ``scene.xml`` of :mod:`.scene_export`) takes its parts
from here, so that the conventions of :mod:`mitsuface.params` are written in one place:

* the camera sits at the origin looking down -z, y up; the scene is in metres (:data:`MM`
  metres per millimetre); the x field of view and the principal point come from the
  :class:`~mitsuface.params.Camera` (Mitsuba's ``principal_point_offset`` is the image
  centre minus the principal point, as a fraction of the image size);
* a light direction in mitsuface points *towards* the light; Mitsuba's ``directional``
  emitter takes the direction the light travels, minus that;
* irradiance and radiance are linear RGB; a colour transform's gains, where a scene folds
  them in, multiply them;
* material numbers come only from :class:`~mitsuface.params.Material` values: the fitted
  one, or the named ones below for the parts the fit does not see.

The functions return Mitsuba scene-dict entries (plain dicts for ``mi.load_dict``), except
:func:`mesh`, which builds the ``mi.Mesh`` itself.
"""
from __future__ import annotations

from collections.abc import Sequence

import mitsuba as mi
import numpy as np

from ..params import Camera, Illumination, Material

__all__ = ["sensor", "principal_point_offsets", "lights", "directional", "constant", "envmap",
           "principled", "diffuse", "bitmap", "mesh", "integrator", "MM", "LOOK_AT",
           "NEAR_CLIP_M", "FAR_CLIP_M", "EXTRAS_MATERIAL", "CAVITY_MATERIAL", "SCAN_MATERIAL", "bounds",
           "BOUNDS_M"]

MM = 1.0e-3
"""Metres per millimetre (mitsuface's geometry is in mm, Mitsuba's scenes in m)."""
LOOK_AT = {"origin": [0, 0, 0], "target": [0, 0, -1], "up": [0, 1, 0]}
"""The camera's placement: at the origin, looking down -z, y up (the camera frame)."""
NEAR_CLIP_M, FAR_CLIP_M = 0.01, 100.0
"""The sensor's clipping distances (m)."""

EXTRAS_MATERIAL = Material(roughness=0.25, specular=0.5)
"""Roughness and specular level of the eyeballs and teeth (wet, glossier than skin: the
eyes get their corneal highlight)."""
CAVITY_MATERIAL = Material(roughness=1.0, specular=0.0)
"""The mouth cavity: matte (a glossy one showed its lit corners as specks)."""
SCAN_MATERIAL = Material(roughness=0.4, specular=0.5)
"""The specular layer of a scan's render (:func:`.mesh_render.render_textured_mesh`)."""


# ------------------------------------------------------------------ camera
def principal_point_offsets(camera: Camera) -> tuple[float, float]:
    """Mitsuba's ``principal_point_offset_x``/``_y``: (image centre - principal point) /
    image size, per axis (0 for a centred principal point)."""
    cx, cy = camera.principal_point
    return (camera.width_px / 2 - cx) / camera.width_px, (camera.height_px / 2 - cy) / camera.height_px


def sensor(camera: Camera, spp: int, *, pixel_filter: str = "box", sample_border: bool = False,
           sampler: str = "independent") -> dict:
    """The perspective sensor of ``camera`` (placed by :data:`LOOK_AT`), with an RGBA
    ``hdrfilm`` of the camera's size (alpha: coverage) and an ``independent`` sampler.

    Args:
        spp: samples per pixel.
        pixel_filter: the film's reconstruction filter (``box`` or ``gaussian``).
        sample_border: the film samples outside the image border (projective integrators).
        sampler: Mitsuba's sampler (``independent``; ``ldsampler``, low discrepancy, for
            renders that are denoised: it wants a power of 4 samples).
    """
    ppx, ppy = principal_point_offsets(camera)
    film = {"type": "hdrfilm", "width": camera.width_px, "height": camera.height_px, "pixel_format": "rgba",
            "sample_border": bool(sample_border), "rfilter": {"type": pixel_filter}}
    return {"type": "perspective", "fov_axis": "x", "fov": camera.x_fov_deg,
            "principal_point_offset_x": ppx, "principal_point_offset_y": ppy,
            "near_clip": NEAR_CLIP_M, "far_clip": FAR_CLIP_M,
            "to_world": mi.ScalarTransform4f().look_at(**LOOK_AT),
            "film": film, "sampler": {"type": sampler, "sample_count": int(spp)}}


# ------------------------------------------------------------------ lights
def _rgb(rgb, gains) -> dict:
    return {"type": "rgb", "value": (np.asarray(rgb, np.float64) * np.asarray(gains, np.float64)).tolist()}


def directional(direction, irradiance_rgb, gains=(1.0, 1.0, 1.0)) -> dict:
    """Mitsuba's ``directional`` emitter for a light in ``direction`` (3,): unit vector
    *towards* the light (scene frame), irradiance linear RGB times ``gains``."""
    return {"type": "directional", "direction": (-np.asarray(direction, np.float64)).tolist(),
            "irradiance": _rgb(irradiance_rgb, gains)}


def constant(radiance_rgb, gains=(1.0, 1.0, 1.0)) -> dict:
    """A ``constant`` environment (the ambient light): radiance linear RGB times ``gains``."""
    return {"type": "constant", "radiance": _rgb(radiance_rgb, gains)}


def envmap(filename, scale: float = 1.0) -> dict:
    """A lat-long EXR environment map (Mitsuba's ``envmap``), radiance times ``scale``."""
    return {"type": "envmap", "filename": str(filename), "scale": float(scale)}


def lights(illumination: Illumination, gains=(1.0, 1.0, 1.0), *, directed: Sequence | None = None,
           ambient: bool = True, envmap_file=None, envmap_scale: float = 1.0) -> dict:
    """The scene's emitters: directed lights ``light_0``, ``light_1``, ... and the ambient
    light ``ambient`` (or the environment map ``env``, which replaces it).

    Args:
        illumination: the fitted lights (camera frame, :class:`~mitsuface.params.Illumination`).
        gains: RGB factors folded into every intensity (a colour transform's gains).
        directed: (direction towards the light (3,), irradiance RGB) pairs; None: the
            illumination's own directed light.
        ambient: keep the illumination's ambient light (when there is no environment map).
        envmap_file, envmap_scale: a lat-long EXR replacing the ambient light.
    """
    il = illumination
    if directed is None:
        directed = [(il.direction, il.directed_rgb)]
    out = {f"light_{i}": directional(d, rgb, gains) for i, (d, rgb) in enumerate(directed)}
    if envmap_file is not None:
        out["env"] = envmap(envmap_file, envmap_scale)
    elif ambient:
        out["ambient"] = constant(il.ambient_rgb, gains)
    return out


# --------------------------------------------------------------- materials
def bitmap(texture: np.ndarray, *, wrap_mode: str = "repeat") -> dict:
    """A linear RGB image (H, W, 3) as a ``raw`` (no sRGB decoding), bilinear ``bitmap``
    texture; Mitsuba looks up row 0 at v = 0."""
    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(texture, np.float32)), "raw": True,
            "filter_type": "bilinear", "wrap_mode": wrap_mode}


def principled(albedo: dict, material: Material, *, specular_sampling_rate: float | None = None) -> dict:
    """Mitsuba's ``principled`` BSDF: diffuse albedo ``albedo`` (a texture dict) and the
    GGX specular layer of ``material`` (roughness, specular level).

    Args:
        specular_sampling_rate: Mitsuba's ``main_specular_sampling_rate`` (None: its default).
    """
    d = {"type": "principled", "base_color": albedo,
         "roughness": float(material.roughness), "specular": float(material.specular)}
    if specular_sampling_rate is not None:
        d["main_specular_sampling_rate"] = float(specular_sampling_rate)
    return d


def diffuse(albedo: dict) -> dict:
    """A Lambertian BSDF of reflectance ``albedo`` (a texture dict)."""
    return {"type": "diffuse", "reflectance": albedo}


# ------------------------------------------------------------------ meshes
def mesh(name: str, positions_m: np.ndarray, triangles: np.ndarray, *, bsdf=None, uv: np.ndarray | None = None,
         normals: np.ndarray | None = None) -> mi.Mesh:
    """A Mitsuba triangle mesh with vertex normals.

    Args:
        positions_m: (n, 3) vertex positions, metres, scene frame.
        triangles: (F, 3) vertex ids, counter-clockwise seen from outside.
        bsdf: a BSDF dict or a loaded ``mi.BSDF`` (None: Mitsuba's default).
        uv: (n, 2) Mitsuba texture coordinates (v down: row 0 of a bitmap at v = 0).
        normals: (n, 3) unit vertex normals, scene frame; None: Mitsuba's own from the positions.
    """
    kw = {"has_vertex_normals": True, "has_vertex_texcoords": uv is not None}
    if bsdf is None:
        m = mi.Mesh(name, positions_m.shape[0], triangles.shape[0], **kw)
    else:
        props = mi.Properties()
        props["bsdf"] = bsdf if isinstance(bsdf, mi.BSDF) else mi.load_dict(bsdf)
        m = mi.Mesh(name, positions_m.shape[0], triangles.shape[0], props, **kw)
    p = mi.traverse(m)
    p["vertex_positions"] = mi.Float(np.asarray(positions_m).astype(np.float32).reshape(-1))
    p["faces"] = mi.UInt32(np.asarray(triangles).astype(np.uint32).reshape(-1))
    if uv is not None:
        p["vertex_texcoords"] = mi.Float(np.asarray(uv).astype(np.float32).reshape(-1))
    if normals is not None:
        p["vertex_normals"] = mi.Float(np.asarray(normals).astype(np.float32).reshape(-1))
    p.update()
    return m


BOUNDS_M = ((-5.0, -5.0, -20.0), (5.0, 5.0, 5.0))
"""The box (min, max corners, metres, camera frame) that :func:`bounds` gives every face
scene: 20 m in front of the camera, 5 m to each side."""


def bounds(bsdf: mi.BSDF | None = None) -> mi.Mesh:
    """An invisible mesh that fixes the scene's bounding box to :data:`BOUNDS_M`: one
    degenerate (zero-area, never hit) triangle along the box's diagonal.

    Mitsuba's ``constant`` and ``directional`` emitters bake the scene's bounding sphere
    into every kernel that samples them (as literals: the length of their shadow rays), so
    without it each pose of the face -- each novel view, each fit's starting shape --
    compiled its own copy of the path tracer and of the fit's render kernels (1-2 s of LLVM
    each), which Dr.Jit's kernel cache could not reuse.  With it, a scene's kernels depend
    only on its camera, film and integrator.  A face outside the box only makes the box
    larger again (renders stay right, kernels are compiled anew)."""
    lo, hi = (np.asarray(c, np.float64) for c in BOUNDS_M)
    if bsdf is None:
        m = mi.Mesh("bounds", 3, 1, has_vertex_normals=False)
    else:
        props = mi.Properties()
        props["bsdf"] = bsdf
        m = mi.Mesh("bounds", 3, 1, props, has_vertex_normals=False)
    p = mi.traverse(m)
    p["vertex_positions"] = mi.Float(np.stack([lo, hi, lo]).astype(np.float32).reshape(-1))
    p["faces"] = mi.UInt32(np.array([0, 1, 2], np.uint32))
    p.update()
    return m


# -------------------------------------------------------------- integrators
def integrator(name: str, max_depth: int = 4) -> dict:
    """One of Mitsuba's integrators for the physically based scenes, emitters hidden (the
    background stays black): ``direct``, ``direct_projective`` (primary silhouettes only,
    ``sppi`` 0), or a path tracer (``path``, ``prb``) of ``max_depth``."""
    if name == "direct":
        return {"type": "direct", "hide_emitters": True}
    if name == "direct_projective":
        return {"type": "direct_projective", "sppi": 0, "hide_emitters": True}
    return {"type": name, "max_depth": int(max_depth), "hide_emitters": True}
