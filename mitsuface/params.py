"""Rendering parameters as frozen dataclasses (after scalismo-faces' ``RenderParameter``).

Conventions, written down once:

* **Camera frame** (OpenGL-like): x right, y up, the camera at the origin looking down
  -z.  Lengths in millimetres.  Mitsuba scenes use metres; the renderer converts.
* **Pose** maps the model frame (x to the subject's left, y up, z out of the face) into
  the camera frame: ``p_cam = R @ p_model + t`` with
  ``R = Rz(roll) @ Rx(elevation) @ Ry(azimuth)``.  Azimuth 0 faces the camera; positive
  azimuth turns the face towards the image's right (the subject's left), positive
  elevation tilts the chin up, positive roll turns the head counter-clockwise in the image.
* **Image coordinates**: continuous pixels, x right, y down, origin at the top-left
  corner of the top-left pixel (pixel (i, j) has centre (i + 0.5, j + 0.5)).  A camera-frame
  point projects to ``u = cx + f X / (-Z)``, ``v = cy - f Y / (-Z)``.
* **Light directions** point from the surface towards the light, in the camera frame,
  given as azimuth/elevation: ``d = (sin(az) cos(el), sin(el), cos(az) cos(el))``, so
  (0, 0) is a light at the camera.
* Intensities are linear RGB.  The directed light is an irradiance: a white Lambertian
  surface facing it has radiance ``irradiance / pi``; the ambient light is a radiance
  (a white surface lit only by it has radiance ``ambient``).
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .io.errors import InputFileError
from .model.morphable import FaceCoefficients, MorphableModel

__all__ = ["Pose", "Camera", "Illumination", "Material", "ColorTransform", "RenderParameters",
           "rotation_matrix", "light_direction", "project_points", "project_landmarks", "PARAMS_FORMAT",
           "PARAMS_VERSION"]

PARAMS_FORMAT = "mitsuface-render-parameters"
PARAMS_VERSION = 1


def _vec3(v, name: str) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape[0] == 1:
        a = np.repeat(a, 3)
    if a.shape[0] != 3 or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    return tuple(float(x) for x in a)


def rotation_matrix(azimuth_rad: float, elevation_rad: float, roll_rad: float) -> np.ndarray:
    """``Rz(roll) @ Rx(elevation) @ Ry(azimuth)``, (3, 3) float64."""
    ca, sa = math.cos(azimuth_rad), math.sin(azimuth_rad)
    ce, se = math.cos(elevation_rad), math.sin(elevation_rad)
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    Ry = np.array([[ca, 0, sa], [0, 1, 0], [-sa, 0, ca]])
    Rx = np.array([[1, 0, 0], [0, ce, -se], [0, se, ce]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Rz @ Rx @ Ry


def light_direction(azimuth_rad: float, elevation_rad: float) -> np.ndarray:
    """Unit vector towards the light in the camera frame, (3,) float64."""
    return np.array([math.sin(azimuth_rad) * math.cos(elevation_rad), math.sin(elevation_rad),
                     math.cos(azimuth_rad) * math.cos(elevation_rad)])


@dataclass(frozen=True)
class Pose:
    """Rigid head pose: model frame -> camera frame.

    Attributes:
        azimuth_rad, elevation_rad, roll_rad: rotation angles (see the module docstring).
        translation_mm: position of the model origin in the camera frame (z < 0).
    """

    azimuth_rad: float = 0.0
    elevation_rad: float = 0.0
    roll_rad: float = 0.0
    translation_mm: tuple[float, float, float] = (0.0, 0.0, -1000.0)

    def __post_init__(self) -> None:
        for k in ("azimuth_rad", "elevation_rad", "roll_rad"):
            v = float(getattr(self, k))
            if not math.isfinite(v):
                raise ValueError(f"Pose.{k} must be finite, got {v}")
            object.__setattr__(self, k, v)
        object.__setattr__(self, "translation_mm", _vec3(self.translation_mm, "Pose.translation_mm"))

    @property
    def rotation(self) -> np.ndarray:
        return rotation_matrix(self.azimuth_rad, self.elevation_rad, self.roll_rad)

    def transform(self, points_mm: np.ndarray) -> np.ndarray:
        """Model-frame points (n, 3) -> camera-frame points (n, 3), mm."""
        return np.asarray(points_mm, np.float64) @ self.rotation.T + np.asarray(self.translation_mm)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with square pixels.

    Attributes:
        width_px, height_px: image size.
        focal_px: focal length in pixels (the paper's f, in image units).
        principal_point_px: (cx, cy); ``None`` means the image centre.
    """

    width_px: int = 256
    height_px: int = 256
    focal_px: float = 700.0
    principal_point_px: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if int(self.width_px) < 1 or int(self.height_px) < 1:
            raise ValueError(f"Camera: image size must be positive, got {self.width_px}x{self.height_px}")
        object.__setattr__(self, "width_px", int(self.width_px))
        object.__setattr__(self, "height_px", int(self.height_px))
        if not (math.isfinite(self.focal_px) and self.focal_px > 0):
            raise ValueError(f"Camera: focal_px must be > 0, got {self.focal_px}")
        object.__setattr__(self, "focal_px", float(self.focal_px))
        if self.principal_point_px is not None:
            cx, cy = (float(x) for x in self.principal_point_px)
            object.__setattr__(self, "principal_point_px", (cx, cy))

    @property
    def principal_point(self) -> tuple[float, float]:
        if self.principal_point_px is None:
            return (self.width_px / 2.0, self.height_px / 2.0)
        return self.principal_point_px

    @property
    def x_fov_deg(self) -> float:
        """Horizontal field of view (Mitsuba's ``x_fov``)."""
        return math.degrees(2.0 * math.atan(self.width_px / (2.0 * self.focal_px)))

    def scaled(self, width_px: int, height_px: int | None = None) -> "Camera":
        """The same view at another resolution (focal length and principal point scale by
        the width's ratio)."""
        s = width_px / self.width_px
        h = int(round(self.height_px * s)) if height_px is None else int(height_px)
        pp = None if self.principal_point_px is None else (self.principal_point_px[0] * s,
                                                           self.principal_point_px[1] * s)
        return Camera(int(width_px), h, self.focal_px * s, pp)

    def at_longer_side(self, n_px: int, *, min_px: int = 8) -> "Camera":
        """The same view with its longer side ``n_px`` pixels (each side at least
        ``min_px``): what an image resized to that size shows.  The principal point scales
        with each side's own ratio, the focal length with the width's."""
        s = n_px / max(self.width_px, self.height_px)
        w = max(min_px, int(round(self.width_px * s)))
        h = max(min_px, int(round(self.height_px * s)))
        cx, cy = self.principal_point
        sx, sy = w / self.width_px, h / self.height_px
        return Camera(w, h, self.focal_px * sx, (cx * sx, cy * sy))

    def at_most(self, n_px: int, *, min_px: int = 8) -> "Camera":
        """This camera, or :meth:`at_longer_side` ``n_px`` where its longer side is larger."""
        return self if max(self.width_px, self.height_px) <= n_px else self.at_longer_side(n_px, min_px=min_px)

    def window(self, x0: float, y0: float, width_px: int, height_px: int) -> "Camera":
        """The window ``width_px x height_px`` whose top-left corner is at ``(x0, y0)`` of
        this camera's image, as a camera of its own (the principal point shifts by
        ``-(x0, y0)``; the window may reach past the image's borders)."""
        cx, cy = self.principal_point
        return Camera(int(width_px), int(height_px), self.focal_px, (cx - x0, cy - y0))


