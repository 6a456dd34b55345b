"""Rendering: the only package that imports Mitsuba (import its modules after choose_variant)."""
from .variant import RenderBackendError, choose_variant

__all__ = ["RenderBackendError", "choose_variant"]
