"""Morphable model: PCA spaces, expressions, segments, attributes, synthesis, building."""
from .attributes import Attribute, attribute_from_labels, attribute_from_pairs, orthogonalised
from .expressions import Blendshapes
from .morphable import IBUG68_NAMES, FaceCoefficients, MorphableModel
from .pca import PcaModel, pca_from_data
from .segments import Segmentation, segmentation_from_centres

__all__ = ["Attribute", "attribute_from_labels", "attribute_from_pairs", "orthogonalised",
           "Blendshapes", "IBUG68_NAMES", "FaceCoefficients", "MorphableModel", "PcaModel",
           "pca_from_data", "Segmentation", "segmentation_from_centres"]
