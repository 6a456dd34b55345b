"""Data shipped inside the package: the default model and the demo photograph."""
from __future__ import annotations

from importlib import resources
from pathlib import Path

DEFAULT_MODEL_NAME = "ict_face_model.npz"


def data_path(name: str) -> Path:
    """Path of a file shipped in ``mitsuface/data``."""
    return Path(str(resources.files(__name__).joinpath(name)))


def default_model_path() -> Path:
    return data_path(DEFAULT_MODEL_NAME)


def load_default_model():
    """The default model shipped with mitsuface (built by ``scripts/build_default_model.py``)."""
    from ..io.model_file import load_model

    return load_model(default_model_path())
