"""Synthetic scans with known correspondence, for testing registration and bootstrapping.

A face of a model is "scanned" the way the paper's Cyberware scanner saw faces: sampled
on a cylindrical (h, phi) grid (:mod:`mitsuface.scans.cylinder`), so the scan has its own
vertex count, order (shuffled) and triangles; radius noise is added, and the scan is put
in a random frame by a similarity.  The truth (the face's vertices in the scan's frame) is
returned with it, so a registration can be scored vertex by vertex.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..io.scan import Scan
from ..io.exemplars import cylinder_to_mesh
from ..model.morphable import FaceCoefficients, MorphableModel
from ..model.rigid import Similarity
from ..params import rotation_matrix
from .cylinder import CylinderGrid, cylindrical_map

__all__ = ["SyntheticScan", "synthetic_scan", "scan_grid"]


@dataclass(frozen=True, eq=False)
class SyntheticScan:
    """A synthetic scan and its truth.

    Attributes:
        scan: :class:`mitsuface.io.scan.Scan` in its own frame.
        landmarks: (68, 3) noisy landmarks in the scan frame.
        truth: (n, 3) the generating face's vertices in the scan frame (model order).
        coefficients: the generating coefficients.  to_scan: model frame -> scan frame.
    """

    scan: object
    landmarks: np.ndarray
    truth: np.ndarray
    coefficients: FaceCoefficients
    to_scan: Similarity


def scan_grid(model: MorphableModel, rows: int = 160, cols: int = 180) -> CylinderGrid:
    """A grid over the model's face region: its height range and phi in [-1.5, 1.5] rad."""
    y = model.shape.mean.reshape(-1, 3)[:, 1]
    return CylinderGrid(float(y.min()) - 5.0, float(y.max()) + 5.0, -1.5, 1.5, rows, cols)


def _rotation(rng, max_deg: float) -> np.ndarray:
    a = np.deg2rad(rng.uniform(-max_deg, max_deg, 3))
    return rotation_matrix(*a)


def synthetic_scan(model: MorphableModel, coefficients: FaceCoefficients, rng: np.random.Generator, *,
                   grid: CylinderGrid | None = None, noise_mm: float = 0.2, landmark_noise_mm: float = 1.0,
                   max_rotation_deg: float = 20.0, scale: float = 1.0) -> SyntheticScan:
    """Scan a model face on a cylindrical grid, shuffle, add noise, move to a random frame.

    Args:
        noise_mm: std of the Gaussian noise added to the radius of every sample.
        landmark_noise_mm: std of the noise added to each landmark coordinate.
        scale: scan units per mm (e.g. 0.001 for a scan in metres).
    """
    grid = grid or scan_grid(model)
    V = model.vertices(coefficients).astype(np.float64)
    C = model.colors(coefficients)
    cm = cylindrical_map(V, model.triangles, grid, C)
    radius = cm.radius + rng.normal(0.0, noise_mm, cm.radius.shape)
    rgb = np.clip(np.nan_to_num(cm.rgb), 0, 1)
    mesh = cylinder_to_mesh(radius, rgb, grid.h, grid.phi, missing="drop")
    order = rng.permutation(mesh.n_vertices)
    inv = np.argsort(order)
    SV = mesh.vertices.astype(np.float64)[order]
    SC = mesh.colors[order]
    ST = inv[mesh.triangles]
    sim = Similarity(scale, _rotation(rng, max_rotation_deg), rng.uniform(-200, 200, 3) * scale)
    lm = V[model.ibug68] + rng.normal(0.0, landmark_noise_mm, (68, 3))
    scan = Scan(sim.apply(SV), ST.astype(np.int32), SC.astype(np.float32), source="synthetic")
    return SyntheticScan(scan, sim.apply(lm), sim.apply(V), coefficients, sim)
