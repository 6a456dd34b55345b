"""eos (Surrey Face Model) files: cereal binary morphable model, blendshapes, landmark mapping.

The model file (e.g. ``sfm_shape_3448.bin``, eos ``MorphableModel`` class version 1) is
a little-endian cereal binary archive:

==========================  ======================================================
``uint32``                  class version (1)
shape ``PcaModel``          mean, orthonormal basis, eigenvalues, triangle list
colour ``PcaModel``         the same (all empty for the SFM: no colour model)
texture coordinates         ``uint64 n``, then n x 2 ``float64`` (u, v), v *down*
==========================  ======================================================

where each matrix is ``int32 rows, int32 cols, float32[rows * cols]`` column-major, and
a triangle list is ``uint64 n`` then n x 3 ``int32`` (0-based vertex ids).  The
eigenvalues are *variances* (eos rescales its basis by their square roots), so the
standard deviations are ``sqrt(eigenvalues)``.  Units are millimetres.  Later class
versions (expression models, landmark definitions, UV triangles) are not read.

The blendshapes file is a cereal ``vector<Blendshape>``: ``uint64 n``, then per item a
string (``uint64 length`` + bytes) and a (3n, 1) matrix as above, the displacement of a
full expression (weight 1).

The landmark mapping (``ibug_to_sfm.txt``) is TOML: ``[landmark_mappings]`` maps the
1-based iBUG number to a 0-based model vertex id; iBUG number k becomes the landmark
``ibug{k-1:02d}`` (mitsuface's 0-based iBUG names).  Numbers without a mapping (the SFM
lacks the jaw contour and the inner mouth corners) are simply absent.
"""
from __future__ import annotations

import struct
import tomllib
from pathlib import Path

import numpy as np

from ..model.albedo import DEFAULT_SKIN_ALBEDO
from ..model.expressions import Blendshapes
from ..model.morphable import IBUG68_NAMES, MorphableModel
from ..model.pca import PcaModel
from .errors import InputFileError
from .mesh import orient_outward

__all__ = ["load_eos", "read_eos_blendshapes", "read_eos_landmark_mapping"]


_MAX_DIM = 1 << 28  # refuse absurd sizes before allocating (damaged headers)


class _Reader:
    """A bounds-checked little-endian cursor over a cereal binary archive."""

    def __init__(self, path: Path, data: bytes, what: str):
        self.path, self.data, self.pos, self.what = path, data, 0, what

    def _need(self, n: int, field: str) -> None:
        if self.pos + n > len(self.data):
            raise InputFileError(self.path, f"{self.what}: {n} more bytes for {field} at byte {self.pos}",
                                 f"the end of the file ({len(self.data)} bytes): truncated or not an eos file")

    def u32(self, field: str) -> int:
        self._need(4, field)
        v = struct.unpack_from("<I", self.data, self.pos)[0]
        self.pos += 4
        return v

    def u64(self, field: str) -> int:
        self._need(8, field)
        v = struct.unpack_from("<Q", self.data, self.pos)[0]
        self.pos += 8
        return v

    def array(self, dtype: str, count: int, field: str) -> np.ndarray:
        if count < 0 or count > _MAX_DIM:
            raise InputFileError(self.path, f"{self.what}: a plausible size for {field}",
                                 f"{count} elements (damaged file?)")
        size = np.dtype(dtype).itemsize * count
        self._need(size, field)
        a = np.frombuffer(self.data, dtype, count, self.pos).copy()
        self.pos += size
        return a

    def matrix(self, field: str) -> np.ndarray:
        self._need(8, field)
        rows, cols = struct.unpack_from("<ii", self.data, self.pos)
        self.pos += 8
        if rows < 0 or cols < 0 or rows * cols > _MAX_DIM:
            raise InputFileError(self.path, f"{self.what}: a matrix header (rows, cols) for {field}",
                                 f"rows={rows}, cols={cols} at byte {self.pos - 8}")
        a = self.array("<f4", rows * cols, field)
        return a.reshape(cols, rows).T  # column-major

    def string(self, field: str) -> str:
        n = self.u64(field + " length")
        if n > 4096:
            raise InputFileError(self.path, f"{self.what}: a short name for {field}", f"a length of {n} bytes")
        b = self.array("u1", n, field).tobytes()
        try:
            return b.decode("utf-8")
        except UnicodeDecodeError:
            raise InputFileError(self.path, f"{self.what}: a UTF-8 name for {field}", repr(b[:20])) from None

    def triangles(self, field: str) -> np.ndarray:
        n = self.u64(field + " count")
        return self.array("<i4", 3 * n, field).reshape(-1, 3)


