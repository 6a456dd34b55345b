"""Building a morphable model from a database of exemplar faces (Blanz & Vetter 1999, §3).

The exemplars must already be *in correspondence*: vertex i of every exemplar is the
same point of the face (the paper obtains this by optic-flow registration of the scans
to a reference).  Each exemplar gives a shape vector S_i = (x1, y1, z1, ...) and a
texture vector T_i = (r1, g1, b1, ...) of linear RGB albedo; PCA of the S_i and of the
T_i gives the shape and colour models (paper eqs. 1-2).

They are read from meshes or cylindrical range scans by
:func:`mitsuface.io.exemplars.load_exemplars` (or made with :meth:`Exemplars.from_arrays`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from .albedo import DEFAULT_SKIN_ALBEDO
from .morphable import MorphableModel
from .pca import PcaModel, pca_from_data

__all__ = ["Exemplars", "build_model", "project_exemplars"]


@dataclass(frozen=True, eq=False)
class Exemplars:
    """m exemplar faces in correspondence.

    Attributes:
        shapes: (m, 3n) float32 shape vectors, model units (mm).
        colors: (m, 3n) float32 linear RGB albedo vectors, or None when the exemplars
            have no colour.
        triangles: (F, 3) int32 shared triangles.
        names: m names (file stems), for reports and attribute labels.
    """

    shapes: np.ndarray
    colors: np.ndarray | None
    triangles: np.ndarray
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        S = np.asarray(self.shapes, np.float32)
        if S.ndim != 2 or S.shape[1] % 3:
            raise ValueError(f"Exemplars: shapes must be (m, 3n), got {S.shape}")
        object.__setattr__(self, "shapes", S)
        if self.colors is not None:
            C = np.asarray(self.colors, np.float32)
            if C.shape != S.shape:
                raise ValueError(f"Exemplars: colors must be {S.shape}, got {C.shape}")
            object.__setattr__(self, "colors", C)
        object.__setattr__(self, "triangles", np.asarray(self.triangles, np.int32).reshape(-1, 3))
        names = tuple(self.names) or tuple(f"exemplar{i:04d}" for i in range(S.shape[0]))
        if len(names) != S.shape[0]:
            raise ValueError(f"Exemplars: {len(names)} names for {S.shape[0]} exemplars")
        object.__setattr__(self, "names", names)

    @property
    def n_exemplars(self) -> int:
        return int(self.shapes.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.shapes.shape[1] // 3)

    @staticmethod
    def from_arrays(vertices, triangles, colors=None, names: Sequence[str] = ()) -> "Exemplars":
        """From (m, n, 3) vertex positions and optional (m, n, 3) linear colours."""
        V = np.asarray(vertices, np.float32)
        if V.ndim != 3 or V.shape[2] != 3:
            raise ValueError(f"vertices must be (m, n, 3), got {V.shape}")
        C = None if colors is None else np.asarray(colors, np.float32).reshape(V.shape[0], -1)
        return Exemplars(V.reshape(V.shape[0], -1), C, triangles, tuple(names))


# ---------------------------------------------------------------- cylinder scans


# ---------------------------------------------------------------- exemplars


# ---------------------------------------------------------------- building
def build_model(exemplars: Exemplars, *, n_components: int | None = None,
                variance_fraction: float | None = None,
                progress: Callable[[str, float], None] | None = None,
                metadata: dict | None = None) -> MorphableModel:
    """PCA shape and colour models of exemplars in correspondence (paper §3, eqs. 1-2).

    Args:
        exemplars: :class:`Exemplars` (from arrays, or read by
            :func:`mitsuface.io.exemplars.load_exemplars`).
        n_components: components to keep in each model (at most m - 1; the colour model
            keeps at most its own rank).  Default: all.
        variance_fraction: alternatively, the fewest components keeping this fraction
            of each model's variance.
        progress: optional ``progress(stage, fraction_done)``; stages are prefixed with
            ``"shape "`` and ``"color "``.
        metadata: merged over the defaults (name, units mm, provenance).
    Returns:
        A :class:`MorphableModel` with per-vertex linear RGB colour; without colours in
        the exemplars the colour model has zero components and a constant plausible
        skin albedo.  No landmarks, expressions or segments (add them afterwards).
    """
    if not isinstance(exemplars, Exemplars):
        raise TypeError(f"build_model takes Exemplars (mitsuface.io.exemplars.load_exemplars reads them), "
                        f"got {type(exemplars).__name__}")
    report = progress or (lambda stage, frac: None)
    m = exemplars.n_exemplars
    if m < 2:
        raise ValueError(f"building a model needs at least 2 exemplars, got {m}")
    shape = pca_from_data(exemplars.shapes, n_components=n_components, variance_fraction=variance_fraction,
                          progress=lambda s, f: report(f"shape {s}", f))
    dim = exemplars.shapes.shape[1]
    if exemplars.colors is not None:
        color = pca_from_data(exemplars.colors, variance_fraction=variance_fraction,
                              progress=lambda s, f: report(f"color {s}", f))
        if n_components is not None:
            color = color.truncated(n_components)
        color_note = f"PCA of the exemplars' per-vertex linear RGB ({color.n_components} components)"
    else:
        color = PcaModel(np.tile(np.asarray(DEFAULT_SKIN_ALBEDO, np.float32), dim // 3),
                         np.zeros((dim, 0), np.float32), np.zeros(0, np.float32))
        color_note = f"none in the exemplars: constant linear albedo {list(DEFAULT_SKIN_ALBEDO)}"
    meta = {"name": "built-model", "units": "mm",
            "provenance": f"built by mitsuface.model.build from {m} exemplars",
            "color_model": color_note,
            "exemplars": list(exemplars.names[:1000])}
    meta.update(metadata or {})
    return MorphableModel(shape=shape, color=color, triangles=exemplars.triangles, metadata=meta)


def project_exemplars(model: MorphableModel, exemplars: Exemplars) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients of every exemplar in the model (for attributes, paper §3).

    Returns:
        (shape (m, k_s), color (m, k_c)) float32 in standard deviations; the colour
        array is (m, 0) when the exemplars or the model have no colour.  Feed them to
        :func:`mitsuface.model.attributes.attribute_from_labels`.
    """
    if exemplars.n_vertices != model.n_vertices:
        raise ValueError(f"exemplars have {exemplars.n_vertices} vertices, the model {model.n_vertices}")
    S = exemplars.shapes.astype(np.float64) - model.shape.mean
    std = model.shape.std.astype(np.float64)
    cs = (S @ model.shape.basis.astype(np.float64)) / np.where(std > 0, std, 1.0)
    cs[:, std == 0] = 0
    if exemplars.colors is None or model.color.n_components == 0:
        cc = np.zeros((exemplars.n_exemplars, 0))
    else:
        C = exemplars.colors.astype(np.float64) - model.color.mean
        cstd = model.color.std.astype(np.float64)
        cc = (C @ model.color.basis.astype(np.float64)) / np.where(cstd > 0, cstd, 1.0)
        cc[:, cstd == 0] = 0
    return cs.astype(np.float32), cc.astype(np.float32)


# ---------------------------------------------------------------- from raw scans


