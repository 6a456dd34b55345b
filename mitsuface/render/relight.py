"""Relighting, re-posing and editing a textured reconstruction, path traced with Mitsuba.

The face is the fitted mesh split along its UV seams (the unsplit surface's normals) with
the extracted albedo texture on a principled BSDF (the fitted roughness and specular
level).  Eyeballs, the mouth cavity and the teeth, placed from the fitted shape and
expression (:func:`.scene_file.head_extras`), are a second mesh whose albedo is a vertex
colour: their default colours, or those taken from the photo
(:mod:`mitsuface.texture.extras`, the fit folder's ``extras.exr``).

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

from ..imaging import FILM_GAUSSIAN_SIGMA_PX
from ..model.geometry import vertex_normals
from ..model.morphable import MorphableModel
from ..model.uv import UVLayout
from ..params import Camera, RenderParameters, light_direction
from .scene_file import FACE_ID, _rotation_y, head_extras, load_face_scene, write_face_ply
from .scene_parts import CAVITY_MATERIAL, EXTRAS_MATERIAL, MM, bitmap, bounds, integrator
from .scene_parts import lights as light_emitters
from .scene_parts import mesh, principled, sensor

__all__ = ["Light", "textured_head", "render_textured", "render_textured_in_scene", "denoised_render",
           "DENOISER_AOVS"]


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

    @property
    def direction(self) -> np.ndarray:
        """(3,) unit vector towards the light, camera frame."""
        return light_direction(math.radians(self.azimuth_deg), math.radians(self.elevation_deg))


@dataclass(frozen=True, eq=False)
class TexturedHead:
    """The textured face (vertices mm in the model frame, triangles, Mitsuba UVs with v
    down, normals, texture) and its extras (eyeballs, mouth cavity, teeth: vertices mm,
    triangles, normals, linear vertex colours and the part of each vertex, as
    :func:`.scene_file.head_extras` numbers them; empty for models without landmarks)."""

    vertices_mm: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray
    normals: np.ndarray
    texture: np.ndarray
    extra_vertices_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    extra_triangles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    extra_normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    extra_colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    extra_parts: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def textured_head(model: MorphableModel, coefficients, texture: np.ndarray, *, extras: bool = True,
                  extra_colors: np.ndarray | None = None) -> TexturedHead:
    """The textured face mesh (model frame) with eyeballs, mouth cavity and teeth (``extras``).

    Args:
        extra_colors: (k, 3) linear colours of the extras' vertices (as
            :func:`mitsuface.texture.extras.extract_extras` makes them); None: their defaults.
    Raises:
        ValueError: ``extra_colors`` of another length than this model's extras.
    """
    lay = UVLayout.from_model(model)
    V = np.asarray(model.vertices(coefficients), np.float64)
    N = vertex_normals(V, model.triangles, weighting="angle")
    Vf, Nf = V[lay.uv_vertex], N[lay.uv_vertex]
    uv = np.stack([lay.uv[:, 0], 1.0 - lay.uv[:, 1]], 1).astype(np.float32)
    tex = np.asarray(texture, np.float32)
    if not extras:
        return TexturedHead(Vf, lay.triangles, uv, Nf, tex)
    Vx, Tx, Cx, part = head_extras(model, V)
    if extra_colors is not None:
        extra_colors = np.asarray(extra_colors, np.float64)
        if extra_colors.shape != Cx.shape:
            raise ValueError(f"extra_colors: expected {Cx.shape} (this model's eyes, mouth and teeth), "
                             f"got {extra_colors.shape}")
        Cx = extra_colors
    Nx = vertex_normals(Vx, Tx, weighting="angle") if Vx.shape[0] else np.zeros((0, 3))
    return TexturedHead(Vf, lay.triangles, uv, Nf, tex, Vx, Tx, Nx, np.clip(Cx, 0.0, 1.0), part)


def _extras_mesh(head: TexturedHead, world_m: np.ndarray, normals: np.ndarray, triangles: np.ndarray,
                 material, name: str) -> mi.Mesh:
    """The extras' ``triangles`` as a mesh of their own vertices, with a ``vertex_color``
    attribute on a principled BSDF of ``material`` (a :class:`~mitsuface.params.Material`)."""
    used, tri = np.unique(triangles, return_inverse=True)
    bsdf = principled({"type": "mesh_attribute", "name": "vertex_color"}, material)
    m = mesh(name, world_m[used], tri.reshape(-1, 3), bsdf=bsdf, normals=normals[used])
    m.add_attribute("vertex_color", 3, mi.Float(head.extra_colors[used].astype(np.float32).reshape(-1)))
    return m


def _head_shapes(head: TexturedHead, to_world, rotate_normals, bsdf: mi.BSDF) -> dict:
    """The scene entries of a head: ``face`` (and ``extras``), vertices moved by
    ``to_world`` (mm, model frame -> m, world) and normals by ``rotate_normals``."""
    out = {"face": mesh("face", to_world(head.vertices_mm), head.triangles, bsdf=bsdf, uv=head.uv,
                        normals=rotate_normals(head.normals))}
    if head.extra_vertices_mm.shape[0]:
        W, N = to_world(head.extra_vertices_mm), rotate_normals(head.extra_normals)
        cavity = np.all(head.extra_parts[head.extra_triangles] == 2, axis=1)
        for name, sel, material in (("extras", ~cavity, EXTRAS_MATERIAL), ("cavity", cavity, CAVITY_MATERIAL)):
            if sel.any():
                out[name] = _extras_mesh(head, W, N, head.extra_triangles[sel], material, name)
    return out


def _bsdf(texture: np.ndarray, material) -> mi.BSDF:
    """The face's principled BSDF: the albedo texture (clipped to [0, 1]) and ``material``."""
    return mi.load_dict(principled(bitmap(np.clip(texture, 0, 1), wrap_mode="clamp"), material))


