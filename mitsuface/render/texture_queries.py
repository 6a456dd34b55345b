"""Mitsuba queries for texture extraction (the only Mitsuba calls of :mod:`mitsuface.texture`).

* :func:`rasterise_uv` -- which triangle and barycentrics each texel centre lies in: the
  UV layout as a flat mesh, hit by one ray per texel.
* :func:`visibility_and_shadow` -- for surface points of the fitted face (camera frame):
  seen by the camera (the first hit of the ray from the camera is the point itself) and
  lit by the directed light (a shadow ray towards it is unblocked).
* :func:`directed_shading` -- the directed light's contribution per point for albedo 1
  and 0, evaluated as the renderer's shading does (:meth:`.shading.Shading.directed_shading`:
  the principled BSDF for ``pbr``, the paper's Phong terms for ``phong``): radiance =
  ``albedo * S + B``.
* :func:`ambient_occlusion` -- the fraction of a constant ambient light that reaches
  points (cosine-weighted rays that escape the scene), for the eyes and the mouth, which
  the fit's scene does not hold;
* :func:`ambient_shading_images` -- the ambient light's contribution in image space (an
  occluded ambient, as ``pbr``'s, reached by BSDF sampling: rendered with albedo 1 and 0,
  noise smoothed inside the face).

All positions in millimetres, camera frame (see :mod:`mitsuface.params`); radiances
linear RGB before the colour transform.  ``renderer`` arguments take a name (``"pbr"``,
``"phong"``) or a :class:`~.shading.Shading`.
"""
from __future__ import annotations

import math

import mitsuba as mi
import numpy as np

from ..imaging import box_blur
from ..params import ColorTransform, Illumination
from .albedo_source import ConstantAlbedo
from .face_renderer import FaceRenderer, RenderSettings
from .scene_parts import MM
from .shading import Shading, shading_for

__all__ = ["rasterise_uv", "visibility_and_shadow", "directed_shading", "ambient_shading_images",
           "ambient_occlusion"]



def _mesh_scene(V_mm: np.ndarray, T: np.ndarray) -> mi.Scene:
    mesh = mi.Mesh("q", int(V_mm.shape[0]), int(T.shape[0]), has_vertex_normals=False)
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(np.ascontiguousarray(V_mm * MM, np.float32).reshape(-1))
    p["faces"] = mi.UInt32(np.ascontiguousarray(T, np.uint32).reshape(-1))
    p.update()
    return mi.load_dict({"type": "scene", "q": mesh})


