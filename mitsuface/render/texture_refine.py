"""Differentiable refinement of an albedo texture against the photos (Mitsuba's gradients).

The extracted texture (:mod:`mitsuface.texture.extract`) divides the photo by a shading
estimate; this step instead renders the fitted face with the texture as its albedo
(:class:`~.albedo_source.TextureAlbedo`, the fit's own renderer and light) and improves the
texels by least squares against each photo inside a mask, so what the division's
per-texel estimate leaves out (the texel footprint and the pixel filter, the ambient
occlusion as the renderer samples it) is corrected by the renderer itself.  The fit's
renderer is the ``direct`` integrator: light bounced between surfaces is not modelled here
either.  The render is linear in the albedo, ``I = A rho + b``, so the step is the
multiplicative ISRA update ``rho <- rho * (A^T y) / (A^T I)``, both products being
gradients of the render (``d/d rho sum(w y . I)`` and ``d/d rho sum(w detach(I) . I)``, two
renders with the same samples): it keeps the albedo positive, needs no step size, and its
fixed point solves the normal equations ``A^T (y - I) = 0``.  (Adam on the texels was tried
first: with Monte Carlo gradients it moves every barely-seen texel by a full step each
iteration and the error rose.)  Only texels the photos see change.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ..model.morphable import MorphableModel
from .albedo_source import TextureAlbedo
from .face_renderer import FaceRenderer, RenderSettings

__all__ = ["RefineSettings", "refine_texture"]


@dataclass(frozen=True)
class RefineSettings:
    """iterations: ISRA steps (0: off); spp: samples per pixel per render; max_ratio,
    max_total: the largest change of a texel per step and in all (factors); outlier_sigmas:
    pixels the starting texture misses (largest channel) by more than this many times
    1.4826 x the median of that miss (hair, an occluder) leave the error."""

    iterations: int = 8
    spp: int = 8
    max_ratio: float = 1.5
    max_total: float = 2.0
    outlier_sigmas: float = 3.0

    def __post_init__(self) -> None:
        if self.iterations < 0 or self.spp < 1 or not self.max_ratio > 1 or not self.max_total > 1:
            raise ValueError(f"bad RefineSettings {self}")


def _gradient(r, v, tex: np.ndarray, weight, seed: int, target=None) -> np.ndarray:
    """d/d tex of sum(weight * target . I) (target None: detach(I)), one render."""
    t = mi.Float(tex.reshape(-1))
    dr.enable_grad(t)
    img = r.render(dict(v, texture=t), seed=seed)
    y = dr.detach(img.rgb) if target is None else target
    off = v["offsets"]
    total = mi.Float(0.0)
    for k in range(3):
        o = dr.gather(mi.Float, off, k)
        total += dr.sum(weight * (y[k] - o) * (img.rgb[k] - o))
    dr.backward(total)
    return np.asarray(dr.grad(t).numpy(), np.float64).reshape(tex.shape)


def refine_texture(model: MorphableModel, images, params, masks, texture: np.ndarray, *, renderer: str = "pbr",
                   settings: RefineSettings = RefineSettings(), seed: int = 0) -> tuple[np.ndarray, list[float]]:
    """Refine ``texture`` against the photos (module docstring).

    Args:
        images: (H, W, 3) linear photos, each at its ``params[i].camera``'s resolution.
        params: the fitted :class:`~mitsuface.params.RenderParameters` per photo.
        masks: (H, W) weights per photo (the face region; 0 outside).
        texture: (R, R, 3) linear albedo on the model's UV layout.
    Returns:
        (the refined texture, the weighted mean squared error before each step and after the last).
    """
    tex = tex0 = np.clip(np.asarray(texture, np.float64), 0.0, 1.0)
    if settings.iterations == 0:
        return tex.astype(np.float32), []
    views = []
    for img, p, m in zip(images, params, masks):
        r = FaceRenderer(model, p.camera, RenderSettings(renderer=renderer, spp=settings.spp,
                                                         segmented=p.coefficients.segmented),
                         albedo=TextureAlbedo(tex.astype(np.float32)))
        r.set_material(p)
        v = r.variables(p)
        target = r.image_to_pixels(img)
        with dr.suspend_grad():
            start = r.render(v, seed=seed)
            res = np.stack([(start.rgb[k] - target[k]).numpy() for k in range(3)], 1)
        w = r.mask_to_pixels(m).numpy() * start.interior.numpy()
        a = np.abs(res).max(1)
        sigma = 1.4826 * float(np.median(a[w > 0])) if np.any(w > 0) else 1.0
        w = w * (a < settings.outlier_sigmas * max(sigma, 1e-4))
        views.append((r, v, target, mi.Float(w.astype(np.float32)), float(max(w.sum(), 1.0))))

    def error(t, s_):
        e = 0.0
        with dr.suspend_grad():
            for r, v, target, w, n in views:
                img = r.render(dict(v, texture=mi.Float(t.reshape(-1).astype(np.float32))), seed=s_)
                d = img.rgb - target
                e += float(dr.sum(w * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2])).numpy().item()) / n
        return e

    losses = []
    for it in range(settings.iterations):
        s_it = seed + 1 + it
        losses.append(error(tex, s_it))
        num = np.zeros_like(tex)
        den = np.zeros_like(tex)
        for r, v, target, w, n in views:
            num += _gradient(r, v, tex, w, s_it, target)
            den += _gradient(r, v, tex, w, s_it)
        ok = (den > 1e-6 * max(float(den.max()), 1e-12)) & (num > 0)
        ratio = np.where(ok, num / np.where(ok, den, 1.0), 1.0)
        tex = tex * np.clip(ratio, 1.0 / settings.max_ratio, settings.max_ratio)
        tex = np.clip(tex, tex0 / settings.max_total, np.minimum(tex0 * settings.max_total, 1.0))
    losses.append(error(tex, seed + 1 + settings.iterations))
    return tex.astype(np.float32), losses
