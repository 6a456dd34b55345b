"""File formats: the model file, other models (BFM, eos), meshes, images, landmarks, parameters."""
from .errors import InputFileError
from .model_file import load_model, save_model

__all__ = ["InputFileError", "load_model", "save_model"]
