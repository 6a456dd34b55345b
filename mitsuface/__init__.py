"""mitsuface: Blanz & Vetter's 3D morphable face model with Mitsuba 3 differentiable rendering.

Importing mitsuface never selects a Mitsuba variant; entry points do that through
:func:`mitsuface.render.variant.choose_variant`.
"""
__version__ = "0.1.0"