def project_points(points_cam_mm: np.ndarray, camera: Camera) -> np.ndarray:
    """Perspective projection of camera-frame points (n, 3) to image coordinates (n, 2)."""
    P = np.asarray(points_cam_mm, np.float64)
    cx, cy = camera.principal_point
    z = -P[:, 2]
    if np.any(z <= 0):
        raise ValueError("points behind the camera cannot be projected")
    return np.stack([cx + camera.focal_px * P[:, 0] / z, cy - camera.focal_px * P[:, 1] / z], axis=1)


@dataclass(frozen=True)
class Illumination:
    """The paper's illumination: ambient plus one directed light.

    Attributes:
        ambient_rgb: ambient radiance, linear RGB.
        directed_rgb: directed light irradiance, linear RGB.
        light_azimuth_rad, light_elevation_rad: direction towards the light, camera frame.

    An environment map is not part of the fitted illumination: the renders that take one
    are given it (:func:`mitsuface.render.relight.render_textured`'s ``envmap=``).  The
    fields ``envmap`` and ``envmap_scale`` that parameter files once carried (no renderer
    read them) are ignored on reading (:meth:`RenderParameters.from_dict`).
    """

    ambient_rgb: tuple[float, float, float] = (0.5, 0.5, 0.5)
    directed_rgb: tuple[float, float, float] = (1.5, 1.5, 1.5)
    light_azimuth_rad: float = 0.0
    light_elevation_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "ambient_rgb", _vec3(self.ambient_rgb, "Illumination.ambient_rgb"))
        object.__setattr__(self, "directed_rgb", _vec3(self.directed_rgb, "Illumination.directed_rgb"))
        for k in ("light_azimuth_rad", "light_elevation_rad"):
            v = float(getattr(self, k))
            if not math.isfinite(v):
                raise ValueError(f"Illumination.{k} must be finite")
            object.__setattr__(self, k, v)

    @property
    def direction(self) -> np.ndarray:
        return light_direction(self.light_azimuth_rad, self.light_elevation_rad)

    OFF = None  # set below


