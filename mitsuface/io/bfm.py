"""Basel Face Model readers: BFM 2009 (``01_MorphableModel.mat``) and BFM 2017/2019 (``.h5``).

The Basel Face Model is distributed by the University of Basel under its own licence; it
may not be redistributed, so mitsuface never ships it: users point these readers at
their own copy.  Both readers need the optional dependencies ``scipy`` and ``h5py``
(``pip install mitsuface[bfm]``).

**BFM 2009** (MATLAB v5 file, or v7.3/HDF5 read with h5py):
``shapeMU`` (3n, 1) in micrometres, ``shapePC`` (3n, k) orthonormal, ``shapeEV`` (k, 1)
standard deviations (micrometres); ``texMU``/``texPC``/``texEV`` likewise for RGB in
0..255; ``tl`` (F, 3) 1-based triangles; optionally ``segbin`` (n, 4) binary masks of the
four segments (nose, eyes, mouth, rest — the order of the BFM's
``script_gen_random_head.m``).  Lengths are converted to mm.

**BFM 2017 / 2019** (statismo HDF5): groups ``shape``, ``color`` and ``expression``, each
with ``model/mean`` (3n,), ``model/pcaBasis`` (3n, k) orthonormal and
``model/pcaVariance`` (k,) variances; ``shape/representer/points`` (3, n) and
``shape/representer/cells`` (3, F) 0-based triangles.  Units are mm, colours 0..1.  The
expression model becomes a zero-mean :class:`PcaModel`; its (small) mean deformation is
added to the shape mean, so that every face is the same as in scalismo-faces
(shape instance + expression instance).

**Colour.**  mitsuface models linear RGB albedo, the BFM stores display-referred colour
(8-bit values in 2009, 0..1 in 2017/2019), which we treat as sRGB-encoded.  The mean is
decoded exactly with colour-science's ``cctf_decoding(x, 'sRGB')``.  The PCA cannot stay
exactly linear under that non-linear map, so we linearise it at the mean (first order):
with J = diag(d decode / dx at the mean), the linear-space deviations are
``J @ basis @ diag(std)``, which we re-orthonormalise by an SVD into a new orthonormal
basis and standard deviations.  This is exact for small deviations and errs by the
curvature of the sRGB curve for large ones (for example sRGB 0.5 ± 0.1 decodes to
0.214 -0.081/+0.105, the linearisation gives ± 0.093).  The SVD rotates the
colour coefficients, so BFM colour coefficients from other software do not carry over
(shape coefficients do).

Triangles are re-oriented to be counter-clockwise seen from outside (the BFM 2009 ``tl``
is clockwise); ``metadata["notes"]`` records it.  Axes are the BFM's own (x to the
subject's left, y up, z towards the viewer), which match mitsuface's.
"""
from __future__ import annotations

import importlib
import json
from pathlib import Path

import numpy as np

from ..model.morphable import MorphableModel
from ..model.pca import PcaModel
from ..model.segments import Segmentation
from .errors import InputFileError
from .image import srgb_decode
from .mesh import orient_outward

__all__ = ["load_bfm2009", "load_bfm_h5", "linearise_srgb_pca", "BFM_LICENCE", "BFM2009_SEGMENTS"]

BFM_LICENCE = "Basel Face Model: see its licence; not redistributable"
BFM2009_SEGMENTS = ("nose", "eyes", "mouth", "rest")
"""Names given to the four ``segbin`` columns, in order."""

_SEGMENT_SMOOTHING_ROUNDS = 8
"""Rounds of neighbour averaging applied to the binary BFM segments so that segmented
faces blend across a few rings of vertices instead of showing a seam."""


def _need(module: str):
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ImportError(f"reading Basel Face Model files needs {module}: pip install 'mitsuface[bfm]'") from None


