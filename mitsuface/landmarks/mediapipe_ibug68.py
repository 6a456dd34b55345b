"""MediaPipe FaceLandmarker's 478 mesh points -> the 68 iBUG points.

Each iBUG point is a fixed *affine* combination of a few nearby MediaPipe points:
``ibug[i] = sum_k w[i, k] * mp[idx[i, k]]`` with ``sum_k w[i, k] = 1`` (so the map commutes
with any similarity or affine transform of the image: it does not depend on the face's
position, size or in-plane rotation).  The indices and weights are stored in
``mitsuface/data/mediapipe_ibug68.json`` and were *derived*, not hand-copied, by
``scripts/derive_mediapipe_ibug68.py``: the default model's faces, rendered by Mitsuba at
many identities, expressions, poses and lights, with the model's own iBUG vertices
projected as ground truth, MediaPipe run on each render, and the weights fitted by
(non-negative, sum-to-one) least squares over the renders.  See that script for the
derivation and the file's ``fit`` block for its residuals.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

__all__ = ["MAPPING_FILE", "MAPPING_FORMAT", "N_MEDIAPIPE", "LandmarkMapping", "load_mapping",
           "default_mapping"]

MAPPING_FILE = "mediapipe_ibug68.json"
MAPPING_FORMAT = "mitsuface.mediapipe_ibug68"
MAPPING_VERSION = 1
N_MEDIAPIPE = 478
"""MediaPipe FaceLandmarker (Face Mesh V2): 468 mesh points + 2 x 5 iris points."""


@dataclass(frozen=True)
class LandmarkMapping:
    """A sparse affine map from 478 MediaPipe points to 68 iBUG points.

    Attributes:
        indices: (68, K) int MediaPipe point ids.
        weights: (68, K) float64, each row summing to 1.
        metadata: the file's other fields (source, derivation residuals, ...).
    """

    indices: np.ndarray
    weights: np.ndarray
    metadata: dict

    def __post_init__(self) -> None:
        idx = np.array(self.indices, dtype=np.int64)
        w = np.array(self.weights, dtype=np.float64)
        if idx.ndim != 2 or idx.shape[0] != 68 or w.shape != idx.shape:
            raise ValueError(f"mapping must be (68, K) indices and weights, got {idx.shape} and {w.shape}")
        if idx.min() < 0 or idx.max() >= N_MEDIAPIPE:
            raise ValueError(f"mapping indices must lie in [0, {N_MEDIAPIPE}), got {idx.min()}..{idx.max()}")
        if not np.all(np.isfinite(w)) or np.abs(w.sum(axis=1) - 1.0).max() > 1e-6:
            raise ValueError("mapping weights must be finite and each row must sum to 1")
        idx.setflags(write=False)
        w.setflags(write=False)
        object.__setattr__(self, "indices", idx)
        object.__setattr__(self, "weights", w)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(478, 2 or 3) MediaPipe points -> (68, same) iBUG points."""
        p = np.asarray(points, np.float64)
        if p.ndim != 2 or p.shape[0] != N_MEDIAPIPE:
            raise ValueError(f"expected ({N_MEDIAPIPE}, d) MediaPipe points, got {p.shape}")
        return np.einsum("ik,ikd->id", self.weights, p[self.indices])

    def to_dict(self) -> dict:
        d = dict(self.metadata)
        d.update({"format": MAPPING_FORMAT, "format_version": MAPPING_VERSION,
                  "n_mediapipe_points": N_MEDIAPIPE,
                  "indices": self.indices.tolist(),
                  "weights": [[round(float(x), 6) for x in row] for row in self.weights]})
        return d


def load_mapping(path: str | Path) -> LandmarkMapping:
    """Read a mapping file (see :data:`MAPPING_FORMAT`)."""
    from ..io.errors import InputFileError

    path = Path(path)
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise InputFileError(path, "a MediaPipe -> iBUG-68 mapping (JSON)", str(e)) from None
    if d.get("format") != MAPPING_FORMAT or d.get("format_version") != MAPPING_VERSION:
        raise InputFileError(path, f"format {MAPPING_FORMAT} version {MAPPING_VERSION}",
                             f"format {d.get('format')!r} version {d.get('format_version')!r}")
    meta = {k: v for k, v in d.items() if k not in ("indices", "weights")}
    w = np.asarray(d["weights"], np.float64)
    w = w / w.sum(axis=1, keepdims=True)          # undo the 6-decimal rounding of the file
    try:
        return LandmarkMapping(np.asarray(d["indices"]), w, meta)
    except ValueError as e:
        raise InputFileError(path, "a valid (68, K) mapping", str(e)) from None


@lru_cache(maxsize=1)
def default_mapping() -> LandmarkMapping:
    """The mapping shipped in ``mitsuface/data``."""
    from ..data import data_path

    return load_mapping(data_path(MAPPING_FILE))