Illumination.OFF = Illumination((0, 0, 0), (0, 0, 0))
_IGNORED_ILLUMINATION_KEYS = ("envmap", "envmap_scale")
"""Illumination fields of older parameter files, read and dropped (no renderer used them)."""


def _without(d, keys):
    """``d`` without ``keys`` (anything but a dict as it is: the constructor then says why)."""
    return {k: v for k, v in d.items() if k not in keys} if isinstance(d, dict) else d


@dataclass(frozen=True)
class Material:
    """Skin reflectance beyond the albedo.

    Attributes:
        roughness: GGX roughness of the physically based specular layer (PBR path).
        specular: specular level of the principled BSDF (0.5 = IOR 1.5).
        phong_ks: the paper's Phong specular intensity s (baseline).
        phong_shininess: the paper's Phong exponent nu (baseline).
    """

    roughness: float = 0.45
    specular: float = 0.35
    phong_ks: float = 0.08
    phong_shininess: float = 20.0

    def __post_init__(self) -> None:
        if not 0.0 < self.roughness <= 1.0:
            raise ValueError(f"Material.roughness must be in (0, 1], got {self.roughness}")
        if not 0.0 <= self.specular <= 1.0:
            raise ValueError(f"Material.specular must be in [0, 1], got {self.specular}")
        if self.phong_ks < 0 or self.phong_shininess <= 0:
            raise ValueError("Material: phong_ks must be >= 0 and phong_shininess > 0")


@dataclass(frozen=True)
class ColorTransform:
    """The paper's colour transform of the rendered linear image.

    ``I' = gain * (c * I + (1 - c) * L(I)) + offset`` per pixel, L the Rec. 709 luminance
    of linear RGB; c = 1 leaves colours, c = 0 gives a grey image.
    """

    gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    offsets: tuple[float, float, float] = (0.0, 0.0, 0.0)
    contrast: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "gains", _vec3(self.gains, "ColorTransform.gains"))
        object.__setattr__(self, "offsets", _vec3(self.offsets, "ColorTransform.offsets"))
        if not math.isfinite(self.contrast):
            raise ValueError("ColorTransform.contrast must be finite")
        object.__setattr__(self, "contrast", float(self.contrast))

    IDENTITY = None  # set below


ColorTransform.IDENTITY = ColorTransform()

LUMINANCE_WEIGHTS = (0.2126, 0.7152, 0.0722)


