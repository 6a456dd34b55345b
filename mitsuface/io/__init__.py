"""File formats: the model file, other models (BFM, eos), meshes, images, landmarks, parameters."""
from .errors import InputFileError
from .model_file import load_model, save_model

__all__ = ["InputFileError", "load_model", "save_model"]
from .bfm import load_bfm2009, load_bfm_h5
from .eos import load_eos
from .formats import load_any_model
from .image import read_exr, read_image, write_exr, write_png
from .landmarks import read_pts, write_pts
from .mesh import Mesh, load_mesh, save_mesh

__all__ += ["load_bfm2009", "load_bfm_h5", "load_eos", "load_any_model", "read_exr", "read_image",
            "write_exr", "write_png", "read_pts", "write_pts", "Mesh", "load_mesh", "save_mesh"]
