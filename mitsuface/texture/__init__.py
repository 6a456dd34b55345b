"""Textures on the model's UV layout: layout checks, texel maps, illumination-corrected
extraction from photos, filling, and writing the textured outputs of a fit."""
