"""Energy terms of the fit as plain Dr.Jit functions (paper section 4, eqs. 5-6).

    E = w_I * E_I + Σ α_j² + Σ β_j² + Σ γ_j²/σ_γ² + Σ_k (ρ_k − ρ̄_k)²/σ_ρ,k² + E_F/σ_F²

Each function takes Dr.Jit arrays and returns a Dr.Jit Float of width 1.
"""
from __future__ import annotations

import drjit as dr

__all__ = ["image_error", "robust_image_error", "landmark_error", "sum_of_squares", "rho_prior",
           "light_chroma_prior"]


def image_error(rgb, target, weight):
    """Mean squared RGB error over the weighted pixels (E_I per pixel).

    Args:
        rgb: Array3f (N pixels), the rendered and colour-transformed image, linear.
        target: Array3f (N), the input photograph at the same resolution, linear.
        weight: Float (N), >= 0: the face's coverage times the valid-image mask (detached).
    Returns:
        Float: Σ_p w_p |I_p − T_p|² / Σ_p w_p.
    """
    d = rgb - target
    sq = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    return dr.sum(weight * sq) / dr.maximum(dr.sum(weight), 1.0)


def robust_image_error(rgb, target, weight, scale):
    """Mean Cauchy error over the weighted pixels (a robust E_I per pixel).

    ρ(r) = c² log(1 + |I_p − T_p|² / c²): |I_p − T_p|² for residuals well below ``scale``
    (= c, linear RGB units; a number or a Dr.Jit Float of width 1), growing only
    logarithmically beyond it, so that pixels the model cannot explain (occluders, hair,
    highlights) pull on the fit with bounded force.

    Returns:
        Float: Σ_p w_p ρ(r_p) / Σ_p w_p.
    """
    d = rgb - target
    sq = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    c2 = float(scale) ** 2 if isinstance(scale, (int, float)) else dr.square(scale)
    return dr.sum(weight * dr.log(1.0 + sq / c2)) * c2 / dr.maximum(dr.sum(weight), 1.0)


def landmark_error(u, v, target_u, target_v, weights):
    """Σ_j w_j |proj_j − l_j|² in pixels² (E_F)."""
    du, dv = u - target_u, v - target_v
    return dr.sum(weights * (du * du + dv * dv))


def sum_of_squares(x):
    """Σ x² (the prior of coefficients in standard-deviation units)."""
    return dr.sum(x * x)


def rho_prior(x, mean, sigma: float):
    """Σ (x − ρ̄)² / σ² for a rendering variable."""
    d = x - mean
    return dr.sum(d * d) / (sigma * sigma)


def light_chroma_prior(ambient, directed, sigma: float):
    """Σ_c (a_c − ā d_c / d̄)² / (σ max(ā, 0.002 d̄))²: the ambient light's chromaticity
    drawn towards the directed light's (ā, d̄ the channel means), weaker in proportion for
    an ambient light below 0.2 % of the directed one, whose colour hardly shows (a flash
    photo).  The term is symmetric, but the directed light's colour is pinned by the lit
    skin, so in practice the ambient's colour moves.

    One illuminant lights most photographs, and the camera's white balance is in the colour
    transform; a free ambient colour instead soaks up what the colour model cannot hold in
    the shadows (hair, stubble): on the bundled photo the fit's ambient came out
    (0.015, 0.093, 0.024), a green that every relit shadow then showed.
    """
    d_mean = dr.sum(directed) / 3.0
    cd = directed / dr.maximum(d_mean, 1e-6)
    a_mean = dr.sum(ambient) / 3.0
    d = (ambient - a_mean * cd) / dr.maximum(a_mean, 0.002 * d_mean)
    return dr.sum(d * d) / (sigma * sigma)