def apply_color_transform(image: np.ndarray, ct: ColorTransform) -> np.ndarray:
    """Numpy version of the colour transform for (..., 3) linear images."""
    I = np.asarray(image, np.float32)
    L = I @ np.asarray(LUMINANCE_WEIGHTS, np.float32)
    mixed = ct.contrast * I + (1.0 - ct.contrast) * L[..., None]
    return np.asarray(ct.gains, np.float32) * mixed + np.asarray(ct.offsets, np.float32)


@dataclass(frozen=True)
class RenderParameters:
    """Everything needed to render one face: coefficients plus scene parameters."""

    coefficients: FaceCoefficients = field(default_factory=FaceCoefficients)
    pose: Pose = field(default_factory=Pose)
    camera: Camera = field(default_factory=Camera)
    illumination: Illumination = field(default_factory=Illumination)
    material: Material = field(default_factory=Material)
    color_transform: ColorTransform = field(default_factory=ColorTransform)
    model_id: str = ""

    def replace(self, **changes) -> "RenderParameters":
        return dataclasses.replace(self, **changes)

    # --------------------------------------------------------------- JSON
    def to_dict(self) -> dict[str, Any]:
        def plain(dc):
            d = dataclasses.asdict(dc)
            return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

        return {
            "format": PARAMS_FORMAT,
            "format_version": PARAMS_VERSION,
            "model_id": self.model_id,
            "coefficients": self.coefficients.to_dict(),
            "pose": plain(self.pose),
            "camera": plain(self.camera),
            "illumination": plain(self.illumination),
            "material": plain(self.material),
            "color_transform": plain(self.color_transform),
        }

    @staticmethod
    def from_dict(d: dict[str, Any], source: str = "<dict>") -> "RenderParameters":
        if d.get("format") != PARAMS_FORMAT:
            raise InputFileError(source, f"a {PARAMS_FORMAT} JSON object",
                                 f"format {d.get('format')!r}")
        if int(d.get("format_version", 0)) > PARAMS_VERSION:
            raise InputFileError(source, f"format version <= {PARAMS_VERSION}",
                                 f"version {d.get('format_version')}")
        try:
            cam = dict(d["camera"])
            if cam.get("principal_point_px") is not None:
                cam["principal_point_px"] = tuple(cam["principal_point_px"])
            return RenderParameters(
                coefficients=FaceCoefficients.from_dict(d["coefficients"]),
                pose=Pose(**d["pose"]),
                camera=Camera(**cam),
                illumination=Illumination(**_without(d["illumination"], _IGNORED_ILLUMINATION_KEYS)),
                material=Material(**d["material"]),
                color_transform=ColorTransform(**d["color_transform"]),
                model_id=str(d.get("model_id", "")),
            )
        except KeyError as e:
            raise InputFileError(source, "render parameters with all sections", f"{e} missing") from None
        except (TypeError, ValueError) as e:
            raise InputFileError(source, "valid render parameters", str(e)) from None

    def save(self, path) -> Path:
        """Write versioned JSON atomically."""
        from .io.atomic import atomic_output

        path = Path(path)
        with atomic_output(path) as tmp:
            tmp.write_text(json.dumps(self.to_dict(), indent=1))
        return path

    @staticmethod
    def load(path) -> "RenderParameters":
        path = Path(path)
        if not path.is_file():
            raise InputFileError(path, "a render-parameter JSON file", "no such file")
        try:
            d = json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputFileError(path, "JSON text", f"invalid JSON ({e})") from None
        if not isinstance(d, dict):
            raise InputFileError(path, "a JSON object", type(d).__name__)
        return RenderParameters.from_dict(d, str(path))


def project_landmarks(model: MorphableModel, p: RenderParameters) -> np.ndarray:
    """(68, 2) float64: the model's iBUG-68 landmark vertices of ``p``'s face projected
    into ``p``'s image (image coordinates, see the module docstring)."""
    V = model.vertices(p.coefficients)[model.ibug68]
    return project_points(p.pose.transform(V), p.camera)
