"""Render parameters as a flat dict of Dr.Jit arrays: the latent variables of a fit.

Every entry is a ``mi.Float`` so that an optimiser (``mi.ad.Adam``) can hold it:

==================  =====  ===============================================================
key                 size   meaning
==================  =====  ===============================================================
``shape``           k_s    shape coefficients (S * k_s when per segment), std units
``color``           k_c    colour coefficients (S * k_c when per segment), std units
``expression``      k_e    expression weights
``rotation``        3      azimuth, elevation, roll (rad)
``translation``     3      model origin in the camera frame (mm)
``focal``           1      focal length (px, at the camera's resolution)
``ambient``         3      ambient radiance (linear RGB)
``directed``        3      directed irradiance (linear RGB)
``light``           2      light azimuth, elevation (rad)
``gains``           3      colour-transform gains
``offsets``         3      colour-transform offsets
``contrast``        1      colour contrast c
==================  =====  ===============================================================
"""
from __future__ import annotations

import dataclasses

import mitsuba as mi
import numpy as np

from ..model.morphable import FaceCoefficients
from ..params import Camera, RenderParameters

__all__ = ["VARIABLE_KEYS", "to_variables", "from_variables", "pad"]

VARIABLE_KEYS = ("shape", "color", "expression", "rotation", "translation", "focal", "ambient",
                 "directed", "light", "gains", "offsets", "contrast")


def pad(v: np.ndarray, k: int) -> np.ndarray:
    """Pad with zeros or truncate the last axis to length k."""
    v = np.asarray(v, np.float32)
    if v.shape[-1] >= k:
        return v[..., :k]
    widths = [(0, 0)] * (v.ndim - 1) + [(0, k - v.shape[-1])]
    return np.pad(v, widths)


def to_variables(p: RenderParameters, sizes: dict[str, int], n_segments: int = 0,
                 camera: Camera | None = None) -> dict[str, mi.Float]:
    """Dr.Jit variables from parameters.

    Args:
        sizes: ``{"shape": k_s, "color": k_c, "expression": k_e}`` as carried by the renderer.
        n_segments: > 0 for per-segment shape and colour coefficients.
        camera: the renderer's camera; ``focal`` is expressed at its resolution.
    """
    c = p.coefficients

    def coeffs(v, k):
        v = np.asarray(v, np.float32)
        if n_segments:
            if v.ndim == 1:
                v = np.tile(v[None, :], (n_segments, 1))
            return mi.Float(pad(v, k).reshape(-1))
        if v.ndim == 2:
            raise ValueError("per-segment coefficients given to a renderer without segments")
        return mi.Float(pad(v, k))

    cam = camera or p.camera
    focal = p.camera.focal_px * cam.width_px / p.camera.width_px
    il, ct = p.illumination, p.color_transform
    return {
        "shape": coeffs(c.shape, sizes["shape"]),
        "color": coeffs(c.color, sizes["color"]),
        "expression": mi.Float(pad(c.expression, sizes["expression"])),
        "rotation": mi.Float([p.pose.azimuth_rad, p.pose.elevation_rad, p.pose.roll_rad]),
        "translation": mi.Float(list(p.pose.translation_mm)),
        "focal": mi.Float([focal]),
        "ambient": mi.Float(list(il.ambient_rgb)),
        "directed": mi.Float(list(il.directed_rgb)),
        "light": mi.Float([il.light_azimuth_rad, il.light_elevation_rad]),
        "gains": mi.Float(list(ct.gains)),
        "offsets": mi.Float(list(ct.offsets)),
        "contrast": mi.Float([ct.contrast]),
    }


def from_variables(v: dict[str, mi.Float], base: RenderParameters, n_segments: int = 0,
                   camera: Camera | None = None) -> RenderParameters:
    """Parameters from Dr.Jit variables; keys not in ``v`` keep ``base``'s values."""
    def arr(key):
        return np.asarray(v[key].numpy(), np.float64) if key in v else None

    c = base.coefficients
    shape, color, expr = c.shape, c.color, c.expression
    if "shape" in v:
        shape = arr("shape").astype(np.float32)
        if n_segments:
            shape = shape.reshape(n_segments, -1)
    if "color" in v:
        color = arr("color").astype(np.float32)
        if n_segments:
            color = color.reshape(n_segments, -1)
    if "expression" in v:
        expr = arr("expression").astype(np.float32)
    pose, cam, il, ct = base.pose, base.camera, base.illumination, base.color_transform
    if "rotation" in v:
        r = arr("rotation")
        pose = dataclasses.replace(pose, azimuth_rad=r[0], elevation_rad=r[1], roll_rad=r[2])
    if "translation" in v:
        pose = dataclasses.replace(pose, translation_mm=tuple(arr("translation")))
    if "focal" in v:
        rcam = camera or cam
        cam = dataclasses.replace(cam, focal_px=float(arr("focal")[0]) * cam.width_px / rcam.width_px)
    if "ambient" in v:
        il = dataclasses.replace(il, ambient_rgb=tuple(arr("ambient")))
    if "directed" in v:
        il = dataclasses.replace(il, directed_rgb=tuple(arr("directed")))
    if "light" in v:
        a = arr("light")
        il = dataclasses.replace(il, light_azimuth_rad=a[0], light_elevation_rad=a[1])
    if "gains" in v:
        ct = dataclasses.replace(ct, gains=tuple(arr("gains")))
    if "offsets" in v:
        ct = dataclasses.replace(ct, offsets=tuple(arr("offsets")))
    if "contrast" in v:
        ct = dataclasses.replace(ct, contrast=float(arr("contrast")[0]))
    return base.replace(coefficients=FaceCoefficients(shape, color, expr), pose=pose, camera=cam,
                        illumination=il, color_transform=ct)


