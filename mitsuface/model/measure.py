"""Measured face labels and the attribute directions learned from them.

Blanz & Vetter (1999, section 3) learn attributes such as "fullness" from hand-labelled
scans.  Here the labels are *measured* on meshes, so that attributes can be learned from
faces sampled from the model's own prior (:func:`learn_shape_attributes`) and checked
afterwards (:func:`attribute_effects`).

All measurements take model-frame vertices (x to the subject's left, y up, z out of the
face, mm) and the vertex ids of the 68 iBUG landmarks, and are scale-free (ratios), so
that they describe proportions, not head size.

* :func:`face_length` — menton-to-nasion height over the face width between the jaw
  contour's landmarks 1 and 15 (at the level of the cheekbones): long (high) vs round
  (low) faces.
* :func:`fullness` — mean distance of the cheek and jaw vertices from a vertical axis
  behind the face, over the distance of the outer eye corners: heavier (high) vs thinner
  (low) faces.  Soft tissue (fat) widens and pushes forward the cheeks and jowls while the
  eye corners, on bone, hardly move — which is why the eye corners are the yardstick and
  why distance is measured from an axis behind the cheeks (lateral *and* forward bulge
  count).  A label on a vertex set rather than on a few landmarks averages over hundreds
  of vertices, so it is smooth in the coefficients.

Expression attributes (smile, frown, mouth open) need no labels: they are fixed blendshape
combinations (:func:`expression_attributes`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .attributes import Attribute, attribute_from_labels
from .geometry import inside_polygon
from .expressions import Blendshapes
from .morphable import FaceCoefficients, MorphableModel

__all__ = ["face_height", "face_width", "face_length", "cheek_jaw_region", "fullness",
           "FaceMeasures", "learn_shape_attributes", "expression_attributes",
           "EXPRESSION_ATTRIBUTES", "attribute_effects"]

# iBUG-68 ids (0-based) used below.
_MENTON, _NASION = 8, 27
_JAW_LEFT_CHEEK, _JAW_RIGHT_CHEEK = 1, 15
_EYE_OUTER = (36, 45)
_MOUTH_CORNERS = (48, 54)
_LOWER_LIDS = (40, 41, 46, 47)

EXPRESSION_ATTRIBUTES: dict[str, dict[str, float]] = {
    "smile": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0},
    "frown": {"mouthFrown_L": 1.0, "mouthFrown_R": 1.0, "browDown_L": 1.0, "browDown_R": 1.0},
    "mouth_open": {"jawOpen": 1.0},
}
"""Expression attributes as blendshape weights at strength 1 (ARKit-style names)."""


def _lm(vertices: np.ndarray, ibug68) -> np.ndarray:
    V = np.asarray(vertices, np.float64).reshape(-1, 3)
    ids = np.asarray(ibug68, np.int64).reshape(-1)
    if ids.shape[0] != 68:
        raise ValueError(f"expected the 68 iBUG landmark vertex ids, got {ids.shape[0]}")
    return V[ids]


def face_height(vertices: np.ndarray, ibug68) -> float:
    """Distance from the menton (landmark 8, chin) to the nasion (27), mm."""
    lm = _lm(vertices, ibug68)
    return float(np.linalg.norm(lm[_MENTON] - lm[_NASION]))


def face_width(vertices: np.ndarray, ibug68) -> float:
    """Distance between the jaw-contour landmarks 1 and 15 (cheekbone level), mm."""
    lm = _lm(vertices, ibug68)
    return float(np.linalg.norm(lm[_JAW_LEFT_CHEEK] - lm[_JAW_RIGHT_CHEEK]))


def face_length(vertices: np.ndarray, ibug68) -> float:
    """Face length label: ``face_height / face_width`` (unit-less; ~1 for most faces).

    Higher is a longer, narrower face; lower a rounder, wider one.
    """
    return face_height(vertices, ibug68) / face_width(vertices, ibug68)


def cheek_jaw_region(vertices: np.ndarray, ibug68, *, margin_mm: float = 3.0) -> np.ndarray:
    """Vertex ids of the cheeks and jaw, chosen once on a reference mesh (the mean).

    The vertices whose frontal projection (x, y) lies inside the jaw contour (landmarks
    0-16, closed across the top), below the lower eyelids by ``margin_mm``, lateral to the
    mouth corners by ``margin_mm`` and in front of the jaw contour's upper ends (0, 16),
    so ears, nose, lips and neck are excluded.

    Returns:
        (k,) int64 sorted vertex ids.
    """
    V = np.asarray(vertices, np.float64).reshape(-1, 3)
    lm = _lm(V, ibug68)
    mid_x = 0.5 * (lm[_EYE_OUTER[0], 0] + lm[_EYE_OUTER[1], 0])
    inside = inside_polygon(V, lm[0:17])
    below_eyes = V[:, 1] < lm[list(_LOWER_LIDS), 1].mean() - margin_mm
    mouth_half = 0.5 * abs(lm[_MOUTH_CORNERS[0], 0] - lm[_MOUTH_CORNERS[1], 0])
    lateral = np.abs(V[:, 0] - mid_x) > mouth_half + margin_mm
    front = V[:, 2] > lm[[0, 16], 2].mean()
    ids = np.nonzero(inside & below_eyes & lateral & front)[0]
    if ids.size < 10:
        raise ValueError(f"the cheek/jaw region has only {ids.size} vertices: are the landmarks right?")
    return ids


def fullness(vertices: np.ndarray, ibug68, region: np.ndarray) -> float:
    """Fullness label (unit-less): how far the cheeks and jaw bulge, relative to the eyes.

    ``mean_{v in region} sqrt((x_v - x_mid)^2 + (z_v - z_axis)^2) / |eye_36 - eye_45|``
    where ``x_mid`` is the midpoint of the outer eye corners (36, 45), ``z_axis`` the
    mean depth of the jaw contour's upper ends (landmarks 0, 16, in front of the ears) and
    ``region`` the ids from :func:`cheek_jaw_region` (fixed on the mean shape).  Heavier
    faces score higher.
    """
    V = np.asarray(vertices, np.float64).reshape(-1, 3)
    lm = _lm(V, ibug68)
    mid_x = 0.5 * (lm[_EYE_OUTER[0], 0] + lm[_EYE_OUTER[1], 0])
    z_axis = lm[[0, 16], 2].mean()
    R = V[np.asarray(region, np.int64)]
    r = np.sqrt((R[:, 0] - mid_x) ** 2 + (R[:, 2] - z_axis) ** 2)
    return float(r.mean() / np.linalg.norm(lm[_EYE_OUTER[0]] - lm[_EYE_OUTER[1]]))


@dataclass(frozen=True, eq=False)
class FaceMeasures:
    """The labels bound to one model's topology: ``m.fullness(vertices)`` etc.

    Build with :meth:`for_model`; the cheek/jaw region is fixed on the model's mean.
    """

    ibug68: np.ndarray
    region: np.ndarray

    @staticmethod
    def for_model(model: MorphableModel) -> "FaceMeasures":
        if not model.has_ibug68:
            raise ValueError("measuring faces needs a model with the 68 iBUG landmarks")
        mean = model.shape.mean.reshape(-1, 3)
        return FaceMeasures(model.ibug68, cheek_jaw_region(mean, model.ibug68))

    def fullness(self, vertices: np.ndarray) -> float:
        return fullness(vertices, self.ibug68, self.region)

    def face_length(self, vertices: np.ndarray) -> float:
        return face_length(vertices, self.ibug68)

    def labels(self, vertices: np.ndarray) -> dict[str, float]:
        """All labels of one mesh: ``{"fullness": ..., "face_length": ...}``."""
        return {"fullness": self.fullness(vertices), "face_length": self.face_length(vertices)}


SHAPE_LABELS = ("fullness", "face_length")

_DESCRIPTIONS = {
    "fullness": ("heavier (+) vs thinner (-) face: regression direction of the fullness label "
                 "(mean distance of the cheek/jaw vertices from a vertical axis behind the face, "
                 "over the outer-eye-corner distance; mitsuface.model.measure.fullness) over "
                 "{n} faces sampled from the model's shape prior"),
    "face_length": ("longer (+) vs rounder (-) face: regression direction of the face-length label "
                    "(menton-nasion height over the width between jaw landmarks 1 and 15; "
                    "mitsuface.model.measure.face_length) over {n} faces sampled from the "
                    "model's shape prior"),
}


def learn_shape_attributes(model: MorphableModel, rng: np.random.Generator, n_samples: int = 500,
                           *, progress: Callable[[str, float], None] | None = None) -> tuple[Attribute, ...]:
    """Learn "fullness" and "face_length" from faces sampled from the model's shape prior.

    The faces' coefficients c_i ~ N(0, I) are labelled by measuring their meshes; the
    direction is :func:`attribute_from_labels`'s regression (paper: ΔS = Σ μ_i (S_i − S̄)),
    so strength 1 moves the expected label by one standard deviation of the sample.
    Colour and expressions are untouched (empty directions).
    """
    measures = FaceMeasures.for_model(model)
    report = progress or (lambda stage, frac: None)
    k = model.shape.n_components
    C = rng.standard_normal((n_samples, k)).astype(np.float32)
    labels = {name: np.zeros(n_samples) for name in SHAPE_LABELS}
    mean = model.shape.mean
    B = model.shape.scaled_basis
    for i in range(n_samples):
        V = (mean + B @ C[i]).reshape(-1, 3)
        lab = measures.labels(V)
        for name in SHAPE_LABELS:
            labels[name][i] = lab[name]
        if (i + 1) % 100 == 0:
            report("labels", (i + 1) / n_samples)
    out = []
    for name in SHAPE_LABELS:
        a = attribute_from_labels(name, labels[name], C, description=_DESCRIPTIONS[name].format(n=n_samples))
        out.append(a)
    return tuple(out)


def expression_attributes(model: MorphableModel) -> tuple[Attribute, ...]:
    """The expression attributes of :data:`EXPRESSION_ATTRIBUTES` the model's blendshapes have."""
    ex = model.expressions
    if not isinstance(ex, Blendshapes):
        return ()
    out = []
    for name, weights in EXPRESSION_ATTRIBUTES.items():
        if not all(n in ex.names for n in weights):
            continue
        w = ex.weights(**weights)
        desc = " + ".join(f"{v:g} {n}" for n, v in weights.items())
        out.append(Attribute(name, np.zeros(0, np.float32), np.zeros(0, np.float32), w,
                             f"{name.replace('_', ' ')}: blendshape weights {desc} at strength 1",
                             "blendshape weight (1 = the full expression)"))
    return tuple(out)


