"""The project's own model file: one ``.npz`` archive, versioned and self-describing.

Layout (format version 1); every key is a plain numpy array, no pickles:

=============================  ==============================================================
``format``                     the string ``"mitsuface-morphable-model"``
``format_version``             int, currently 1
``metadata``                   JSON string (name, units, licence, provenance, ...)
``shape/mean|basis|std``       (3n,), (3n, k_s), (k_s,) float32 (basis may be float16)
``shape/total_variance``       scalar float64 (NaN when unknown)
``color/...``                  the same for the per-vertex linear RGB albedo model
``triangles``                  (F, 3) int32
``expr/kind``                  ``"blendshapes"``, ``"pca"`` or ``"none"``
``expr/names|deltas|prior_std`` blendshapes: names, (3n, k_e) deltas, scalar
``expr/mean|basis|std``        expression PCA
``texcoords|face_texcoords``   optional (T, 2) float32, (F, 3) int32
``landmark_names|vertices``    (L,) str, (L,) int32
``segments/names|weights``     optional (S,) str, (S, n) float16/float32
``attr/<name>/shape|color|expression|description|unit``
=============================  ==============================================================

Bases may be stored as float16 to keep the shipped default model small; they are
converted to float32 (and re-orthonormalised) on load.
"""
from __future__ import annotations

import json
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..model.attributes import Attribute
from ..model.expressions import Blendshapes
from ..model.morphable import MorphableModel
from ..model.pca import PcaModel
from ..model.segments import Segmentation
from .atomic import atomic_output
from .errors import InputFileError

__all__ = ["save_model", "load_model", "FORMAT", "FORMAT_VERSION"]

FORMAT = "mitsuface-morphable-model"
FORMAT_VERSION = 1


def _pca_arrays(prefix: str, pca: PcaModel, basis_dtype) -> dict[str, np.ndarray]:
    return {
        f"{prefix}/mean": pca.mean.astype(np.float32),
        f"{prefix}/basis": pca.basis.astype(basis_dtype),
        f"{prefix}/std": pca.std.astype(np.float32),
        f"{prefix}/total_variance": np.float64(np.nan if pca.total_variance is None else pca.total_variance),
    }


def save_model(model: MorphableModel, path, *, basis_dtype=np.float32, compress: bool = True) -> Path:
    """Write a model file atomically (a failed write never leaves a half file behind).

    Args:
        basis_dtype: ``np.float32`` or ``np.float16`` for the bases, deltas and weights.
    """
    path = Path(path)
    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT),
        "format_version": np.int32(FORMAT_VERSION),
        "metadata": np.array(json.dumps({**model.metadata, "id": model.id}, sort_keys=True)),
        "triangles": model.triangles.astype(np.int32),
        "landmark_names": np.array(model.landmark_names, dtype=str),
        "landmark_vertices": model.landmark_vertices.astype(np.int32),
    }
    arrays.update(_pca_arrays("shape", model.shape, basis_dtype))
    arrays.update(_pca_arrays("color", model.color, basis_dtype))
    ex = model.expressions
    if ex is None:
        arrays["expr/kind"] = np.array("none")
    elif isinstance(ex, Blendshapes):
        arrays["expr/kind"] = np.array("blendshapes")
        arrays["expr/names"] = np.array(ex.names, dtype=str)
        arrays["expr/deltas"] = ex.deltas.astype(basis_dtype)
        arrays["expr/prior_std"] = np.float32(ex.prior_std)
    else:
        arrays["expr/kind"] = np.array("pca")
        arrays.update(_pca_arrays("expr", ex, basis_dtype))
    if model.texcoords is not None:
        arrays["texcoords"] = model.texcoords.astype(np.float32)
        arrays["face_texcoords"] = model.face_texcoords.astype(np.int32)
    if model.segments is not None:
        arrays["segments/names"] = np.array(model.segments.names, dtype=str)
        arrays["segments/weights"] = model.segments.weights.astype(basis_dtype)
    for a in model.attributes:
        if "/" in a.name:
            raise ValueError(f"attribute name {a.name!r} may not contain '/'")
        arrays[f"attr/{a.name}/shape"] = a.shape
        arrays[f"attr/{a.name}/color"] = a.color
        arrays[f"attr/{a.name}/expression"] = a.expression
        arrays[f"attr/{a.name}/description"] = np.array(a.description)
        arrays[f"attr/{a.name}/unit"] = np.array(a.unit)
    with atomic_output(path, ".npz") as tmp:
        (np.savez_compressed if compress else np.savez)(tmp, **arrays)
    return path