# ------------------------------------------------------------------ colour
def linearise_srgb_pca(mean_encoded, basis, std, *, scale: float = 1.0) -> PcaModel:
    """A PCA of sRGB-encoded colours -> the first-order PCA of linear colours.

    Args:
        mean_encoded: (dim,) mean colour vector in stored units (``value / scale`` in [0, 1]).
        basis: (dim, k) orthonormal basis; std: (k,) standard deviations, stored units.
        scale: 255 for 8-bit values, 1 for 0..1.
    Returns:
        PcaModel with the decoded mean and the re-orthonormalised basis of
        ``J @ basis @ diag(std)`` (J the derivative of the sRGB decoding at the mean).
    """
    x = np.asarray(mean_encoded, np.float64).reshape(-1) / scale
    B = np.asarray(basis, np.float64)
    s = np.asarray(std, np.float64).reshape(-1)
    lin_mean = srgb_decode(x).astype(np.float64)
    h = 1e-4
    J = (srgb_decode(x + h).astype(np.float64) - srgb_decode(x - h).astype(np.float64)) / (2 * h) / scale
    k = B.shape[1]
    if k == 0:
        return PcaModel(lin_mean, B.astype(np.float32), s.astype(np.float32))
    M = (J[:, None] * B) * s[None, :]
    del B  # the full BFM colour basis is ~250 MB in float64: keep at most two copies alive
    q, r = np.linalg.qr(M)
    del M
    u, sv, _ = np.linalg.svd(r)
    U = q @ u
    idx = np.argmax(np.abs(U), axis=0)
    signs = np.sign(U[idx, np.arange(k)])
    signs[signs == 0] = 1
    return PcaModel(lin_mean.astype(np.float32), (U * signs[None, :]).astype(np.float32), sv.astype(np.float32))


# ------------------------------------------------------------------ helpers
def _soft_segments(masks: np.ndarray, triangles: np.ndarray, names, rounds: int) -> Segmentation:
    """Binary (n, s) masks -> smooth Segmentation whose weights sum to 1 per vertex."""
    W = np.asarray(masks, np.float64).T.copy()  # (s, n)
    n = W.shape[1]
    empty = W.sum(axis=0) == 0
    W[-1, empty] = 1.0  # uncovered vertices belong to the last segment (the rest)
    W /= W.sum(axis=0, keepdims=True)
    if rounds > 0 and triangles.size:
        T = triangles.astype(np.int64)
        src = np.concatenate([T[:, 0], T[:, 1], T[:, 2], T[:, 1], T[:, 2], T[:, 0]])
        dst = np.concatenate([T[:, 1], T[:, 2], T[:, 0], T[:, 0], T[:, 1], T[:, 2]])
        deg = np.bincount(dst, minlength=n).astype(np.float64) + 1.0
        for _ in range(rounds):
            acc = W.copy()
            for i in range(W.shape[0]):
                acc[i] += np.bincount(dst, weights=W[i, src], minlength=n)
            W = acc / deg[None, :]
    W /= W.sum(axis=0, keepdims=True)
    return Segmentation(tuple(names), W.astype(np.float32))


def _check_orthonormal(path: Path, basis: np.ndarray, what: str) -> None:
    if basis.shape[1] == 0:
        return
    norms = np.linalg.norm(basis.astype(np.float64), axis=0)
    if np.abs(norms - 1).max() > 1e-2:
        raise InputFileError(path, f"an orthonormal {what} basis (unit columns)",
                             f"column norms {norms.min():.4g}..{norms.max():.4g}")


# ------------------------------------------------------------------ BFM 2009
_BFM2009_KEYS = ("shapeMU", "shapePC", "shapeEV", "texMU", "texPC", "texEV", "tl")


def _read_mat(path: Path) -> dict[str, np.ndarray]:
    """Variables of a MATLAB file: v5 via scipy, v7.3 (HDF5) via h5py (transposed back)."""
    sio = _need("scipy.io")
    try:
        raw = sio.loadmat(str(path))
        return {k: np.asarray(v) for k, v in raw.items() if not k.startswith("__")}
    except NotImplementedError:
        pass  # MATLAB v7.3: HDF5
    except (ValueError, TypeError, OSError) as e:
        raise InputFileError(path, "a MATLAB .mat file (BFM 2009 01_MorphableModel.mat)",
                             f"unreadable data ({e})") from None
    h5py = _need("h5py")
    try:
        with h5py.File(path, "r") as f:
            # MATLAB writes column-major arrays: h5py sees them transposed
            return {k: np.asarray(f[k][()]).T for k in f.keys() if isinstance(f[k], h5py.Dataset)}
    except OSError as e:
        raise InputFileError(path, "a MATLAB .mat file (v5 or v7.3)", f"unreadable data ({e})") from None


