"""A persistent, differentiable Mitsuba 3 scene holding one morphable face.

One scene is built once and updated in place every iteration (no rebuilding, one primal
render per call): the mesh's ``vertex_positions`` and ``vertex_color`` are computed in
Dr.Jit from the coefficients and the pose, the camera's field of view from the focal
length, and the lights from the illumination, so that ``dr.backward`` on an image error
reaches every latent variable of :mod:`mitsuface.render.variables`.

Two renderers share the scene layout and the parameters; what differs between them is
asked of their shading type (:mod:`.shading`), chosen by the settings' name:

* ``"pbr"`` (:class:`~.shading.Pbr`) — a principled BSDF (diffuse albedo from the model,
  GGX specular layer) lit by ``mf_directional`` plus a ``constant`` ambient environment,
  rendered with Mitsuba's ``direct`` (fitting), ``prb`` or ``path`` integrator.
* ``"phong"`` (:class:`~.shading.Phong`) — the paper's illumination model, integrator
  ``mf_phong``.

The sensor comes from :mod:`.scene_parts`, the material's numbers from
:class:`mitsuface.params.Material`.

The camera sits at the origin looking down -z; the scene is in metres.  The background
is black and the film's alpha channel is the face's coverage mask.
"""
from __future__ import annotations

import itertools
import math
import weakref
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ..model.morphable import MorphableModel
from ..params import LUMINANCE_WEIGHTS, Camera, Material, RenderParameters
from .albedo_source import AlbedoSource, VertexAlbedo, gather3
from .drmodel import DrMorphableModel, rotation_dr
from .scene_parts import MM, bounds, principal_point_offsets, sensor
from .shading import PBR_INTEGRATORS, RENDERERS, Shading, shading_for
from .variables import SCENE_KEYS, VARIABLES, from_variables, to_variables

__all__ = ["RenderSettings", "FaceRenderer", "RenderedImage", "RENDERERS", "PBR_INTEGRATORS", "GEOMETRY_KEYS"]

GEOMETRY_KEYS = frozenset(v.name for v in VARIABLES if v.geometry)
"""The variables that move the mesh (writing them rebuilds the BVH)."""
VARIABLE_WRITES = SCENE_KEYS | {"texture"}
"""Every variable :meth:`FaceRenderer.update` writes into the scene: the fit's (``written`` in
:data:`~mitsuface.render.variables.VARIABLES`) and ``texture``, a texture source's texels."""
_SERIALS = itertools.count()
SPECULAR_SAMPLING_RATE = 0.2
"""The principled BSDF's ``main_specular_sampling_rate`` in the face scene: fewer samples
wasted on the weak specular lobe (measured per-pixel noise at 2 spp: 0.133 -> 0.083 on the
default face)."""


@dataclass(frozen=True)
class RenderSettings:
    """How to render.

    Attributes:
        renderer: ``"pbr"`` or ``"phong"`` (the paper's baseline): the name of a
            :mod:`.shading` type (:attr:`shading`).
        integrator: for ``pbr``: ``direct`` (fitting), ``prb``/``path`` (final renders),
            ``direct_projective`` (primary silhouettes, ``sppi = 0``).
        spp: samples per pixel.
        max_depth: path length for ``prb``/``path``.
        shadows: cast shadows of the directed light.
        pixel_filter: ``box`` (fitting) or ``gaussian``.
        n_shape, n_color, n_expression: components carried in Dr.Jit (None = all).
        segmented: per-segment shape and colour coefficients.
        crop: ``(x0, y0, width, height)``: render only this window of the camera's image
            (as a camera of its own, :attr:`FaceRenderer.sensor_camera`; the fit renders only the
            box of the pixels that count).
            Images in and out of the renderer then have the window's size.
    """

    renderer: str = "pbr"
    integrator: str = "direct"
    spp: int = 4
    max_depth: int = 4
    shadows: bool = True
    pixel_filter: str = "box"
    n_shape: int | None = None
    n_color: int | None = None
    n_expression: int | None = None
    segmented: bool = False
    crop: tuple[int, int, int, int] | None = None

    def __post_init__(self) -> None:
        shading_for(self.renderer).check(self)  # an unknown renderer; a pbr integrator
        if self.spp < 1:
            raise ValueError(f"spp must be >= 1, got {self.spp}")
        if self.crop is not None and (len(self.crop) != 4 or min(self.crop) < 0 or min(self.crop[2:]) < 1):
            raise ValueError(f"crop must be (x0, y0, width, height) with width, height >= 1, got {self.crop}")
        if self.pixel_filter not in ("box", "gaussian"):
            raise ValueError(f"pixel_filter must be box or gaussian, got {self.pixel_filter!r}")

    @property
    def shading(self) -> Shading:
        """The :mod:`.shading` type of :attr:`renderer`."""
        return shading_for(self.renderer)


