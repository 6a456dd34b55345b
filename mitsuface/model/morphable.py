"""The morphable face model: shape, colour and expression spaces over one mesh topology.

Conventions (written down once):

* Vertices are in the model frame, in millimetres unless ``metadata["units"]`` says
  otherwise: x to the subject's left, y up, z out of the face (towards a camera in front).
* Shape vectors are flattened (x1, y1, z1, x2, ...), length 3n; colour vectors are
  per-vertex *linear* RGB albedo (r1, g1, b1, ...) in [0, 1].
* Shape and colour coefficients are in standard deviations; expression coefficients are
  blendshape weights (0 neutral, 1 full) or, for an expression PCA, standard deviations.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from .attributes import Attribute
from .expressions import Blendshapes
from .pca import PcaModel
from .segments import Segmentation

__all__ = ["MorphableModel", "FaceCoefficients", "IBUG68_NAMES"]

IBUG68_NAMES: tuple[str, ...] = tuple(f"ibug{i:02d}" for i in range(68))
"""Names of the 68 iBUG / Multi-PIE landmarks, in iBUG order (0-16 jaw, 17-26 brows,
27-35 nose, 36-47 eyes, 48-67 mouth), 0-based."""


@dataclass(frozen=True)
class FaceCoefficients:
    """The coefficients of one face.

    Attributes:
        shape: (j_s,) shape coefficients, std units (global model), or
            (n_segments, j_s) one row per segment when ``segmented``.
        color: (j_c,) or (n_segments, j_c) colour coefficients, std units.
        expression: (j_e,) expression weights (never per segment).
    """

    shape: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    color: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    expression: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    def __post_init__(self) -> None:
        for key in ("shape", "color", "expression"):
            v = np.array(getattr(self, key), dtype=np.float32)
            if v.ndim > 2 or (key == "expression" and v.ndim != 1):
                raise ValueError(f"FaceCoefficients.{key}: bad shape {v.shape}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"FaceCoefficients.{key} contains NaN or infinity")
            v.setflags(write=False)
            object.__setattr__(self, key, v)

    @property
    def segmented(self) -> bool:
        return self.shape.ndim == 2 or self.color.ndim == 2

    def replace(self, **changes) -> "FaceCoefficients":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {"shape": self.shape.tolist(), "color": self.color.tolist(),
                "expression": self.expression.tolist()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "FaceCoefficients":
        return FaceCoefficients(np.asarray(d.get("shape", []), np.float32),
                                np.asarray(d.get("color", []), np.float32),
                                np.asarray(d.get("expression", []), np.float32))


@dataclass(frozen=True, eq=False)
class MorphableModel:
    """A morphable face model (Blanz & Vetter 1999).

    Attributes:
        shape: PCA of shape vectors, dim 3n, model units (mm).
        color: PCA of per-vertex linear RGB albedo, dim 3n, values in [0, 1].
        triangles: (F, 3) int32 vertex indices, counter-clockwise seen from outside.
        expressions: optional blendshapes or expression PCA (mean zero), dim 3n.
        texcoords: optional (T, 2) float32 UV coordinates, v up, in [0, 1].
        face_texcoords: optional (F, 3) int32 indices into ``texcoords`` per corner.
        landmark_names / landmark_vertices: named landmark vertices; the 68 iBUG points
            are named ``ibug00``..``ibug67``.
        segments: optional soft segmentation (eyes, nose, mouth, rest).
        attributes: named attribute directions.
        metadata: name, units, licence, provenance, notes (JSON-serialisable).
    """

    shape: PcaModel
    color: PcaModel
    triangles: np.ndarray
    expressions: Blendshapes | PcaModel | None = None
    texcoords: np.ndarray | None = None
    face_texcoords: np.ndarray | None = None
    landmark_names: tuple[str, ...] = ()
    landmark_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    segments: Segmentation | None = None
    attributes: tuple[Attribute, ...] = ()
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n3 = self.shape.dim
        if n3 % 3:
            raise ValueError(f"shape dimension {n3} is not a multiple of 3")
        if self.color.dim != n3:
            raise ValueError(f"colour model has dimension {self.color.dim}, shape model {n3}")
        if self.expressions is not None and self.expressions.dim != n3:
            raise ValueError(f"expression model has dimension {self.expressions.dim}, shape model {n3}")
        tri = np.ascontiguousarray(self.triangles, dtype=np.int32)
        if tri.ndim != 2 or tri.shape[1] != 3:
            raise ValueError(f"triangles must be (F, 3), got {tri.shape}")
        if tri.size and (tri.min() < 0 or tri.max() >= n3 // 3):
            raise ValueError("triangle indices out of range of the vertices")
        object.__setattr__(self, "triangles", tri)
        lv = np.asarray(self.landmark_vertices, dtype=np.int32).reshape(-1)
        if len(self.landmark_names) != lv.shape[0]:
            raise ValueError(f"{len(self.landmark_names)} landmark names for {lv.shape[0]} vertices")
        if lv.size and (lv.min() < 0 or lv.max() >= n3 // 3):
            raise ValueError("landmark vertex ids out of range")
        object.__setattr__(self, "landmark_vertices", lv)
        object.__setattr__(self, "landmark_names", tuple(self.landmark_names))
        if self.texcoords is not None:
            object.__setattr__(self, "texcoords", np.asarray(self.texcoords, np.float32))
            ft = self.face_texcoords if self.face_texcoords is not None else tri
            object.__setattr__(self, "face_texcoords", np.asarray(ft, np.int32))
        if self.segments is not None and self.segments.weights.shape[1] != n3 // 3:
            raise ValueError("segmentation does not match the number of vertices")
        object.__setattr__(self, "attributes", tuple(self.attributes))

    # ------------------------------------------------------------------ sizes
    @property
    def n_vertices(self) -> int:
        return self.shape.dim // 3

    @property
    def n_expressions(self) -> int:
        return 0 if self.expressions is None else self.expressions.n_components

    @cached_property
    def id(self) -> str:
        """A content hash identifying the model (saved with every coefficient file).

        A model read from a file keeps the id it was saved with (``metadata["id"]``), so
        reduced-precision storage does not change it.
        """
        if self.metadata.get("id"):
            return str(self.metadata["id"])
        h = hashlib.sha256()
        for a in (self.shape.mean, self.shape.std, self.shape.basis[:, : min(5, self.shape.n_components)],
                  self.color.mean, self.color.std, self.triangles, self.landmark_vertices):
            h.update(np.ascontiguousarray(a).tobytes())
        if self.expressions is not None:
            h.update(np.ascontiguousarray(self.expressions.scaled_basis[:, :3]).tobytes())
        if self.segments is not None:
            h.update(np.ascontiguousarray(self.segments.weights).tobytes())
        for a in self.attributes:
            h.update(a.name.encode() + a.stacked().tobytes())
        name = str(self.metadata.get("name", "model"))
        return f"{name}-{h.hexdigest()[:16]}"

    # -------------------------------------------------------------- landmarks
    def landmark_index(self, names) -> np.ndarray:
        """Vertex ids of the named landmarks, (len(names),) int32."""
        lookup = {n: i for n, i in zip(self.landmark_names, self.landmark_vertices)}
        missing = [n for n in names if n not in lookup]
        if missing:
            raise KeyError(f"model has no landmarks {missing[:5]}")
        return np.array([lookup[n] for n in names], np.int32)

    @property
    def ibug68(self) -> np.ndarray:
        """Vertex ids of the 68 iBUG landmarks, (68,) int32."""
        return self.landmark_index(IBUG68_NAMES)

    @property
    def has_ibug68(self) -> bool:
        return set(IBUG68_NAMES) <= set(self.landmark_names)

    # -------------------------------------------------------------- instances
    def _check(self, coefficients: FaceCoefficients) -> None:
        if coefficients.segmented and self.segments is None:
            raise ValueError("per-segment coefficients given but the model has no segments")
        for key, sub in (("shape", self.shape), ("color", self.color)):
            c = getattr(coefficients, key)
            if c.shape[-1] > sub.n_components:
                raise ValueError(f"{c.shape[-1]} {key} coefficients, the model has {sub.n_components}")
            if c.ndim == 2 and c.shape[0] != self.segments.n_segments:
                raise ValueError(f"{c.shape[0]} rows of {key} coefficients, the model has "
                                 f"{self.segments.n_segments} segments")
        if coefficients.expression.shape[0] > self.n_expressions:
            raise ValueError(f"{coefficients.expression.shape[0]} expression coefficients, the model "
                             f"has {self.n_expressions}")

    def _linear(self, sub: PcaModel, c: np.ndarray) -> np.ndarray:
        if c.ndim == 2:
            return self.segments.blend(sub.mean, sub.scaled_basis, c)
        return sub.instance(c)

    def shape_vector(self, coefficients: FaceCoefficients) -> np.ndarray:
        """Shape vector S, (3n,) float32, including the expression."""
        self._check(coefficients)
        s = self._linear(self.shape, coefficients.shape)
        if coefficients.expression.size:
            s = s + self.expressions.deviation(coefficients.expression)
        return s

    def color_vector(self, coefficients: FaceCoefficients) -> np.ndarray:
        """Texture vector T, (3n,) float32 linear RGB albedo (not clipped)."""
        self._check(coefficients)
        return self._linear(self.color, coefficients.color)

    def vertices(self, coefficients: FaceCoefficients) -> np.ndarray:
        """(n, 3) float32 vertex positions, model frame."""
        return self.shape_vector(coefficients).reshape(-1, 3)

    def colors(self, coefficients: FaceCoefficients) -> np.ndarray:
        """(n, 3) float32 linear RGB albedo clipped to [0, 1]."""
        return np.clip(self.color_vector(coefficients).reshape(-1, 3), 0.0, 1.0)

    def mean_coefficients(self) -> FaceCoefficients:
        return FaceCoefficients(np.zeros(self.shape.n_components, np.float32),
                                np.zeros(self.color.n_components, np.float32),
                                np.zeros(self.n_expressions, np.float32))

    def per_segment(self, coefficients: FaceCoefficients) -> FaceCoefficients:
        """The same face with one identical coefficient row per segment."""
        if self.segments is None:
            raise ValueError("the model has no segments")
        s = self.segments.n_segments

        def rows(c):
            return c if c.ndim == 2 else np.tile(c[None, :], (s, 1))

        return coefficients.replace(shape=rows(coefficients.shape), color=rows(coefficients.color))

    # ----------------------------------------------------------------- prior
    def log_prior(self, coefficients: FaceCoefficients) -> float:
        """Log prior density of a face (shape, colour and expression, paper eq. 2)."""
        lp = self.shape.log_prior(coefficients.shape.reshape(-1))
        lp += self.color.log_prior(coefficients.color.reshape(-1))
        if coefficients.expression.size:
            lp += self.expressions.log_prior(coefficients.expression)
        return lp

    def mahalanobis(self, coefficients: FaceCoefficients) -> float:
        """Distance from the average face in std units (shape and colour together)."""
        c = np.concatenate([coefficients.shape.reshape(-1), coefficients.color.reshape(-1)])
        return PcaModel.mahalanobis(c)

    # --------------------------------------------------------------- projection
    def project(self, vertices: np.ndarray, colors: np.ndarray | None = None,
                n_shape: int | None = None, n_color: int | None = None) -> FaceCoefficients:
        """Coefficients of the closest model face to a mesh in correspondence.

        Args:
            vertices: (n, 3) positions in the model frame and units.
            colors: optional (n, 3) linear RGB albedo.
        """
        V = np.asarray(vertices, np.float32)
        if V.shape != (self.n_vertices, 3):
            raise ValueError(f"mesh has {V.shape} vertices, the model expects ({self.n_vertices}, 3)")
        shape = self.shape.project(V.reshape(-1), n_shape)
        color = (self.color.project(np.asarray(colors, np.float32).reshape(-1), n_color)
                 if colors is not None else np.zeros(0, np.float32))
        return FaceCoefficients(shape, color, np.zeros(self.n_expressions, np.float32))

    # -------------------------------------------------------------- attributes
    def attribute(self, name: str) -> Attribute:
        for a in self.attributes:
            if a.name == name:
                return a
        raise KeyError(f"model has no attribute {name!r}; it has: "
                       f"{', '.join(a.name for a in self.attributes) or 'none'}")

    def with_attributes(self, *attributes: Attribute) -> "MorphableModel":
        names = {a.name for a in attributes}
        kept = tuple(a for a in self.attributes if a.name not in names)
        return dataclasses.replace(self, attributes=kept + tuple(attributes))

    def describe(self) -> dict[str, Any]:
        """A JSON-friendly summary of what the model holds (for ``mitsuface info``)."""
        return {
            "id": self.id,
            "name": self.metadata.get("name"),
            "units": self.metadata.get("units", "mm"),
            "vertices": self.n_vertices,
            "triangles": int(self.triangles.shape[0]),
            "shape_components": self.shape.n_components,
            "shape_variance_kept": round(self.shape.variance_fraction(), 4),
            "color_components": self.color.n_components,
            "expressions": (list(self.expressions.names) if isinstance(self.expressions, Blendshapes)
                            else self.n_expressions),
            "landmarks": len(self.landmark_names),
            "has_ibug68": self.has_ibug68,
            "segments": list(self.segments.names) if self.segments else [],
            "attributes": {a.name: a.description for a in self.attributes},
            "has_uv": self.texcoords is not None,
            "licence": self.metadata.get("licence"),
            "provenance": self.metadata.get("provenance"),
            "color_model": self.metadata.get("color_model"),
        }

    def metadata_json(self) -> str:
        return json.dumps(self.metadata, sort_keys=True)
