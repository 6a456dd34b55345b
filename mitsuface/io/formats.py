"""Open any supported morphable model file, choosing the reader from the file's content.

=============  =========================================  ==============================
suffix         content check                              reader
=============  =========================================  ==============================
``.npz``       a zip archive (mitsuface model file)       :func:`~.model_file.load_model`
``.mat``       MATLAB v5 header or v7.3 (HDF5)            :func:`~.bfm.load_bfm2009`
``.h5``        HDF5 signature                             :func:`~.bfm.load_bfm_h5`
``.bin``       eos cereal binary (class version 0/1)      :func:`~.eos.load_eos`
=============  =========================================  ==============================

The content is checked first, so a PNG renamed ``.npz`` fails with a message saying it is
a PNG, and an HDF5 file that is really a MATLAB v7.3 file is read as BFM 2009.
"""
from __future__ import annotations

from pathlib import Path

from ..model.morphable import MorphableModel
from .errors import InputFileError

__all__ = ["load_any_model", "sniff_model_kind", "MODEL_SUFFIXES"]

MODEL_SUFFIXES = {".npz": "mitsuface", ".mat": "bfm2009", ".h5": "bfm-h5", ".hdf5": "bfm-h5", ".bin": "eos"}
_KIND_NAMES = {"mitsuface": "a mitsuface model archive (.npz, a zip file)",
               "bfm2009": "a BFM 2009 MATLAB file (.mat, starting with a MATLAB header)",
               "bfm-h5": "a BFM 2017/2019 HDF5 file (.h5)", "eos": "an eos cereal binary (.bin)"}
_EXPECTED = ("a morphable model file: mitsuface .npz, BFM 2009 .mat, BFM 2017/2019 .h5 "
             "or eos/SFM .bin")

_SIGNATURES = (
    (b"\x89PNG\r\n\x1a\n", "a PNG image"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"GIF8", "a GIF image"),
    (b"\x76\x2f\x31\x01", "an OpenEXR image"),
    (b"ply", "a PLY mesh"),
    (b"glTF", "a glTF binary mesh"),
    (b"%PDF", "a PDF document"),
)
_HDF5 = b"\x89HDF\r\n\x1a\n"


def _content_kind(head: bytes) -> str | None:
    """Which format the first bytes show: 'zip', 'mat5', 'mat73', 'hdf5', or a description."""
    if head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06"):
        return "zip"
    if head.startswith(b"MATLAB 7.3 MAT-file"):
        return "mat73"
    if head.startswith(b"MATLAB"):
        return "mat5"
    if head.startswith(_HDF5):
        return "hdf5"
    if len(head) >= 520 and head[512:520] == _HDF5:
        return "hdf5-userblock"
    for sig, what in _SIGNATURES:
        if head.startswith(sig):
            return what
    return None


def sniff_model_kind(path) -> str:
    """The kind of model file at ``path``: ``mitsuface``, ``bfm2009``, ``bfm-h5`` or ``eos``.

    Raises:
        InputFileError: missing file, unknown suffix, or content of another kind.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, _EXPECTED, "no such file")
    with open(path, "rb") as f:
        head = f.read(600)
    if not head:
        raise InputFileError(path, _EXPECTED, "an empty file")
    content = _content_kind(head)
    suffix = path.suffix.lower()
    by_suffix = MODEL_SUFFIXES.get(suffix)
    if content == "zip":
        kind = "mitsuface"
    elif content in ("mat5", "mat73"):
        kind = "bfm2009"
    elif content in ("hdf5", "hdf5-userblock"):
        kind = "bfm2009" if by_suffix == "bfm2009" else "bfm-h5"
    elif content is not None:
        raise InputFileError(path, _EXPECTED, f"{content} (named {path.name})")
    elif by_suffix == "eos":
        kind = "eos"
    else:
        if by_suffix is None:
            raise InputFileError(path, _EXPECTED, f"an unknown file type (suffix {suffix or 'none'!r})")
        raise InputFileError(path, _KIND_NAMES[by_suffix],
                             f"content that does not start like one (first bytes {head[:8]!r})")
    return kind


def load_any_model(path, *, landmarks=None, blendshapes=None) -> MorphableModel:
    """Read a morphable model of any supported kind (see the module docstring).

    Args:
        landmarks, blendshapes: for an eos model, its iBUG landmark mapping
            (``ibug_to_sfm.txt``) and expression blendshapes file (the eos shape file
            holds neither); refused for the other kinds, which carry their own.
    Raises:
        InputFileError: a missing file, an unknown kind, or a file of the wrong kind for
            its name (e.g. a PNG renamed ``.npz``, an ``.h5`` without ``shape/model``).
    """
    path = Path(path)
    kind = sniff_model_kind(path)
    if kind != "eos" and (landmarks is not None or blendshapes is not None):
        raise InputFileError(path, "an eos model (.bin) for a landmark mapping or blendshapes file",
                             f"{_KIND_NAMES.get(kind, kind)}, which carries its own")
    if kind == "mitsuface":
        from .model_file import load_model

        return load_model(path)
    if kind == "bfm2009":
        from .bfm import load_bfm2009

        return load_bfm2009(path)
    if kind == "bfm-h5":
        from .bfm import load_bfm_h5

        return load_bfm_h5(path)
    from .eos import load_eos

    return load_eos(path, blendshapes=blendshapes, landmark_mapping=landmarks)