def _orthonormal(basis: np.ndarray) -> np.ndarray:
    """Re-orthonormalise a basis that was stored at reduced precision."""
    b = basis.astype(np.float32)
    if basis.dtype == np.float16 and b.shape[1] > 0:
        q, r = np.linalg.qr(b.astype(np.float64))
        q *= np.sign(np.diag(r))[None, :]
        b = q.astype(np.float32)
    return b


def _finite(z, key: str) -> np.ndarray:
    a = z[key]
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise ValueError(f"entry {key!r} holds NaN or infinity ({int((~np.isfinite(a)).sum())} values)")
    return a


def _pca(z, prefix: str) -> PcaModel:
    mean, basis, std = (_finite(z, f"{prefix}/{k}") for k in ("mean", "basis", "std"))
    tv = float(z[f"{prefix}/total_variance"])
    return PcaModel(mean.astype(np.float32), _orthonormal(basis), std.astype(np.float32),
                    None if np.isnan(tv) else tv)


def load_model(path) -> MorphableModel:
    """Read a model file written by :func:`save_model`.

    Raises:
        InputFileError: the file is missing, not a mitsuface model, of a newer format
            version, or damaged.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "a mitsuface model file (.npz)", "no such file")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise InputFileError(path, "a mitsuface model file (.npz archive)", f"unreadable data ({e})") from None
    try:
        with z:
            return _read_archive(z, path)
    except InputFileError:
        raise
    except KeyError as e:
        raise InputFileError(path, f"a complete {FORMAT} archive", f"entry {e} missing") from None
    except (ValueError, TypeError, IndexError, EOFError, zipfile.BadZipFile, zlib.error, OSError) as e:
        raise InputFileError(path, f"an undamaged {FORMAT} archive",
                             f"a damaged entry ({type(e).__name__}: {e})") from None


def _read_archive(z, path: Path) -> MorphableModel:
    """The model in an open archive (members are decompressed as they are read)."""
    keys = set(z.files)
    if "format" not in keys:
        raise InputFileError(path, f"a {FORMAT} archive",
                             f"an archive without a 'format' entry (keys: {', '.join(sorted(keys)[:6])})")
    fmt = str(z["format"])
    if fmt != FORMAT:
        raise InputFileError(path, f"a {FORMAT} archive", f"format {fmt!r}")
    version = int(z["format_version"])
    if version > FORMAT_VERSION:
        raise InputFileError(path, f"format version <= {FORMAT_VERSION}",
                             f"version {version} (written by a newer mitsuface)")
    try:
        metadata = json.loads(str(z["metadata"]))
        kind = str(z["expr/kind"])
        if kind == "blendshapes":
            expressions = Blendshapes(tuple(z["expr/names"].tolist()),
                                      _finite(z, "expr/deltas").astype(np.float32), float(z["expr/prior_std"]))
        elif kind == "pca":
            expressions = _pca(z, "expr")
        else:
            expressions = None
        segments = None
        if "segments/names" in keys:
            w = z["segments/weights"].astype(np.float32)
            w = w / w.sum(axis=0, keepdims=True)
            segments = Segmentation(tuple(z["segments/names"].tolist()), w)
        attr_names = sorted({k.split("/")[1] for k in keys if k.startswith("attr/")})
        attributes = tuple(
            Attribute(n, z[f"attr/{n}/shape"], z[f"attr/{n}/color"], z[f"attr/{n}/expression"],
                      str(z[f"attr/{n}/description"]), str(z[f"attr/{n}/unit"]))
            for n in attr_names)
        return MorphableModel(
            shape=_pca(z, "shape"),
            color=_pca(z, "color"),
            triangles=z["triangles"],
            expressions=expressions,
            texcoords=z["texcoords"] if "texcoords" in keys else None,
            face_texcoords=z["face_texcoords"] if "face_texcoords" in keys else None,
            landmark_names=tuple(z["landmark_names"].tolist()),
            landmark_vertices=z["landmark_vertices"],
            segments=segments,
            attributes=attributes,
            metadata=metadata,
        )
    except KeyError as e:
        raise InputFileError(path, f"a complete {FORMAT} archive", f"entry {e} missing") from None
    except (ValueError, zipfile.BadZipFile, OSError) as e:
        raise InputFileError(path, f"a consistent {FORMAT} archive", str(e)) from None
