"""Numpy image helpers: resizing, square crops around the face, face masks, blurs, compositing.

Images are linear float32 RGB (H, W, 3) or masks (H, W), row 0 at the top, pixel (i, j)
with centre (i + 0.5, j + 0.5) (the image coordinates of :mod:`mitsuface.params`).  No
Mitsuba or Dr.Jit here: the fit, the texture and the results all use these.
"""
from __future__ import annotations

import numpy as np

from .model.geometry import convex_hull_2d

__all__ = ["resize_image", "crop_square", "paste_square", "face_crop", "face_region_mask", "box_blur", "soft_border",
           "composite", "denoise", "denoiser_available", "gaussian_blur", "widen_to_steps", "FILM_GAUSSIAN_SIGMA_PX"]

FILM_GAUSSIAN_SIGMA_PX = 0.5
"""The standard deviation (px) of Mitsuba's ``gaussian`` reconstruction filter: a denoised
render (box-filtered, see :func:`denoise`) is blurred by it to look like the others."""


def resize_image(image: np.ndarray, width: int, height: int, *, method: str = "area") -> np.ndarray:
    """Resize a linear (H, W[, C]) float image to ``width`` x ``height``, float32.

    ``method``: ``"area"`` averages the source pixels each output pixel covers (for
    shrinking; enlarging with it repeats pixels), ``"bilinear"`` interpolates (for enlarging
    a render to the photo's resolution).
    """
    from PIL import Image

    if method not in ("area", "bilinear"):
        raise ValueError(f"method must be 'area' or 'bilinear', got {method!r}")
    img = np.asarray(image, np.float32)
    chans = img[..., None] if img.ndim == 2 else img
    filt = Image.BOX if method == "area" else Image.BILINEAR
    out = np.stack([np.asarray(Image.fromarray(np.ascontiguousarray(chans[..., c]), mode="F")
                               .resize((width, height), filt)) for c in range(chans.shape[-1])], -1)
    return out[..., 0] if img.ndim == 2 else out


def face_region_mask(landmarks: np.ndarray, width: int, height: int, *, forehead: float = 0.25) -> np.ndarray:
    """(H, W) float32 mask of the face: the convex hull of the 68 landmarks and of the
    brows raised by ``forehead`` x the face height (keeps background and most hair out of E_I).

    The hull, not the jaw line closed over the brows: the jaw landmarks of a turned face
    lie on its outline in a 2-D annotation, but on the 3-D jaw, inside the outline, when
    they come from a mesh (MediaPipe's map, a scan's projected landmarks), and a polygon
    through them would cut the nose and the mouth out of the face.
    """
    from PIL import Image, ImageDraw

    lm = np.asarray(landmarks, np.float64)
    brows = lm[17:27].copy()
    face_h = np.linalg.norm(lm[8] - 0.5 * (lm[19] + lm[24]))
    up = lm[27] - lm[8]
    up /= max(np.linalg.norm(up), 1e-6)
    brows += up * forehead * face_h
    poly = [tuple(p) for p in convex_hull_2d(np.vstack([lm, brows]))]
    im = Image.new("L", (width, height), 0)
    if len(poly) >= 3:  # coincident or collinear landmarks enclose no pixel
        ImageDraw.Draw(im).polygon(poly, fill=255)
    return np.asarray(im, np.float32) / 255.0


def face_crop(landmarks: np.ndarray, width: int, height: int, *, scale: float = 1.9) -> tuple[int, int, int]:
    """A square box ``(x0, y0, size)`` around the face, in pixels of the photo.

    Centred on the landmarks, ``scale`` x their larger extent (room for the forehead).
    The fit runs on this crop so that a stage's resolution is the face's, whatever the
    size of the face in the photo.  The box may extend past the photo's borders.
    """
    lm = np.asarray(landmarks, np.float64)
    lo, hi = lm.min(axis=0), lm.max(axis=0)
    centre = 0.5 * (lo + hi)
    centre[1] -= 0.1 * (hi[1] - lo[1])  # the forehead lies above the landmarks
    size = int(np.ceil(scale * max(hi - lo)))
    size = max(32, min(size, 4 * max(width, height)))
    x0, y0 = int(np.floor(centre[0] - size / 2)), int(np.floor(centre[1] - size / 2))
    return x0, y0, size