def attribute_effects(model: MorphableModel, strength: float = 2.0, *, keep_others: bool = True,
                      faces: list[FaceCoefficients] | None = None) -> dict[str, dict[str, float]]:
    """How much each shape attribute moves every label, in standard deviations of the label.

    For each attribute with a shape direction, applies ``strength`` (via
    :func:`~mitsuface.model.synthesis.apply_attribute`) to each face (default: the
    average) and reports the mean change of each label divided by the label's standard
    deviation under the shape prior (measured on 200 seeded prior samples).

    Returns:
        ``{attribute: {label: change_in_label_stds}}``.
    """
    from .synthesis import apply_attribute

    measures = FaceMeasures.for_model(model)
    rng = np.random.default_rng(12345)
    C = rng.standard_normal((200, model.shape.n_components)).astype(np.float32)
    samples = [measures.labels(model.shape.instance(c).reshape(-1, 3)) for c in C]
    label_std = {n: float(np.std([s[n] for s in samples])) for n in SHAPE_LABELS}
    faces = faces or [model.mean_coefficients()]
    out: dict[str, dict[str, float]] = {}
    for a in model.attributes:
        if a.shape.size == 0 or not np.any(a.shape):
            continue
        changes = {n: 0.0 for n in SHAPE_LABELS}
        for c in faces:
            before = measures.labels(model.vertices(c))
            after = measures.labels(model.vertices(apply_attribute(model, c, a.name, strength, keep_others)))
            for n in SHAPE_LABELS:
                changes[n] += (after[n] - before[n]) / label_std[n] / len(faces)
        out[a.name] = changes
    return out