def render_textured(model: MorphableModel, params: RenderParameters, texture: np.ndarray, *,
                    lights: list[Light] | None = None, envmap: str | None = None, envmap_scale: float = 1.0,
                    ambient: bool = True, camera: Camera | None = None, spp: int = 64, seed: int = 0,
                    max_depth: int = 4, extras: bool = True, extra_colors: np.ndarray | None = None,
                    denoised: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Path-trace the textured reconstruction at ``params``' pose and camera.

    Args:
        lights: directed lights (None: the fitted one, with the fitted irradiance).
        envmap: lat-long EXR (replaces the ambient light); ``ambient`` False drops the
            fitted ambient otherwise.
        camera: the image (None: ``params.camera``).
        extras, extra_colors: eyeballs, mouth cavity and teeth, and their colours
            (:func:`textured_head`).
        denoised: few samples, denoised (:func:`denoised_render`): ``spp`` rounded up to a
            power of 4, low-discrepancy samples, the first hit's albedo and normal rendered
            along, Intel Open Image Denoise.  Otherwise independent samples and Mitsuba's
            ``gaussian`` pixel filter.
    Returns:
        (H, W, 3) linear RGB (the colour transform's gains applied, as the fit saw the
        photo) and (H, W) coverage.
    """
    cam = camera or params.camera
    head = textured_head(model, params.coefficients, texture, extras=extras, extra_colors=extra_colors)
    R = params.pose.rotation
    t = np.asarray(params.pose.translation_mm)
    il = params.illumination
    g = np.asarray(params.color_transform.gains, np.float64)
    if lights is None:
        lights = [Light(math.degrees(il.light_azimuth_rad), math.degrees(il.light_elevation_rad), il.directed_rgb)]
    directed = [(L.direction, il.directed_rgb if L.irradiance_rgb is None else L.irradiance_rgb) for L in lights]
    bsdf = _bsdf(head.texture, params.material)
    spp = _power_of_4(spp) if denoised else int(spp)
    integ = integrator("path", max_depth)
    if denoised:
        integ = {"type": "aov", "aovs": DENOISER_AOVS, "integrator": integ}
    scene = mi.load_dict({
        "type": "scene", "integrator": integ,
        "sensor": sensor(cam, spp, pixel_filter="box" if denoised else "gaussian",
                         sampler="ldsampler" if denoised else "independent"), "bounds": bounds(bsdf),
        **_head_shapes(head, lambda V: (V @ R.T + t) * MM, lambda N: N @ R.T, bsdf),
        **light_emitters(il, g, directed=directed, ambient=ambient, envmap_file=envmap, envmap_scale=envmap_scale)})
    _opaque_intrinsics(scene)
    with dr.suspend_grad():
        img = np.asarray(mi.render(scene, spp=spp, seed=int(seed)).numpy(), np.float32)
    if denoised:
        return denoised_render(img)
    return np.ascontiguousarray(img[..., :3]), np.ascontiguousarray(img[..., 3])


SENSOR_INTRINSICS = ("sensor.x_fov", "sensor.principal_point_offset_x", "sensor.principal_point_offset_y")


def _opaque_intrinsics(scene: mi.Scene) -> None:
    """The sensor's field of view and principal point written again as scene parameters, so
    that they are opaque values and not constants of the render kernel: each novel view, the
    report's tile and the extras' window of every photo has its own, and the path tracer
    was compiled for each (1-2 s of LLVM, every photo)."""
    p = mi.traverse(scene)
    for k in SENSOR_INTRINSICS:
        p[k] = mi.Float(float(p[k][0]) if dr.width(p[k]) else float(p[k]))
    p.update()


DENOISER_AOVS = "alb:albedo,nn:sh_normal"
"""The auxiliary images a denoised render is made with (Mitsuba's ``aov`` integrator around
the path tracer): the first hit's albedo and shading normal, channels 4-6 and 7-9 after
R, G, B, A."""


def _power_of_4(spp: int) -> int:
    """The smallest power of 4 >= ``spp`` (Mitsuba's ``ldsampler`` wants a square power of 2)."""
    n = 1
    while n < int(spp):
        n *= 4
    return n


def denoised_render(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rgb, alpha) of a render with the :data:`DENOISER_AOVS` (H, W, 10): the radiance
    denoised with the albedo and normals (:func:`mitsuface.imaging.denoise`, which also
    blurs it by the ``gaussian`` pixel filter's width), the coverage blurred alike."""
    from ..imaging import denoise, gaussian_blur

    rgb = denoise(img[..., :3], img[..., 4:7], img[..., 7:10])
    return rgb, np.clip(gaussian_blur(img[..., 3], FILM_GAUSSIAN_SIGMA_PX), 0.0, 1.0)


def render_textured_in_scene(model: MorphableModel, coefficients, texture: np.ndarray, scene_path, *, material,
                             spp: int = 64, width: int | None = None, height: int | None = None,
                             turntable: int = 0, seed: int = 0,
                             extra_colors: np.ndarray | None = None) -> list[np.ndarray]:
    """The textured face in a scene file with the ``$face`` hook (the hook shape replaced by
    the textured mesh under the hook's ``to_world``; see :func:`.scene_file.render_in_scene`)."""
    import tempfile
    from pathlib import Path

    head = textured_head(model, coefficients, texture, extra_colors=extra_colors)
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

        def to_world(Vmm, Rv=Rv):
            return np.concatenate([(Vmm * MM) @ Rv.T, np.ones((Vmm.shape[0], 1))], 1) @ A

        def rotate_normals(N, Rv=Rv):
            Nw = (N @ Rv.T) @ np.linalg.inv(A[:3, :3]).T  # normals by the inverse transpose
            return Nw / np.maximum(np.linalg.norm(Nw, axis=1, keepdims=True), 1e-12)

        d = {"type": "scene", "integrator": scene.integrator(), "sensor": scene.sensors()[0],
             **_head_shapes(head, to_world, rotate_normals, bsdf), **others, **emitters}
        if env is not None:
            d["environment"] = env
        sc = mi.load_dict(d)
        with dr.suspend_grad():
            img = np.asarray(mi.render(sc, spp=int(spp), seed=int(seed) + i).numpy(), np.float32)
        images.append(np.ascontiguousarray(img[..., :3]))
    return images
