"""The two ways the face is shaded, as types: :class:`Pbr` and the paper's :class:`Phong`.

A call site asks the shading object what differs between them (compare PyTorch3D's
shaders: "the call sites should not need to know the light type"; Mitsuba chooses
behaviour by plugin type) instead of comparing names:

* :meth:`Shading.integrator`: the integrator dict for a
  :class:`~mitsuface.render.face_renderer.RenderSettings`;
* :meth:`Shading.bsdf`: the face's BSDF for an albedo texture and a
  :class:`~mitsuface.params.Material`;
* :attr:`Shading.scene_emitters` and :meth:`Shading.emitters`: whether the lights are
  emitters of the scene (``pbr``) or held by the integrator (``phong``), and those emitters;
* :attr:`Shading.light_keys`, :attr:`Shading.albedo_key`: the scene parameters the face
  renderer writes the lights and the albedo into;
* :meth:`Shading.set_material`: how a Material is written into the scene;
* :meth:`Shading.directed_shading`: the directed light's radiance at points (texture
  extraction), :attr:`Shading.ambient_occluded`, :meth:`Shading.extras_materials`.

The names ``"pbr"`` and ``"phong"`` remain the public choice at the API and the command
line (:data:`RENDERERS`); :func:`shading_for` maps a name to its shading.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType
from typing import ClassVar

import drjit as dr
import mitsuba as mi
import numpy as np

from ..params import Material
from .scene_parts import CAVITY_MATERIAL, EXTRAS_MATERIAL, constant, diffuse, integrator, principled

__all__ = ["Shading", "Pbr", "Phong", "PBR", "PHONG", "SHADINGS", "RENDERERS", "PBR_INTEGRATORS", "shading_for",
           "AMBIENT_SAMPLING_WEIGHT"]

PBR_INTEGRATORS = ("direct", "prb", "path", "direct_projective")
AMBIENT_SAMPLING_WEIGHT = 1.0e-4
"""Emitter-sampling weight of the ambient light relative to the directed light (1)."""


class Shading:
    """What a renderer choice decides (see the module docstring); use :data:`PBR` / :data:`PHONG`.

    Attributes:
        name: the public name (``"pbr"``, ``"phong"``).
        scene_emitters: the lights are emitters of the scene (else the integrator holds them).
        ambient_occluded: the ambient light is occluded by the geometry (the scene's
            ``constant`` emitter) rather than added unoccluded (the paper's model).
        light_keys: ``ambient``, ``light_direction``, ``directed`` -> the face scene's
            parameter of the ambient radiance, the direction towards the directed light and
            its irradiance.
        albedo_key: the face scene's parameter of the diffuse albedo (the face mesh ``face``).
    """

    name: ClassVar[str]
    scene_emitters: ClassVar[bool]
    ambient_occluded: ClassVar[bool]
    light_keys: ClassVar[MappingProxyType]
    albedo_key: ClassVar[str]

    def check(self, settings) -> None:
        """Raise ValueError where ``settings`` ask for what this shading cannot render."""

    def integrator(self, settings) -> dict:
        """The integrator dict for ``settings`` (a RenderSettings)."""
        raise NotImplementedError

    def final_integrator(self, wanted: str) -> str:
        """The RenderSettings integrator name a final render uses where ``wanted`` is asked for."""
        raise NotImplementedError

    def bsdf(self, albedo: dict, material: Material, *, specular_sampling_rate: float | None = None) -> dict:
        """The face's BSDF dict: diffuse albedo ``albedo`` (a texture dict) and ``material``."""
        raise NotImplementedError

    def emitters(self) -> dict:
        """The face scene's emitter entries (their values are written by the renderer)."""
        raise NotImplementedError

    def set_material(self, params: mi.SceneParameters, material: Material) -> None:
        """Write ``material`` into the face scene's ``params`` (the caller updates them)."""
        raise NotImplementedError

    def directed_shading(self, n: np.ndarray, v: np.ndarray, l: np.ndarray, irradiance_rgb: np.ndarray,
                         lit: np.ndarray, material: Material) -> tuple[np.ndarray, np.ndarray]:
        """The directed light's radiance towards the camera, ``albedo * S + B``, per point.

        Args:
            n, v: (N, 3) float64 unit normals (turned towards the viewer) and directions
                towards the camera; l: (3,) unit direction towards the light (all one frame).
            irradiance_rgb: (3,) the directed irradiance; lit: (N,) bool shadow test.
        Returns:
            S (N, 3) and B (N, 3) float32.
        """
        raise NotImplementedError

    def extras_materials(self, material: Material) -> tuple[Material, Material] | None:
        """(eyes and teeth, mouth cavity) materials for shading the extras, or None: they
        are shaded with the face's ``material``."""
        raise NotImplementedError


@dataclass(frozen=True)
class Pbr(Shading):
    """Physically based: a principled BSDF lit by ``mf_directional`` plus a ``constant``
    ambient environment, rendered by Mitsuba's ``direct`` (fitting), ``prb``, ``path`` or
    ``direct_projective`` integrator."""

    name: ClassVar[str] = "pbr"
    scene_emitters: ClassVar[bool] = True
    ambient_occluded: ClassVar[bool] = True
    light_keys: ClassVar[MappingProxyType] = MappingProxyType(
        {"ambient": "ambient.radiance.value", "light_direction": "light.direction", "directed": "light.irradiance"})
    albedo_key: ClassVar[str] = "face.bsdf.base_color"

    def check(self, settings) -> None:
        if settings.integrator not in PBR_INTEGRATORS:
            raise ValueError(f"integrator must be one of {PBR_INTEGRATORS}, got {settings.integrator!r}")

    def integrator(self, settings) -> dict:
        return integrator(settings.integrator, settings.max_depth)

    def final_integrator(self, wanted: str) -> str:
        return wanted

    def bsdf(self, albedo, material, *, specular_sampling_rate=None) -> dict:
        return principled(albedo, material, specular_sampling_rate=specular_sampling_rate)

    def emitters(self) -> dict:
        # Emitter sampling always picks the directed light (noise-free); the ambient light
        # is reached by BSDF sampling, which for the diffuse lobe under a constant
        # environment is a zero-variance estimator up to self-occlusion.  With equal
        # weights each sample chose one of the two emitters: measured 0.26 rms noise
        # per pixel at 2 spp on the default face (0.133 after).
        return {"light": {"type": "mf_directional", "direction": [0.0, 0.0, 1.0], "irradiance": [1.0, 1.0, 1.0],
                          "sampling_weight": 1.0},
                "ambient": {**constant((0.5, 0.5, 0.5)), "sampling_weight": AMBIENT_SAMPLING_WEIGHT}}

    def set_material(self, params, material) -> None:
        params["face.bsdf.roughness.value"] = material.roughness
        params["face.bsdf.specular"] = material.specular

    def directed_shading(self, n, v, l, irradiance_rgb, lit, material):
        """Mitsuba's principled BSDF (as :func:`.scene_parts.principled` builds it),
        evaluated for albedo 1 and 0."""
        E = np.asarray(irradiance_rgb, np.float64)
        out = []
        for base in (1.0, 0.0):
            bsdf = mi.load_dict(principled({"type": "rgb", "value": [base] * 3}, material))
            si = dr.zeros(mi.SurfaceInteraction3f, n.shape[0])
            nn = mi.Normal3f(*(mi.Float(n[:, k].astype(np.float32)) for k in range(3)))
            si.n = nn
            si.sh_frame = mi.Frame3f(nn)
            vv = mi.Vector3f(*(mi.Float(v[:, k].astype(np.float32)) for k in range(3)))
            si.wi = si.sh_frame.to_local(vv)
            wo = si.sh_frame.to_local(mi.Vector3f(float(l[0]), float(l[1]), float(l[2])))
            f = bsdf.eval(mi.BSDFContext(), si, wo, mi.Bool(lit))  # includes the cosine
            out.append(np.stack([np.asarray(f[k].numpy(), np.float64) for k in range(3)], 1) * E)
        S = np.where(lit[:, None], out[0] - out[1], 0.0)
        B = np.where(lit[:, None], out[1], 0.0)
        return S.astype(np.float32), B.astype(np.float32)

    def extras_materials(self, material):
        """The relit renders' materials (:mod:`.relight`): glossy eyes and teeth, a matte cavity."""
        return EXTRAS_MATERIAL, CAVITY_MATERIAL


@dataclass(frozen=True)
class Phong(Shading):
    """The paper's illumination model (the baseline): the ``mf_phong`` integrator holds the
    ambient and the directed light and the Phong terms; the face BSDF only supplies the
    diffuse reflectance."""

    name: ClassVar[str] = "phong"
    scene_emitters: ClassVar[bool] = False
    ambient_occluded: ClassVar[bool] = False
    light_keys: ClassVar[MappingProxyType] = MappingProxyType(
        {"ambient": "integrator.ambient", "light_direction": "integrator.light_direction",
         "directed": "integrator.light_irradiance"})
    albedo_key: ClassVar[str] = "face.bsdf.reflectance"

    def integrator(self, settings) -> dict:
        return {"type": "mf_phong", "shadows": settings.shadows}

    def final_integrator(self, wanted: str) -> str:
        return "direct"  # unused: mf_phong is the integrator whatever the settings name

    def bsdf(self, albedo, material, *, specular_sampling_rate=None) -> dict:
        """A diffuse BSDF: Mitsuba has no plugin for the paper's specular lobe (``material``'s
        Phong terms live in the integrator)."""
        return diffuse(albedo)

    def emitters(self) -> dict:
        return {}

    def set_material(self, params, material) -> None:
        params["integrator.ks"] = material.phong_ks
        params["integrator.shininess"] = material.phong_shininess

    def directed_shading(self, n, v, l, irradiance_rgb, lit, material):
        """The paper's Phong terms, as ``mf_phong`` evaluates them."""
        E = np.asarray(irradiance_rgb, np.float64)
        ndotl = np.maximum(n @ l, 0.0)
        r = 2.0 * (n @ l)[:, None] * n - l
        rdotv = np.maximum(np.einsum("ij,ij->i", r, v), 0.0)
        spec = material.phong_ks * np.power(rdotv + 1e-12, material.phong_shininess)
        w = lit & (ndotl > 0)
        S = np.where(w[:, None], E / math.pi * ndotl[:, None], 0.0)
        B = np.where(w[:, None], E / math.pi * spec[:, None], 0.0)
        return S.astype(np.float32), B.astype(np.float32)

    def extras_materials(self, material):
        return None


PBR, PHONG = Pbr(), Phong()
SHADINGS: MappingProxyType = MappingProxyType({s.name: s for s in (PBR, PHONG)})
"""Public name -> shading."""
RENDERERS = tuple(SHADINGS)
"""The public renderer names (``"pbr"``, ``"phong"``)."""


def shading_for(renderer: str | Shading) -> Shading:
    """The shading of a renderer name (a :class:`Shading` is returned as it is).

    Raises:
        ValueError: an unknown name.
    """
    if isinstance(renderer, Shading):
        return renderer
    try:
        return SHADINGS[renderer]
    except (KeyError, TypeError):
        raise ValueError(f"renderer must be one of {RENDERERS}, got {renderer!r}") from None