def _read_pca(r: _Reader, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    mean = r.matrix(f"the {name} mean")
    basis = r.matrix(f"the {name} basis")
    ev = r.matrix(f"the {name} eigenvalues")
    tris = r.triangles(f"the {name} triangle list")
    dim = mean.shape[0]
    if mean.size and mean.shape[1] != 1:
        raise InputFileError(r.path, f"a ({dim}, 1) {name} mean", f"shape {mean.shape}")
    k = ev.shape[0] if ev.size else 0
    if mean.size and (basis.shape[0] != dim or basis.shape[1] != k):
        raise InputFileError(r.path, f"a ({dim}, {k}) {name} basis for {k} eigenvalues",
                             f"shape {basis.shape}")
    if not mean.size:
        return np.zeros(0, np.float32), np.zeros((0, 0), np.float32), np.zeros(0, np.float32), tris
    return mean.reshape(-1), basis, ev.reshape(-1), tris


def load_eos(path, blendshapes=None, landmark_mapping=None) -> MorphableModel:
    """Read an eos / Surrey Face Model into a :class:`MorphableModel`.

    Args:
        path: the cereal binary model (e.g. ``sfm_shape_3448.bin``).
        blendshapes: optional eos blendshapes file (e.g. ``expression_blendshapes_3448.bin``);
            they become :class:`Blendshapes` named as in the file.
        landmark_mapping: optional ``ibug_to_sfm.txt`` (TOML); mapped iBUG points become
            landmarks ``ibug00``..``ibug67`` (those that exist on the model).
    Returns:
        The model; shape in mm with std = sqrt(eigenvalues).  Without a colour model in
        the file the colour model has zero components and a constant linear albedo
        ``DEFAULT_SKIN_ALBEDO`` (``metadata["color_model"]`` says so).  UVs are
        converted to v up.
    Raises:
        InputFileError: missing, truncated or inconsistent files.
    """
    path = Path(path)
    version, (s_mean, s_basis, s_ev, s_tris), (c_mean, c_basis, c_ev), tc = _read_model_file(path)
    shape, tris, flipped = _shape_model(path, s_mean, s_basis, s_ev, s_tris)
    n = s_mean.shape[0] // 3
    metadata = {
        "name": f"sfm-{n}" if "sfm" in path.name.lower() else path.stem,
        "units": "mm",
        "provenance": f"eos cereal binary {path.name} (class version {version})",
        "licence": ("Surrey Face Model: free for non-commercial use only (commercial use and other "
                    "resolutions: http://www.cvssp.org/facemodel); eos files Apache-2.0"),
    }
    if flipped:
        metadata["notes"] = "triangle winding reversed on load to face outwards"
    color, metadata["color_model"] = _colour_model(path, c_mean, c_basis, c_ev, n)
    texcoords = None
    if tc.shape[0]:
        if tc.shape[0] != n:
            raise InputFileError(path, f"{n} texture coordinates (one per vertex)", f"{tc.shape[0]}")
        texcoords = np.stack([tc[:, 0], 1.0 - tc[:, 1]], axis=1).astype(np.float32)  # v down -> v up
    expressions = read_eos_blendshapes(blendshapes, n) if blendshapes is not None else None
    if expressions is not None:
        metadata["expressions"] = f"eos blendshapes from {Path(blendshapes).name}"
    names: tuple[str, ...] = ()
    lms = np.zeros(0, np.int32)
    if landmark_mapping is not None:
        mapping, extra = read_eos_landmark_mapping(landmark_mapping, n)
        names = tuple(mapping)
        lms = np.array([mapping[k] for k in names], np.int32)
        metadata.update(extra)
        metadata["landmarks"] = f"{len(names)} of the iBUG 68 from {Path(landmark_mapping).name}"
    return MorphableModel(shape=shape, color=color, triangles=tris, expressions=expressions,
                          texcoords=texcoords, landmark_names=names, landmark_vertices=lms,
                          metadata=metadata)


def _read_model_file(path: Path):
    """(class version, (shape mean, basis, eigenvalues, triangles), (colour mean, basis,
    eigenvalues), texture coordinates (k, 2)) of an eos MorphableModel file."""
    if not path.is_file():
        raise InputFileError(path, "an eos model file (cereal binary .bin)", "no such file")
    r = _Reader(path, path.read_bytes(), "an eos MorphableModel")
    version = r.u32("the class version")
    if version > 1:
        hint = (f"version {version}: not a MorphableModel; an eos blendshapes file (expression_blendshapes_*.bin) "
                f"starts with its count of blendshapes ({version} here?): give it as --blendshapes beside the "
                "shape model" if version < 100 else f"{version} in the version field: not an eos model file")
        raise InputFileError(path, "an eos MorphableModel of class version 0 or 1 (e.g. sfm_shape_3448.bin)", hint)
    s_mean, s_basis, s_ev, s_tris = _read_pca(r, "shape")
    c_mean, c_basis, c_ev, _ = _read_pca(r, "colour")
    n_tc = r.u64("the texture coordinate count")
    tc = r.array("<f8", 2 * n_tc, "the texture coordinates").reshape(-1, 2)
    if r.pos != len(r.data):
        raise InputFileError(path, f"an eos model file of {r.pos} bytes (class version {version})",
                             f"{len(r.data)} bytes: trailing data (a later format version?)")
    return version, (s_mean, s_basis, s_ev, s_tris), (c_mean, c_basis, c_ev), tc


def _shape_model(path: Path, s_mean, s_basis, s_ev, s_tris):
    """(the shape PcaModel with std = sqrt(eigenvalues), outward triangles, whether flipped), checked."""
    dim = s_mean.shape[0]
    if dim == 0 or dim % 3:
        raise InputFileError(path, "a shape mean of 3 x n values", f"{dim} values")
    n = dim // 3
    if np.any(~np.isfinite(s_ev)) or np.any(s_ev < 0):
        raise InputFileError(path, "non-negative eigenvalues (variances)", f"min {s_ev.min()}")
    if s_tris.size == 0:
        raise InputFileError(path, "a triangle list in the shape model", "none")
    if s_tris.min() < 0 or s_tris.max() >= n:
        raise InputFileError(path, f"triangle vertex ids in [0, {n})",
                             f"ids {s_tris.min()}..{s_tris.max()}")
    if s_basis.shape[1]:
        gram_err = float(np.abs(s_basis.T.astype(np.float64) @ s_basis - np.eye(s_basis.shape[1])).max())
        if gram_err > 1e-3:
            raise InputFileError(path, "an orthonormal shape basis", f"|B^T B - I| up to {gram_err:.3g}")
    order = np.argsort(-s_ev, kind="stable")
    tris, flipped = orient_outward(s_mean.reshape(-1, 3), s_tris)
    return PcaModel(s_mean, s_basis[:, order], np.sqrt(s_ev[order])), tris, flipped


def _colour_model(path: Path, c_mean, c_basis, c_ev, n: int) -> tuple[PcaModel, str]:
    """The colour PcaModel (a constant skin albedo without one in the file) and its note."""
    if c_mean.size:
        if c_mean.shape[0] != 3 * n:
            raise InputFileError(path, f"a colour mean of {3 * n} values", f"{c_mean.shape[0]}")
        c_order = np.argsort(-c_ev, kind="stable")
        return (PcaModel(c_mean, c_basis[:, c_order], np.sqrt(np.clip(c_ev[c_order], 0, None))),
                "eos colour PCA, values as stored in the file (assumed linear RGB in [0, 1])")
    return (PcaModel(np.tile(np.asarray(DEFAULT_SKIN_ALBEDO, np.float32), n), np.zeros((3 * n, 0), np.float32),
                     np.zeros(0, np.float32)),
            f"none in the file: constant linear albedo {list(DEFAULT_SKIN_ALBEDO)}, zero components")


def read_eos_blendshapes(path, n_vertices: int | None = None) -> Blendshapes:
    """Read an eos blendshapes file (cereal ``vector<Blendshape>``).

    Args:
        n_vertices: if given, every blendshape must have 3 * n_vertices values.
    Returns:
        :class:`Blendshapes` with the file's names and (3n, k) deltas in mm per unit weight.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "an eos blendshapes file (cereal binary .bin)", "no such file")
    r = _Reader(path, path.read_bytes(), "an eos blendshape list")
    count = r.u64("the blendshape count")
    if count > 10000:
        raise InputFileError(path, "an eos blendshape list (a count below 10000 first)",
                             f"{count}: not a blendshapes file")
    names, cols = [], []
    for i in range(count):
        names.append(r.string(f"blendshape {i} name"))
        d = r.matrix(f"blendshape {i} ({names[-1]!r}) deformation")
        if d.ndim != 2 or d.shape[1] != 1:
            raise InputFileError(path, f"a (3n, 1) deformation for blendshape {names[-1]!r}", f"shape {d.shape}")
        cols.append(d[:, 0])
    if r.pos != len(r.data):
        raise InputFileError(path, f"{count} blendshapes filling the file ({r.pos} bytes)",
                             f"{len(r.data)} bytes (trailing data)")
    dims = {c.shape[0] for c in cols}
    if len(dims) > 1:
        raise InputFileError(path, "blendshapes of one size", f"sizes {sorted(dims)}")
    if n_vertices is not None and cols and cols[0].shape[0] != 3 * n_vertices:
        raise InputFileError(path, f"blendshapes of {3 * n_vertices} values ({n_vertices} vertices)",
                             f"{cols[0].shape[0]} values")
    deltas = np.stack(cols, axis=1) if cols else np.zeros((3 * (n_vertices or 0), 0), np.float32)
    try:
        return Blendshapes(tuple(names), deltas)
    except ValueError as e:
        raise InputFileError(path, "valid blendshapes (unique names)", str(e)) from None


def read_eos_landmark_mapping(path, n_vertices: int | None = None) -> tuple[dict[str, int], dict]:
    """Read an eos landmark mapping (``ibug_to_sfm.txt``, TOML).

    Returns:
        (mapping, extra): mapping from mitsuface landmark names (``ibug00``.. in iBUG
        order) to 0-based vertex ids, and extra metadata (``contour_landmarks`` as lists
        of names, when the file has them).
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "an eos landmark mapping (TOML)", "no such file")
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputFileError(path, "a TOML landmark mapping", f"invalid TOML ({e})") from None
    table = doc.get("landmark_mappings")
    if not isinstance(table, dict) or not table:
        raise InputFileError(path, "a [landmark_mappings] table", f"tables {sorted(doc)}")
    mapping: dict[str, int] = {}
    for key, value in table.items():
        try:
            k = int(key)
            v = int(value)
        except (TypeError, ValueError):
            raise InputFileError(path, "entries 'ibug_number = vertex_id'", f"{key!r} = {value!r}") from None
        if not 1 <= k <= 68:
            raise InputFileError(path, "iBUG numbers 1..68", f"{k}")
        if v < 0 or (n_vertices is not None and v >= n_vertices):
            raise InputFileError(path, f"vertex ids in [0, {n_vertices})", f"{k} = {v}")
        mapping[IBUG68_NAMES[k - 1]] = v
    mapping = dict(sorted(mapping.items()))
    extra = {}
    contour = doc.get("contour_landmarks")
    if isinstance(contour, dict):
        try:
            extra["contour_landmarks"] = {side: [IBUG68_NAMES[int(i) - 1] for i in ids]
                                          for side, ids in contour.items()}
        except (TypeError, ValueError, IndexError):
            pass
    return mapping, extra
