"""Where the face's diffuse albedo comes from: one pluggable piece of the face scene.

An albedo source decides the mesh layout (which vertices, which UVs), the Mitsuba texture
that feeds the BSDF's diffuse colour (``base_color`` of the principled BSDF for ``pbr``,
``reflectance`` of a diffuse BSDF that ``mf_phong`` reads through
``eval_diffuse_reflectance`` for the Phong baseline), its latent variables, and how they
are written into the scene each iteration.  Both sources are differentiable.

* :class:`VertexAlbedo` (the default): the colour model's per-vertex albedo, a
  ``mesh_attribute`` texture of the attribute ``vertex_color``, computed in Dr.Jit from the
  colour coefficients (the variable ``color``).  The mesh is the model's own.
* :class:`TextureAlbedo`: a linear RGB bitmap on the model's UV layout (``bitmap``
  texture, ``raw``, bilinear), its texels the variable ``texture`` (flat H*W*3, row 0 at
  the top = v 1).  The mesh is split along the UV seams (one Mitsuba vertex per UV,
  :class:`mitsuface.model.uv.UVLayout`); the split vertices get the normals of the
  unsplit surface, so the seam does not show in the shading.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from ..model.morphable import MorphableModel
from ..model.uv import UVLayout
from .scene_parts import bitmap

__all__ = ["AlbedoSource", "VertexAlbedo", "TextureAlbedo", "ConstantAlbedo", "gather3"]


def gather3(cls, src, idx):
    """Gather a 3-vector array (Point3f/Vector3f) component-wise."""
    return cls(dr.gather(mi.Float, src[0], idx), dr.gather(mi.Float, src[1], idx), dr.gather(mi.Float, src[2], idx))


class AlbedoSource:
    """Interface of an albedo source (see the module docstring)."""

    #: (T,) model vertex per mesh vertex, or None for the model's own vertices
    vertex_ids: np.ndarray | None = None
    #: Dr.Jit arrays a frozen function must see as inputs (see FaceRenderer)
    DRJIT_STRUCT: dict = {}

    def prepare(self, model: MorphableModel) -> None:
        """Bind to the model (called once by the renderer before building the mesh)."""

    def mesh_triangles(self, model: MorphableModel) -> np.ndarray:
        return np.asarray(model.triangles)

    def mesh_texcoords(self) -> np.ndarray | None:
        """(T, 2) Mitsuba texcoords (v down: row 0 of a bitmap at v = 0), or None."""
        return None

    def texture_dict(self) -> dict:
        """The Mitsuba texture feeding the diffuse colour."""
        raise NotImplementedError

    def attach(self, mesh: mi.Mesh, model: MorphableModel) -> None:
        """Add attributes to the mesh before the scene is built."""

    def variables(self) -> dict[str, mi.Float]:
        """Extra latent variables of this source (merged into ``FaceRenderer.variables``)."""
        return {}

    def write(self, params: mi.SceneParameters, key: str, v: dict, dm, segmented: bool) -> None:
        """Write the albedo for variables ``v`` into ``params`` (``key``: the BSDF texture's
        parameter prefix, e.g. ``face.bsdf.base_color``)."""
        raise NotImplementedError


class VertexAlbedo(AlbedoSource):
    """Per-vertex albedo from the colour model (today's default)."""

    def texture_dict(self) -> dict:
        return {"type": "mesh_attribute", "name": "vertex_color"}

    def attach(self, mesh, model) -> None:
        mesh.add_attribute("vertex_color", 3, mi.Float(np.clip(model.color.mean, 0, 1)))

    def write(self, params, key, v, dm, segmented) -> None:
        params["face.vertex_color"] = dm.albedo(v["color"], segmented)


class ConstantAlbedo(AlbedoSource):
    """One constant grey albedo (shading renders: albedo 1 gives the shading, 0 the specular)."""

    def __init__(self, value: float):
        self.value = float(value)

    def texture_dict(self) -> dict:
        return {"type": "rgb", "value": [self.value] * 3}

    def write(self, params, key, v, dm, segmented) -> None:
        pass


class TextureAlbedo(AlbedoSource):
    """A UV bitmap albedo.

    Args:
        texture: (H, W, 3) linear RGB in [0, 1], row 0 at the top (v = 1), on the model's
            UV layout.
    """

    DRJIT_STRUCT = {"_tri": list, "_uv_vid": object}

    def __init__(self, texture: np.ndarray):
        tex = np.asarray(texture, np.float32)
        if tex.ndim != 3 or tex.shape[2] != 3 or not np.all(np.isfinite(tex)):
            raise ValueError(f"texture must be a finite (H, W, 3) image, got shape {tex.shape}")
        self.texture = np.ascontiguousarray(np.clip(tex, 0.0, 1.0))
        self.layout = None
        self._tri, self._uv_vid = [], None

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.texture.shape)

    def prepare(self, model) -> None:
        self.layout = UVLayout.from_model(model)
        self.vertex_ids = self.layout.uv_vertex
        # Dr.Jit index arrays for normals of the unsplit surface
        T = np.asarray(model.triangles, np.int64)
        self._tri = [mi.UInt32(T[:, k].astype(np.uint32)) for k in range(3)]
        self._n_model = int(model.n_vertices)
        self._uv_vid = mi.UInt32(self.vertex_ids.astype(np.uint32))

    def mesh_triangles(self, model) -> np.ndarray:
        return self.layout.triangles

    def mesh_texcoords(self) -> np.ndarray:
        uv = self.layout.uv.astype(np.float32)
        return np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)

    def texture_dict(self) -> dict:
        return bitmap(self.texture, wrap_mode="clamp")

    def variables(self) -> dict[str, mi.Float]:
        return {"texture": mi.Float(self.texture.reshape(-1))}

    def write(self, params, key, v, dm, segmented) -> None:
        data = v["texture"] if "texture" in v else mi.Float(self.texture.reshape(-1))
        params[f"{key}.data"] = mi.TensorXf(data, self.texture.shape)

    def normals(self, P_model: mi.Point3f) -> mi.Vector3f:
        """Vertex normals of the unsplit surface (corner-angle weighted, as Mitsuba computes
        them), gathered per UV vertex."""
        p = [gather3(mi.Point3f, P_model, t) for t in self._tri]
        fn = dr.normalize(dr.cross(p[1] - p[0], p[2] - p[0]))
        acc = dr.zeros(mi.Vector3f, self._n_model)
        for k, t in enumerate(self._tri):
            e1 = dr.normalize(p[(k + 1) % 3] - p[k])
            e2 = dr.normalize(p[(k + 2) % 3] - p[k])
            ang = dr.safe_acos(dr.clip(dr.dot(e1, e2), -1.0, 1.0))
            w = fn * ang
            for c in range(3):
                dr.scatter_reduce(dr.ReduceOp.Add, acc[c], w[c], t)
        return dr.normalize(gather3(mi.Vector3f, acc, self._uv_vid))