def rasterise_uv(uv: np.ndarray, triangles: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangle id and barycentrics of every texel centre.

    Args:
        uv: (T, 2) UVs, v up; triangles: (F, 3) indices into ``uv``.
        resolution: R, the texture is R x R, row 0 at the top (v = 1).
    Returns:
        (R*R,) int64 triangle id (-1: no triangle) and (R*R, 3) float32 barycentrics,
        row-major.
    """
    R = int(resolution)
    V = np.zeros((uv.shape[0], 3), np.float64)
    V[:, :2] = uv
    scene = _mesh_scene(V / MM, triangles)  # 1 UV unit = 1 m
    j, i = np.meshgrid(np.arange(R), np.arange(R))
    u = ((j.reshape(-1) + 0.5) / R).astype(np.float32)
    v = (1.0 - (i.reshape(-1) + 0.5) / R).astype(np.float32)
    o = mi.Point3f(mi.Float(u), mi.Float(v), 1.0)
    si = scene.ray_intersect(mi.Ray3f(o, mi.Vector3f(0, 0, -1)), mi.RayFlags.Minimal, coherent=True)
    hit = si.is_valid().numpy()
    tri = np.where(hit, si.prim_index.numpy().astype(np.int64), -1)
    # barycentrics from the UVs (exact and independent of Mitsuba's parametrisation)
    t = np.maximum(tri, 0)
    a, b, c = (uv[triangles[t, k]].astype(np.float64) for k in range(3))
    p = np.stack([u, v], 1).astype(np.float64)
    d = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    d = np.where(np.abs(d) < 1e-20, 1e-20, d)
    l0 = ((b[:, 1] - c[:, 1]) * (p[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (p[:, 1] - c[:, 1])) / d
    l1 = ((c[:, 1] - a[:, 1]) * (p[:, 0] - c[:, 0]) + (a[:, 0] - c[:, 0]) * (p[:, 1] - c[:, 1])) / d
    bary = np.clip(np.stack([l0, l1, 1.0 - l0 - l1], 1), 0.0, 1.0)
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-12)
    bary[tri < 0] = 0.0
    return tri, bary.astype(np.float32)


def visibility_and_shadow(V_cam_mm: np.ndarray, T: np.ndarray, points_mm: np.ndarray, normals: np.ndarray,
                          light_dir: np.ndarray, *, tolerance_mm: float = 0.5,
                          extra: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Camera visibility and light visibility of surface points.

    Args:
        V_cam_mm, T: the fitted mesh in the camera frame (mm) and its triangles.
        points_mm, normals: (N, 3) points on that mesh and their unit normals.
        light_dir: (3,) unit direction towards the directed light (camera frame).
        tolerance_mm: how far in front of the point the camera ray's first hit may be.
        extra: optional other occluders (vertices mm, triangles), e.g. eyeballs.
    Returns:
        (N,) bool seen by the camera (and facing it), (N,) bool lit (facing the light,
        shadow ray unblocked).
    """
    V, TT = np.asarray(V_cam_mm, np.float64), np.asarray(T, np.int64)
    if extra is not None:
        V = np.concatenate([V, extra[0]])
        TT = np.concatenate([TT, np.asarray(extra[1], np.int64) + V_cam_mm.shape[0]])
    scene = _mesh_scene(V, TT)
    P = np.asarray(points_mm, np.float64)
    dist = np.linalg.norm(P, axis=1)
    d = P / np.maximum(dist[:, None], 1e-9)
    ray = mi.Ray3f(mi.Point3f(0.0, 0.0, 0.0), mi.Vector3f(*(mi.Float(d[:, k].astype(np.float32)) for k in range(3))))
    si = scene.ray_intersect(ray, mi.RayFlags.Minimal, coherent=True)
    t = np.where(si.is_valid().numpy(), si.t.numpy() / MM, np.inf)
    n = np.asarray(normals, np.float64)
    facing = np.einsum("ij,ij->i", n, -d) > 0.0
    seen = (t >= dist - tolerance_mm) & facing
    l = np.asarray(light_dir, np.float64) / np.linalg.norm(light_dir)
    towards = (n @ l) > 0.0
    o = (P + n * 0.05) * MM  # 0.05 mm off the surface
    sray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, k].astype(np.float32)) for k in range(3))),
                    mi.Vector3f(float(l[0]), float(l[1]), float(l[2])))
    blocked = scene.ray_test(sray, mi.Bool(towards)).numpy()
    return seen, towards & ~blocked


def ambient_occlusion(V_mm: np.ndarray, T: np.ndarray, points_mm: np.ndarray, normals: np.ndarray, *,
                      n_rays: int = 64, seed: int = 0) -> np.ndarray:
    """(N,) fraction in [0, 1] of cosine-weighted rays from each point that leave the mesh
    (``V_mm``, ``T``) unblocked: a white Lambertian point under a constant ambient radiance
    L reflects L x this.  The rays start 0.05 mm off the surface."""
    P = np.asarray(points_mm, np.float64)
    n = np.asarray(normals, np.float64)
    if P.shape[0] == 0:
        return np.zeros(0)
    scene = _mesh_scene(np.asarray(V_mm, np.float64), np.asarray(T, np.int64))
    # an orthonormal frame per normal
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t1 = np.cross(n, a)
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-12)
    t2 = np.cross(n, t1)
    rng = np.random.default_rng(seed)
    u1, u2 = rng.random((2, P.shape[0], int(n_rays)))
    r, phi = np.sqrt(u1), 2.0 * math.pi * u2
    x, y, z = r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(1.0 - u1, 0.0))
    d = x[..., None] * t1[:, None] + y[..., None] * t2[:, None] + z[..., None] * n[:, None]
    o = np.repeat((P + n * 0.05) * MM, int(n_rays), axis=0)
    d = d.reshape(-1, 3)
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, k].astype(np.float32)) for k in range(3))),
                   mi.Vector3f(*(mi.Float(d[:, k].astype(np.float32)) for k in range(3))))
    blocked = scene.ray_test(ray).numpy().reshape(P.shape[0], int(n_rays))
    return 1.0 - blocked.mean(axis=1)