def load_bfm2009(path) -> MorphableModel:
    """Read the BFM 2009 ``01_MorphableModel.mat``.

    Returns:
        The model with shape in mm (micrometres / 1000), a linearised colour model (see
        the module docstring), outward-wound triangles and, when the file has
        ``segbin``, a smoothed four-part segmentation.  No landmarks (the BFM's
        Farkas/MPEG4 points are separate files).
    Raises:
        InputFileError: missing file, missing variables, inconsistent sizes.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "the BFM 2009 01_MorphableModel.mat", "no such file")
    v = _read_mat(path)
    missing = [k for k in _BFM2009_KEYS if k not in v]
    if missing:
        raise InputFileError(path, f"BFM 2009 variables {', '.join(_BFM2009_KEYS)}",
                             f"{missing} missing (variables: {', '.join(sorted(v)[:10]) or 'none'})")
    mu = v["shapeMU"].astype(np.float64).reshape(-1)
    dim = mu.shape[0]
    if dim == 0 or dim % 3:
        raise InputFileError(path, "shapeMU of 3n values", f"{dim} values")
    n = dim // 3
    pc = np.asarray(v["shapePC"], np.float32)
    ev = v["shapeEV"].astype(np.float64).reshape(-1)
    if pc.ndim != 2 or pc.shape != (dim, ev.shape[0]):
        raise InputFileError(path, f"shapePC of shape ({dim}, {ev.shape[0]})", f"{pc.shape}")
    tmu = v["texMU"].astype(np.float64).reshape(-1)
    tpc = np.asarray(v["texPC"], np.float32)
    tev = v["texEV"].astype(np.float64).reshape(-1)
    if tmu.shape[0] != dim or tpc.shape != (dim, tev.shape[0]):
        raise InputFileError(path, f"texMU ({dim},) and texPC ({dim}, {tev.shape[0]})",
                             f"{tmu.shape} and {tpc.shape}")
    tl = np.asarray(v["tl"])
    if tl.ndim != 2 or 3 not in tl.shape:
        raise InputFileError(path, "tl of shape (F, 3)", f"{tl.shape}")
    if tl.shape[1] != 3:
        tl = tl.T
    tl = tl.astype(np.int64) - 1
    if tl.min() < 0 or tl.max() >= n:
        raise InputFileError(path, f"1-based triangle indices in [1, {n}]", f"{tl.min() + 1}..{tl.max() + 1}")
    if np.any(ev < 0) or np.any(tev < 0):
        raise InputFileError(path, "non-negative standard deviations (shapeEV, texEV)", "negative values")
    _check_orthonormal(path, pc, "shapePC")
    _check_orthonormal(path, tpc, "texPC")
    shape = PcaModel((mu / 1000.0).astype(np.float32), pc, (ev / 1000.0).astype(np.float32))
    color = linearise_srgb_pca(tmu, tpc, tev, scale=255.0)
    tris, flipped = orient_outward(shape.mean.reshape(-1, 3), tl)
    segments = None
    if "segbin" in v:
        sb = np.asarray(v["segbin"])
        if sb.ndim == 2 and sb.shape[1] != n and sb.shape[0] == n:
            pass
        elif sb.ndim == 2 and sb.shape[1] == n:
            sb = sb.T
        else:
            raise InputFileError(path, f"segbin of shape ({n}, 4)", f"{sb.shape}")
        names = BFM2009_SEGMENTS if sb.shape[1] == 4 else tuple(f"segment{i}" for i in range(sb.shape[1]))
        segments = _soft_segments(sb > 0, tris, names, _SEGMENT_SMOOTHING_ROUNDS)
    notes = ["shape converted from micrometres to mm"]
    if flipped:
        notes.append("triangle winding reversed to face outwards")
    metadata = {
        "name": "bfm2009",
        "units": "mm",
        "licence": BFM_LICENCE,
        "provenance": f"Basel Face Model 2009 ({path.name}), Paysan et al. 2009",
        "color_model": ("BFM 8-bit colour treated as sRGB: mean decoded to linear, PCA linearised "
                        "at the mean and re-orthonormalised (coefficients rotated)"),
        "notes": "; ".join(notes),
    }
    if segments is not None:
        metadata["segments"] = (f"segbin columns named {list(segments.names)}, smoothed by "
                                f"{_SEGMENT_SMOOTHING_ROUNDS} rounds of neighbour averaging")
    return MorphableModel(shape=shape, color=color, triangles=tris, segments=segments, metadata=metadata)


# ------------------------------------------------------------------ BFM 2017/2019
def _h5_pca(path: Path, f, group: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    try:
        g = f[group]["model"]
        mean = np.asarray(g["mean"][()], np.float64).reshape(-1)
        basis = np.asarray(g["pcaBasis"][()], np.float32)
        var = np.asarray(g["pcaVariance"][()], np.float64).reshape(-1)
    except KeyError as e:
        raise InputFileError(path, f"a BFM 2017/2019 statismo file with {group}/model/mean, pcaBasis "
                             "and pcaVariance", f"{e} missing") from None
    if basis.ndim != 2:
        raise InputFileError(path, f"{group}/model/pcaBasis of shape (3n, k)", f"{basis.shape}")
    if basis.shape[0] != mean.shape[0] and basis.shape[1] == mean.shape[0]:
        basis = basis.T
    if basis.shape != (mean.shape[0], var.shape[0]):
        raise InputFileError(path, f"{group}/model/pcaBasis of shape ({mean.shape[0]}, {var.shape[0]})",
                             f"{basis.shape}")
    if np.any(~np.isfinite(var)) or np.any(var < -1e-9):
        raise InputFileError(path, f"non-negative {group}/model/pcaVariance", "negative or NaN values")
    _check_orthonormal(path, basis, f"{group}/model/pcaBasis")
    return mean, basis, np.sqrt(np.clip(var, 0.0, None))


def _h5_landmarks(f, mean: np.ndarray) -> tuple[tuple[str, ...], np.ndarray]:
    """Landmarks from ``metadata/landmarks/json`` (BFM 2017), snapped to the nearest vertex."""
    try:
        raw = f["metadata"]["landmarks"]["json"][()]
    except (KeyError, TypeError):
        return (), np.zeros(0, np.int32)
    try:
        if isinstance(raw, np.ndarray):
            raw = raw.reshape(-1)[0] if raw.size == 1 else raw.tobytes()
        text = raw.decode("utf-8") if isinstance(raw, bytes) else str(raw)
        items = json.loads(text)
        names = [str(it["id"]) for it in items]
        pts = np.array([it["coordinates"] for it in items], np.float64).reshape(-1, 3)
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        return (), np.zeros(0, np.int32)
    V = mean.reshape(-1, 3)
    ids = np.array([int(np.argmin(np.sum((V - p) ** 2, axis=1))) for p in pts], np.int32)
    if len(set(names)) != len(names):
        return (), np.zeros(0, np.int32)
    return tuple(names), ids


def _h5_triangles(path: Path, f, n: int) -> np.ndarray:
    """(F, 3) int64 0-based triangles of ``shape/representer/cells``, checked against ``n`` points."""
    try:
        cells = np.asarray(f["shape"]["representer"]["cells"][()])
    except KeyError:
        raise InputFileError(path, "shape/representer/cells (3, F) triangles", "none") from None
    if cells.ndim != 2 or 3 not in cells.shape:
        raise InputFileError(path, "shape/representer/cells of shape (3, F)", f"{cells.shape}")
    tri = (cells.T if cells.shape[0] == 3 else cells).astype(np.int64)
    if tri.min() < 0 or tri.max() >= n:
        raise InputFileError(path, f"0-based triangle indices in [0, {n})", f"{tri.min()}..{tri.max()}")
    if "representer" in f["shape"] and "points" in f["shape"]["representer"]:
        pts = f["shape"]["representer"]["points"]
        if n not in pts.shape:
            raise InputFileError(path, f"shape/representer/points of {n} points", f"shape {pts.shape}")
    return tri


def _h5_colour(path: Path, f, dim: int) -> tuple[PcaModel, str]:
    """The linearised colour model (a constant albedo without one in the file) and its note."""
    if "color" in f and "model" in f["color"]:
        c_mean, c_basis, c_std = _h5_pca(path, f, "color")
        if c_mean.shape[0] != dim:
            raise InputFileError(path, f"color/model/mean of {dim} values", f"{c_mean.shape[0]}")
        return (linearise_srgb_pca(c_mean, c_basis, c_std, scale=1.0),
                "BFM colour (0..1) treated as sRGB: mean decoded to linear, PCA linearised at "
                "the mean and re-orthonormalised (coefficients rotated)")
    return (PcaModel(np.full(dim, 0.3, np.float32), np.zeros((dim, 0), np.float32), np.zeros(0, np.float32)),
            "none in the file: constant linear albedo 0.3, zero components")


def load_bfm_h5(path) -> MorphableModel:
    """Read a BFM 2017 or 2019 statismo ``.h5`` file.

    Returns:
        The model (mm), a linearised colour model (see the module docstring), the
        expression PCA with zero mean (its mean added to the shape mean), and the
        file's named landmarks snapped to vertices when ``metadata/landmarks/json``
        exists (BFM names, not iBUG).
    Raises:
        InputFileError: missing file, not HDF5, no ``shape/model``, inconsistent sizes.
    """
    h5py = _need("h5py")
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "a BFM 2017/2019 .h5 file", "no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise InputFileError(path, "a BFM 2017/2019 .h5 (HDF5) file", f"not HDF5 ({e})") from None
    with f:
        if "shape" not in f or "model" not in f["shape"]:
            raise InputFileError(path, "a BFM 2017/2019 statismo file with a shape/model group",
                                 f"top-level groups {sorted(f.keys())}")
        s_mean, s_basis, s_std = _h5_pca(path, f, "shape")
        dim = s_mean.shape[0]
        if dim == 0 or dim % 3:
            raise InputFileError(path, "shape/model/mean of 3n values", f"{dim}")
        tri = _h5_triangles(path, f, dim // 3)
        color, color_note = _h5_colour(path, f, dim)
        expressions = None
        expr_mean_mm = 0.0
        if "expression" in f and "model" in f["expression"]:
            e_mean, e_basis, e_std = _h5_pca(path, f, "expression")
            if e_mean.shape[0] != dim:
                raise InputFileError(path, f"expression/model/mean of {dim} values", f"{e_mean.shape[0]}")
            expr_mean_mm = float(np.abs(e_mean).max()) if e_mean.size else 0.0
            s_mean = s_mean + e_mean
            expressions = PcaModel(np.zeros(dim, np.float32), e_basis, e_std.astype(np.float32))
        names, lms = _h5_landmarks(f, s_mean)
        version = "2019" if "2019" in path.name else ("2017" if "2017" in path.name else "2017/2019")
    shape = PcaModel(s_mean.astype(np.float32), s_basis, s_std.astype(np.float32))
    tris, flipped = orient_outward(shape.mean.reshape(-1, 3), tri)
    notes = []
    if expressions is not None:
        notes.append(f"expression mean (max |.| {expr_mean_mm:.3g} mm) added to the shape mean")
    if flipped:
        notes.append("triangle winding reversed to face outwards")
    metadata = {
        "name": f"bfm{version.replace('/', '-')}-{path.stem}",
        "units": "mm",
        "licence": BFM_LICENCE,
        "provenance": f"Basel Face Model {version} ({path.name}), statismo HDF5",
        "color_model": color_note,
    }
    if notes:
        metadata["notes"] = "; ".join(notes)
    if names:
        metadata["landmarks"] = "from metadata/landmarks/json, snapped to the nearest vertex of the mean"
    return MorphableModel(shape=shape, color=color, triangles=tris, expressions=expressions,
                          landmark_names=names, landmark_vertices=lms, metadata=metadata)
