"""Data shipped inside the package: the default model, the demo photograph and the scenes."""
from __future__ import annotations

from importlib import resources
from pathlib import Path

DEFAULT_MODEL_NAME = "ict_face_model.npz"


def data_path(name: str) -> Path:
    """Path of a file shipped in ``mitsuface/data``."""
    return Path(str(resources.files(__name__).joinpath(name)))


SCENES_FOLDER = "scenes"
"""The shipped Mitsuba scenes a face can be placed in (``scenes/`` in the repository)."""


def shipped_scenes() -> list[str]:
    """The names of the shipped scenes (``studio``, ``envmap``, ``objects``)."""
    return sorted(p.stem for p in data_path(SCENES_FOLDER).glob("*.xml"))


def scene_path(scene) -> Path:
    """A scene file: ``scene`` itself when it is a file, else the shipped scene of that name
    (``studio`` or ``studio.xml``), else ``scene`` as given (for the caller's "no such file")."""
    p = Path(scene)
    if p.is_file() or len(p.parts) != 1:
        return p
    shipped = data_path(SCENES_FOLDER) / (p.name if p.suffix == ".xml" else f"{p.name}.xml")
    return shipped if shipped.is_file() else p


def default_model_path() -> Path:
    return data_path(DEFAULT_MODEL_NAME)


def load_default_model():
    """The default model shipped with mitsuface (built by ``scripts/build_default_model.py``)."""
    from ..io.model_file import load_model

    return load_model(default_model_path())