def directed_shading(points_mm: np.ndarray, normals: np.ndarray, light_dir: np.ndarray, lit: np.ndarray,
                     irradiance_rgb, material, renderer: str | Shading = "pbr") -> tuple[np.ndarray, np.ndarray]:
    """The directed light's radiance towards the camera: ``albedo * S + B`` per point.

    Args:
        points_mm, normals: (N, 3) camera frame; the camera is at the origin.
        light_dir: (3,) towards the light; lit: (N,) bool shadow test result.
        irradiance_rgb: the directed irradiance (a white Lambertian surface facing it has
            radiance E / pi).
        material: :class:`mitsuface.params.Material` (roughness/specular or Phong ks/nu).
        renderer: ``pbr`` (Mitsuba's principled BSDF, as the face renderer builds it) or
            ``phong`` (the paper's model, as ``mf_phong`` evaluates it).
    Returns:
        S (N, 3) and B (N, 3) float32.
    """
    P = np.asarray(points_mm, np.float64)
    n = np.asarray(normals, np.float64)
    v = -P / np.maximum(np.linalg.norm(P, axis=1, keepdims=True), 1e-9)
    n = np.where((np.einsum("ij,ij->i", n, v) < 0)[:, None], -n, n)
    l = np.asarray(light_dir, np.float64) / np.linalg.norm(light_dir)
    E = np.asarray(irradiance_rgb, np.float64)
    return shading_for(renderer).directed_shading(n, v, l, E, np.asarray(lit, bool), material)


def _smooth_inside(img: np.ndarray, mask: np.ndarray, radius: int) -> np.ndarray:
    """Normalised box blur (2 passes) of ``img`` over ``mask`` (noise smoothing)."""
    w = mask.astype(np.float64)
    num = img * w[..., None]
    den = w
    for _ in range(2):
        num = box_blur(num, radius)
        den = box_blur(den, radius)
    return np.where(mask[..., None], num / np.maximum(den[..., None], 1e-9), 0.0).astype(np.float32)


def ambient_shading_images(model, params, camera, *, renderer: str | Shading = "pbr", spp: int = 32, seed: int = 0,
                           smooth_px: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ambient light's radiance in image space: ``albedo * S + B`` per pixel.

    Where the shading's ambient is unoccluded and purely diffuse (``phong``,
    :attr:`.shading.Shading.ambient_occluded` false): S = ambient, B = 0; where it is
    occluded (``pbr``) the face is rendered with the directed light off and a constant albedo of
    1 and 0 (same seed), then smoothed inside the face.

    Returns:
        S (H, W, 3), B (H, W, 3) float32 and the face coverage (H, W) at ``camera``.
    """
    il = params.illumination
    p = params.replace(camera=camera, color_transform=ColorTransform(),
                       illumination=Illumination(il.ambient_rgb, (0.0, 0.0, 0.0), il.light_azimuth_rad,
                                                 il.light_elevation_rad))
    seg = params.coefficients.segmented
    if not shading_for(renderer).ambient_occluded:
        r = FaceRenderer(model, camera, RenderSettings(renderer="pbr", spp=4, segmented=seg),
                         albedo=ConstantAlbedo(1.0))
        _, alpha = r.render_numpy(p, seed=seed)
        S = np.broadcast_to(np.asarray(il.ambient_rgb, np.float32), alpha.shape + (3,)).copy()
        return S * (alpha[..., None] > 0), np.zeros_like(S), alpha
    imgs = []
    for value in (1.0, 0.0):
        r = FaceRenderer(model, camera, RenderSettings(renderer="pbr", spp=spp, segmented=seg),
                         albedo=ConstantAlbedo(value))
        rgb, alpha = r.render_numpy(p, seed=seed)
        imgs.append(rgb)
    inside = alpha > 0.999
    S = _smooth_inside(imgs[0] - imgs[1], inside, smooth_px)
    B = _smooth_inside(imgs[1], inside, smooth_px)
    return S, B, alpha