@dataclass
class RenderedImage:
    """A differentiable render: ``rgb`` after the colour transform, per pixel.

    Attributes:
        rgb: mi.Array3f of H*W pixels (row-major, top row first), linear RGB.
        alpha: mi.Float of H*W, coverage of the face (not differentiable).
        interior: mi.Float of H*W, 1 where the pixel and its 4 neighbours are fully
            covered by the face: there the image is a smooth function of every variable,
            so interior-only AD (``direct``, ``mf_phong``) gives its exact gradient.
        width, height: image size.
    """

    rgb: mi.Array3f
    alpha: mi.Float
    interior: mi.Float
    width: int
    height: int

    def numpy_rgb(self) -> np.ndarray:
        """(H, W, 3) float32."""
        return np.stack([c.numpy() for c in self.rgb], axis=-1).reshape(self.height, self.width, 3)

    def numpy_alpha(self) -> np.ndarray:
        """(H, W) float32."""
        return self.alpha.numpy().reshape(self.height, self.width)


class FaceRenderer:
    """The persistent differentiable face scene.

    Args:
        model: the morphable model.
        camera: image size and intrinsics of the renders (focal is a variable).
        settings: renderer choice, integrator, samples.
        albedo: where the diffuse albedo comes from (:mod:`.albedo_source`); default the
            colour model per vertex (:class:`VertexAlbedo`), or a UV bitmap
            (:class:`TextureAlbedo`, whose texels are the extra variable ``texture``).
    Example::

        choose_variant()
        r = FaceRenderer(model, Camera(256, 256, 700.0), RenderSettings())
        v = r.variables(params)                     # dict of mi.Float
        dr.enable_grad(v["shape"])
        img = r.render(v, seed=0)
        loss = dr.mean(dr.square(img.rgb - target))  # ...
        dr.backward(loss)

    The renderer is a Dr.Jit PyTree (``DRJIT_STRUCT``): passed to a ``dr.freeze``
    function, its model arrays and its scene are traversed as inputs.
    """

    DRJIT_STRUCT = {"dm": object, "scene": object, "albedo": object, "_pix": object, "_split_ids": object}

    def __init__(self, model: MorphableModel, camera: Camera, settings: RenderSettings = RenderSettings(),
                 *, albedo: AlbedoSource | None = None):
        self.model = model
        self.camera = camera
        self.settings = settings
        self.shading = settings.shading
        """The renderer's :mod:`.shading` type (``Pbr`` or ``Phong``)."""
        self.serial = next(_SERIALS)
        """Unique in the process: frozen functions key their recordings on it (a recording
        replayed on another scene, or at another resolution, would be wrong)."""
        self.albedo = VertexAlbedo() if albedo is None else albedo
        self.albedo.prepare(model)
        self.dm = _device_model(model, settings)
        self.n_segments = self.dm.n_segments if settings.segmented else 0
        x0, y0, w, h = settings.crop if settings.crop is not None else (0, 0, camera.width_px, camera.height_px)
        if x0 + w > camera.width_px or y0 + h > camera.height_px:
            raise ValueError(f"crop {settings.crop} exceeds the {camera.width_px}x{camera.height_px} image")
        self.window = (x0, y0, w, h)
        """The rendered window (x0, y0, width, height) of the camera's image."""
        self.sensor_camera = camera.window(x0, y0, w, h) if settings.crop is not None else camera
        """The camera of the window: the sensor renders it as a whole image, not through a
        film crop, whose offset and size Mitsuba bakes into every render kernel (each photo's
        window then compiled its own kernels); its field of view and principal point are scene
        parameters (opaque values, written by :meth:`update`)."""
        self.scene = mi.load_dict(self._scene_dict())
        self.params = mi.traverse(self.scene)
        self._keys = self._parameter_keys()
        self._pix = dr.arange(mi.UInt32, w * h)
        ids = self.albedo.vertex_ids
        self._split_ids = None if ids is None else mi.UInt32(np.asarray(ids, np.uint32))

    # ------------------------------------------------------------------ build
    def _mesh(self) -> mi.Mesh:
        m, src = self.model, self.albedo
        props = mi.Properties()
        # the default Material until set_material writes the parameters' own
        props["bsdf"] = mi.load_dict(self.shading.bsdf(src.texture_dict(), Material(),
                                                       specular_sampling_rate=SPECULAR_SAMPLING_RATE))
        tris = np.asarray(src.mesh_triangles(m))
        uv = src.mesh_texcoords()
        V = m.shape.mean.reshape(-1, 3)
        if src.vertex_ids is not None:
            V = V[src.vertex_ids]
        mesh = mi.Mesh("face", V.shape[0], tris.shape[0], props, has_vertex_normals=True,
                       has_vertex_texcoords=uv is not None)
        src.attach(mesh, m)
        p = mi.traverse(mesh)
        V = (V * MM + np.array([0, 0, -1.0], np.float32)).reshape(-1)
        p["vertex_positions"] = mi.Float(V.astype(np.float32))
        p["faces"] = mi.UInt32(tris.reshape(-1).astype(np.uint32))
        if uv is not None:
            p["vertex_texcoords"] = mi.Float(np.ascontiguousarray(uv, np.float32).reshape(-1))
        p.update()
        return mesh

    def _scene_dict(self) -> dict:
        s = self.settings
        face = self._mesh()
        return {"type": "scene", "integrator": self.shading.integrator(s),
                "sensor": sensor(self.sensor_camera, s.spp, pixel_filter=s.pixel_filter,
                                 sample_border=s.integrator == "direct_projective"),
                "face": face, "bounds": bounds(face.bsdf()), **self.shading.emitters()}

    def _parameter_keys(self) -> dict[str, str]:
        keys = dict(self.shading.light_keys)
        keys.update({"positions": "face.vertex_positions", "normals": "face.vertex_normals",
                     "fov": "sensor.x_fov", "ppx": "sensor.principal_point_offset_x",
                     "ppy": "sensor.principal_point_offset_y"})
        missing = [k for k in keys.values() if k not in self.params]
        if missing:
            raise RuntimeError(f"scene lacks parameters {missing}; this Mitsuba version is not supported "
                               "(mitsuface is tested with Mitsuba 3.9.1)")
        return keys

    # ------------------------------------------------------------- variables
    def variables(self, p: RenderParameters) -> dict[str, mi.Float]:
        """The latent Dr.Jit variables for parameters ``p`` (see :mod:`.variables`), plus
        those of the albedo source (``texture`` for :class:`TextureAlbedo`)."""
        v = to_variables(p, self.dm.sizes, self.n_segments, self.camera)
        v.update(self.albedo.variables())
        return v

    def parameters(self, v: dict[str, mi.Float], base: RenderParameters) -> RenderParameters:
        """Parameters back from variables (``base`` supplies what ``v`` lacks)."""
        return from_variables(v, base, self.n_segments, self.camera)

    def set_material(self, p: RenderParameters) -> None:
        """Material constants (not optimised), written as the shading keeps them."""
        self.shading.set_material(self.params, p.material)
        self.params.update()

    # --------------------------------------------------------------- geometry
    def camera_points_mm(self, v: dict[str, mi.Float]) -> mi.Point3f:
        """Vertex positions in the camera frame (mm), differentiable."""
        seg = self.n_segments > 0
        P = self.dm.points_mm(v["shape"], v["expression"], seg)
        r, t = v["rotation"], v["translation"]
        R = rotation_dr(dr.gather(mi.Float, r, 0), dr.gather(mi.Float, r, 1), dr.gather(mi.Float, r, 2))
        T = mi.Vector3f(dr.gather(mi.Float, t, 0), dr.gather(mi.Float, t, 1), dr.gather(mi.Float, t, 2))
        return R @ P + T

    def light_direction(self, v: dict[str, mi.Float]) -> mi.Vector3f:
        az, el = dr.gather(mi.Float, v["light"], 0), dr.gather(mi.Float, v["light"], 1)
        return mi.Vector3f(dr.sin(az) * dr.cos(el), dr.sin(el), dr.cos(az) * dr.cos(el))

    def _rgb3(self, key: str, v) -> mi.Color3f:
        a = v[key]
        return mi.Color3f(dr.gather(mi.Float, a, 0), dr.gather(mi.Float, a, 1), dr.gather(mi.Float, a, 2))

    def update(self, v: dict[str, mi.Float], keys=None) -> mi.Point3f | None:
        """Write the variables into the scene (keeps the AD graph).

        Args:
            keys: which variables changed (default: all).  The mesh (and with it the
                Embree BVH, 15 ms for the default model) is rewritten only when one of
                :data:`GEOMETRY_KEYS` is among them; the albedo only for ``color`` or
                ``texture``, the field of view for ``focal``, the lights for theirs.
        Returns:
            The camera-frame vertex positions (mm) when the geometry was written, else None.
        """
        k, cam = self._keys, self.sensor_camera
        keys = VARIABLE_WRITES if keys is None else frozenset(keys)
        P = None
        if keys & GEOMETRY_KEYS:
            P = self.camera_points_mm(v)
            self.last_points_mm = P
            if self._split_ids is None:
                self.params[k["positions"]] = dr.ravel(P * MM)
            else:  # the mesh is split along UV seams: one Mitsuba vertex per UV
                self.params[k["positions"]] = dr.ravel(gather3(mi.Point3f, P, self._split_ids) * MM)
                self.params[k["normals"]] = dr.ravel(self.albedo.normals(P))
        if keys & {"color", "texture"}:
            self.albedo.write(self.params, self.shading.albedo_key, v, self.dm, self.n_segments > 0)
        if "focal" in keys:
            f = dr.gather(mi.Float, v["focal"], 0)
            self.params[k["fov"]] = 2.0 * dr.atan(cam.width_px / (2.0 * f)) * (180.0 / math.pi)
            ppx, ppy = principal_point_offsets(cam)
            self.params[k["ppx"]] = mi.Float(ppx)
            self.params[k["ppy"]] = mi.Float(ppy)
        if "light" in keys:
            self.params[k["light_direction"]] = self.light_direction(v)
        if "directed" in keys:
            self.params[k["directed"]] = self._rgb3("directed", v)
        if "ambient" in keys:
            self.params[k["ambient"]] = self._rgb3("ambient", v)
        self.params.update()
        return P

    # ----------------------------------------------------------------- render
    def render(self, v: dict[str, mi.Float], *, seed: int = 0, spp: int | None = None,
               seed_grad: int | None = None, spp_grad: int | None = None) -> RenderedImage:
        """Render the face for variables ``v``; differentiable w.r.t. every entry of ``v``.

        The colour transform (gains, offsets, contrast) is applied to the linear render.
        ``spp_grad`` (default: ``spp``) sets the samples of the gradient pass, which is
        about 70 % of an iteration's cost with ``direct``.
        """
        self.update(v)
        return self.render_written(v, seed=seed, spp=spp, seed_grad=seed_grad, spp_grad=spp_grad)

    def render_written(self, v: dict[str, mi.Float], *, seed=0, spp: int | None = None,
                       seed_grad=None, spp_grad: int | None = None) -> RenderedImage:
        """Render the scene as the last :meth:`update` left it (``v`` supplies only the
        colour transform).  No host reads and no scene update: it may run inside a frozen
        function, with ``seed`` an ``mi.UInt32`` (see :mod:`mitsuface.fit.loop`)."""
        spp = self.settings.spp if spp is None else int(spp)
        kwargs = {} if seed_grad is None else {"seed_grad": seed_grad}
        if spp_grad is not None:
            kwargs["spp_grad"] = int(spp_grad)
        img = mi.render(self.scene, self.params, seed=seed, spp=spp, **kwargs)
        flat = img.array
        i = self._pix * 4
        r = dr.gather(mi.Float, flat, i)
        g = dr.gather(mi.Float, flat, i + 1)
        b = dr.gather(mi.Float, flat, i + 2)
        alpha = dr.detach(dr.gather(mi.Float, flat, i + 3))
        rgb = color_transform_dr(mi.Array3f(r, g, b), v["gains"], v["offsets"], v["contrast"])
        return RenderedImage(rgb, alpha, self._interior(alpha), self.window[2], self.window[3])

    def _interior(self, alpha: mi.Float) -> mi.Float:
        """Erode the coverage by one pixel (4-neighbourhood), see :class:`RenderedImage`."""
        W, H = self.window[2], self.window[3]
        x, y = self._pix % W, self._pix // W
        full = alpha > 0.999
        for dx, dy in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            xx = dr.clip(mi.Int32(x) + dx, 0, W - 1)
            yy = dr.clip(mi.Int32(y) + dy, 0, H - 1)
            full &= dr.gather(mi.Float, alpha, mi.UInt32(yy * W + xx)) > 0.999
        return dr.select(full, mi.Float(1.0), mi.Float(0.0))

    def render_numpy(self, p: RenderParameters, *, seed: int = 0, spp: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Plain (non-differentiable) render: (H, W, 3) linear RGB and (H, W) coverage."""
        with dr.suspend_grad():
            self.set_material(p)
            out = self.render(self.variables(p), seed=seed, spp=spp)
            return out.numpy_rgb(), out.numpy_alpha()

    def aovs_numpy(self, p: RenderParameters, *, spp: int = 4) -> dict[str, np.ndarray]:
        """Albedo, shading normal (camera frame), depth (mm) and mask, (H, W[, 3]) float32."""
        with dr.suspend_grad():
            self.update(self.variables(p))
            integ = mi.load_dict({"type": "aov", "aovs": "alb:albedo,nn:sh_normal,dd:depth"})
            img = mi.render(self.scene, self.params, integrator=integ, spp=spp).numpy()
        # channels (the aov integrator writes only its AOVs): alb.RGB nn.XYZ dd
        img = np.asarray(img, np.float32)
        depth = img[..., 6]
        return {"albedo": img[..., 0:3], "normals": img[..., 3:6], "depth": depth / MM,
                "mask": (depth > 0).astype(np.float32)}


    # ------------------------------------------------ numpy <-> Dr.Jit crossing
    def to_window(self, image: np.ndarray) -> np.ndarray:
        """The rendered window of a camera-sized (H, W[, C]) image (itself if already that size)."""
        img = np.asarray(image)
        x0, y0, w, h = self.window
        if img.shape[:2] == (h, w):
            return img
        if img.shape[:2] != (self.camera.height_px, self.camera.width_px):
            raise ValueError(f"image of shape {img.shape} for a {self.camera.width_px}x{self.camera.height_px} "
                             f"renderer (window {w}x{h})")
        return img[y0:y0 + h, x0:x0 + w]

    def image_to_pixels(self, image: np.ndarray) -> mi.Array3f:
        """(H, W, 3) linear image at this renderer's size (or its window's) -> Array3f of pixels."""
        img = self.to_window(np.asarray(image, np.float32))
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"image of shape {img.shape}: expected (H, W, 3)")
        flat = img.reshape(-1, 3)
        return mi.Array3f(mi.Float(flat[:, 0].copy()), mi.Float(flat[:, 1].copy()), mi.Float(flat[:, 2].copy()))

    def mask_to_pixels(self, mask: np.ndarray) -> mi.Float:
        m = self.to_window(np.asarray(mask, np.float32))
        if m.ndim != 2:
            raise ValueError(f"mask of shape {m.shape}: expected (H, W)")
        return mi.Float(m.reshape(-1))

    def projected_vertices(self, v: dict[str, mi.Float], vertex_ids, points: mi.Point3f | None = None):
        """Image coordinates (u, v) of model vertices at this renderer's resolution.

        Args:
            vertex_ids: model vertex indices (numpy or ``mi.UInt32``).
            points: camera-frame vertex positions (mm); default those of the last
                :meth:`update` that wrote the geometry, else computed from ``v``.
        """
        P = points if points is not None else getattr(self, "last_points_mm", None)
        if P is None:
            P = self.camera_points_mm(v)
        ids = vertex_ids if isinstance(vertex_ids, mi.UInt32) else mi.UInt32(np.asarray(vertex_ids, np.uint32))
        pts = mi.Point3f(dr.gather(mi.Float, P.x, ids), dr.gather(mi.Float, P.y, ids), dr.gather(mi.Float, P.z, ids))
        f = dr.gather(mi.Float, v["focal"], 0)
        cx, cy = self.camera.principal_point
        z = dr.maximum(-pts.z, 1e-3)
        return cx + f * pts.x / z, cy - f * pts.y / z


_DEVICE_MODELS: "weakref.WeakKeyDictionary[MorphableModel, dict]" = weakref.WeakKeyDictionary()


def _device_model(model: MorphableModel, s: RenderSettings) -> DrMorphableModel:
    """The model's arrays on the device, shared by every renderer of the same model object
    and components (a fit builds one renderer per image size: 37 MB each for the default
    model otherwise); released with the model."""
    per_model = _DEVICE_MODELS.setdefault(model, {})
    key = (s.n_shape, s.n_color, s.n_expression, s.segmented)
    if key not in per_model:
        per_model[key] = DrMorphableModel(model, n_shape=s.n_shape, n_color=s.n_color,
                                          n_expression=s.n_expression, segmented=s.segmented)
    return per_model[key]


def color_transform_dr(rgb: mi.Array3f, gains: mi.Float, offsets: mi.Float, contrast: mi.Float) -> mi.Array3f:
    """The paper's colour transform, differentiable (see :class:`mitsuface.params.ColorTransform`)."""
    c = dr.gather(mi.Float, contrast, 0)
    lum = LUMINANCE_WEIGHTS[0] * rgb[0] + LUMINANCE_WEIGHTS[1] * rgb[1] + LUMINANCE_WEIGHTS[2] * rgb[2]
    out = []
    for ch in range(3):
        mixed = c * rgb[ch] + (1.0 - c) * lum
        out.append(dr.gather(mi.Float, gains, ch) * mixed + dr.gather(mi.Float, offsets, ch))
    return mi.Array3f(*out)