def crop_square(image: np.ndarray, x0: int, y0: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``size`` x ``size`` crop with its top-left corner at ``(x0, y0)`` (zero outside
    the photo) and its in-photo mask (H, W) float32."""
    h, w = image.shape[:2]
    out = np.zeros((size, size) + image.shape[2:], np.float32)
    inside = np.zeros((size, size), np.float32)
    xs, ys = max(0, x0), max(0, y0)
    xe, ye = min(w, x0 + size), min(h, y0 + size)
    if xe > xs and ye > ys:
        out[ys - y0:ye - y0, xs - x0:xe - x0] = image[ys:ye, xs:xe]
        inside[ys - y0:ye - y0, xs - x0:xe - x0] = 1.0
    return out, inside


def paste_square(image: np.ndarray, patch: np.ndarray, x0: int, y0: int) -> np.ndarray:
    """A copy of ``image`` with the square ``patch`` put at ``(x0, y0)`` (the inverse of
    :func:`crop_square`: the part of the patch outside the image is dropped)."""
    out = np.array(image, np.float32, copy=True)
    h, w = out.shape[:2]
    size = patch.shape[0]
    xs, ys = max(0, x0), max(0, y0)
    xe, ye = min(w, x0 + size), min(h, y0 + size)
    if xe > xs and ye > ys:
        out[ys:ye, xs:xe] = patch[ys - y0:ye - y0, xs - x0:xe - x0]
    return out


def box_blur(img: np.ndarray, radius: int) -> np.ndarray:
    """Mean over a (2r+1)^2 box, edges clamped; (H, W[, C])."""
    r = int(radius)
    if r <= 0:
        return np.asarray(img, np.float64)
    a = np.asarray(img, np.float64)
    for axis in (0, 1):
        n = a.shape[axis]
        pad = [(0, 0)] * a.ndim
        pad[axis] = (r + 1, r)
        c = np.cumsum(np.pad(a, pad, mode="edge"), axis=axis)
        hi = np.take(c, np.arange(2 * r + 1, 2 * r + 1 + n), axis=axis)
        lo = np.take(c, np.arange(0, n), axis=axis)
        a = (hi - lo) / (2 * r + 1)
    return a


def soft_border(mask: np.ndarray, radius: int) -> np.ndarray:
    """(H, W) in [0, 1]: 0 outside ``mask`` and on its border, rising to 1 about ``radius``
    pixels inside it (a distance-to-border weight without a distance transform)."""
    m = np.asarray(mask, np.float64)
    b = box_blur(m, max(1, int(radius)))
    return np.clip(2.0 * b - 1.0, 0.0, 1.0) * (m > 0.5)


def composite(photo: np.ndarray, render: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Soft-mask blend: ``mask * render + (1 - mask) * photo``, (H, W, 3) linear."""
    m = np.asarray(mask, np.float32)[..., None]
    return (m * np.asarray(render, np.float32) + (1 - m) * np.asarray(photo, np.float32)).astype(np.float32)


def denoiser_available() -> bool:
    """Whether Intel Open Image Denoise (the ``pyoidn`` package) can be loaded."""
    try:
        import pyoidn  # noqa: F401
    except (ImportError, OSError):
        return False
    return True


def denoise(rgb: np.ndarray, albedo: np.ndarray | None = None, normals: np.ndarray | None = None, *,
            blur_sigma_px: float = FILM_GAUSSIAN_SIGMA_PX) -> np.ndarray:
    """A Monte Carlo render denoised by Intel Open Image Denoise (``pyoidn``, on the CPU), then
    blurred by a Gaussian of ``blur_sigma_px`` (0: not blurred).

    The denoiser wants noise that is independent from pixel to pixel: render with the ``box``
    pixel filter (Mitsuba's ``gaussian`` one spreads each sample over 5 x 5 pixels, and OIDN
    then left most of the noise: on the demo's novel views at 16 spp, SSIM against 1024 spp
    0.856 with ``gaussian``, 0.984 with ``box``, 0.987 with ``box`` and this blur);
    the blur afterwards stands in for the ``gaussian`` filter of the other renders.

    Args:
        rgb: (H, W, 3) linear HDR radiance.
        albedo, normals: (H, W, 3) auxiliary images of the same render (the first hit's
            albedo in [0, 1] and shading normal in [-1, 1]), which keep the texture's
            detail and the edges; noisy ones are fine (OIDN prefilters them).
    Returns:
        (H, W, 3) float32.
    """
    import pyoidn

    def prep(a):
        return None if a is None else np.ascontiguousarray(a, np.float32)

    out = pyoidn.denoise(prep(np.maximum(rgb, 0.0)), prep(None if albedo is None else np.clip(albedo, 0.0, 1.0)),
                         prep(None if normals is None else np.clip(normals, -1.0, 1.0)), hdr=True)
    return gaussian_blur(out, blur_sigma_px)


def gaussian_blur(img: np.ndarray, sigma_px: float) -> np.ndarray:
    """(H, W[, C]) blurred over the image axes by a Gaussian of ``sigma_px`` (4 sigma wide;
    the borders repeat the edge), float32; ``sigma_px`` 0 returns it as it is."""
    a = np.asarray(img, np.float32)
    if sigma_px <= 0:
        return a
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(a, (sigma_px, sigma_px) + (0,) * (a.ndim - 2), mode="nearest", truncate=4.0)


def widen_to_steps(a0: int, n: int, size: int, step: int) -> tuple[int, int]:
    """The pixel interval [a0, a0 + n) of [0, size) widened to a length that is a multiple
    of ``step`` (at most ``size``), centred on it and moved inside [0, size): (start, length).
    Render windows are sized so: Mitsuba bakes the image size into the render kernels, and
    windows of a few sizes share them."""
    step = max(int(step), 1)
    m = min(int(size), -(-int(n) // step) * step)
    return max(0, min(int(a0) - (m - int(n)) // 2, int(size) - m)), m
