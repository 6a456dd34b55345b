"""Image files: PNG/JPEG (sRGB, 8-bit) and OpenEXR (linear float).

Inside the program an image is always *linear* float32 RGB, shape (H, W, 3), row 0 at
the top.  sRGB exists only at the file boundary: :func:`read_image` decodes 8-bit sRGB
and :func:`write_png` encodes it, with the curve of IEC 61966-2-1 computed as
colour-science's ``cctf_decoding(x, 'sRGB')`` and ``cctf_encoding`` compute it (the same
bits, without importing colour-science).  EXR files are already linear and are read/written as float32.

EXR layout written by :func:`write_exr`: the main image in channels ``R``, ``G``, ``B``;
each extra 3-channel layer ``name`` (H, W, 3) in ``name.R/.G/.B`` (``name.X/.Y/.Z``
for normals, i.e. names containing "normal" or ``nn``); each 1-channel layer (H, W)
in a channel called ``name`` (e.g. ``depth``, ``mask``).  :func:`read_exr` groups the
channels back the same way.

All writes are atomic: the file is written next to its destination under a temporary
name and moved over it with ``os.replace``, so a failed write never clobbers an existing
good file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_output
from .errors import InputFileError

__all__ = ["read_image", "exif_orientation", "write_png", "write_exr", "read_exr", "srgb_decode", "srgb_encode", "to_srgb8",
           "atomic_output", "MIN_IMAGE_SIDE", "MAX_IMAGE_SIDE"]

MIN_IMAGE_SIDE = 32
"""Smallest accepted image side in pixels (smaller images cannot hold a usable face)."""
MAX_IMAGE_SIDE = 8192
"""Largest accepted image side in pixels (larger ones would exhaust memory when fitting)."""


# ---------------------------------------------------------------- helpers
SRGB_LINEAR_KNEE = 0.0031308
"""Linear value below which the sRGB curve (IEC 61966-2-1:1999) is a straight line."""


def _spow(a: np.ndarray, p: float) -> np.ndarray:
    """sign(a) |a|^p (colour-science's ``spow``: no NaN for negative values)."""
    return np.sign(a) * np.abs(a) ** p


def srgb_encode(linear) -> np.ndarray:
    """Linear values -> sRGB-encoded values (IEC 61966-2-1:1999), not clipped.

    Computed in float64 exactly as colour-science's ``cctf_encoding(x, 'sRGB')``
    (``eotf_inverse_sRGB``) does, which gives the same bits (``tests/test_io_mesh_image.py``
    compares them); importing colour-science itself took 1-2.4 s of every command's start-up
    (it imports matplotlib and scipy.interpolate).  Returns float32 of the input's shape.
    """
    L = np.asarray(linear, np.float64)
    return np.asarray(np.where(L <= SRGB_LINEAR_KNEE, L * 12.92, 1.055 * _spow(L, 1 / 2.4) - 0.055), np.float32)


_SRGB_ENCODED_KNEE = SRGB_LINEAR_KNEE * 12.92
"""The encoded value of the knee (colour-science's ``eotf_inverse_sRGB(0.0031308)``)."""


def srgb_decode(encoded) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear values (IEC 61966-2-1:1999), as
    colour-science's ``cctf_decoding(x, 'sRGB')`` (``eotf_sRGB``) computes them (see
    :func:`srgb_encode`).  Returns float32 of the input's shape."""
    V = np.asarray(encoded, np.float64)
    return np.asarray(np.where(_SRGB_ENCODED_KNEE >= V, V / 12.92, _spow((V + 0.055) / 1.055, 2.4)), np.float32)


def to_srgb8(linear) -> np.ndarray:
    """Linear values -> sRGB 8-bit uint8 (clipped to [0, 1] first, rounded to the nearest)."""
    x = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.clip(np.rint(srgb_encode(x).astype(np.float64) * 255.0), 0, 255).astype(np.uint8)


def _check_size(path: Path, h: int, w: int) -> None:
    if min(h, w) < MIN_IMAGE_SIDE:
        raise InputFileError(path, f"an image at least {MIN_IMAGE_SIDE} pixels on each side",
                             f"{w}x{h} pixels (too small to hold a face)")
    if max(h, w) > MAX_IMAGE_SIDE:
        raise InputFileError(path, f"an image at most {MAX_IMAGE_SIDE} pixels on each side",
                             f"{w}x{h} pixels (downscale it first)")


# ------------------------------------------------------------------ reading
EXIF_ORIENTATION_TAG = 0x0112
"""The EXIF Orientation tag: 1 = upright; 2-8 = mirrored and/or rotated (phones store the
sensor's pixels and this tag instead of rotating the pixels)."""


def exif_orientation(path) -> int:
    """The EXIF Orientation value of an image file (1 when absent, unreadable or not EXIF).

    :func:`read_image` applies it, as photo viewers do, so landmarks drawn on the photo as
    displayed match the pixels; record this value next to results made from the image.
    """
    from PIL import Image

    try:
        with Image.open(path) as im:
            v = im.getexif().get(EXIF_ORIENTATION_TAG, 1)
    except Exception:  # any unreadable file: read_image reports it properly
        return 1
    try:
        v = int(v)
    except (TypeError, ValueError):
        return 1
    return v if 1 <= v <= 8 else 1


def _upright(im):
    """The image as displayed: EXIF orientation applied (Pillow's ``ImageOps.exif_transpose``)."""
    from PIL import ImageOps

    try:
        orientation = int(im.getexif().get(EXIF_ORIENTATION_TAG, 1))
    except (TypeError, ValueError):
        orientation = 1
    if orientation in (2, 3, 4, 5, 6, 7, 8):
        return ImageOps.exif_transpose(im)
    return im


def _png_bit_depth(path: Path) -> int | None:
    """Bit depth per sample from a PNG's IHDR chunk, or None when not a PNG.

    Needed because Pillow silently reduces 16-bit RGB PNGs to 8 bits.
    """
    with open(path, "rb") as f:
        head = f.read(26)
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int(head[24])


def read_image(path, *, allow_grey: bool = False) -> np.ndarray:
    """Read a photograph as linear RGB.

    PNG/JPEG (and other 8-bit formats Pillow reads) are treated as sRGB-encoded and
    decoded to linear; ``.exr`` is read as linear already (its ``R, G, B`` channels).
    An EXIF Orientation tag is applied (the pixels are returned as a viewer shows them;
    :func:`exif_orientation` tells which value was applied).

    Args:
        path: the image file.
        allow_grey: accept a single-channel image and replicate it into R, G and B.
    Returns:
        (H, W, 3) float32 linear RGB, row 0 at the top.
    Raises:
        InputFileError: missing or unreadable file, grey image (unless ``allow_grey``),
            an alpha channel, 16-bit or float PNG/TIFF data, or a side smaller than
            ``MIN_IMAGE_SIDE`` / larger than ``MAX_IMAGE_SIDE`` pixels.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "an image file (PNG, JPEG or EXR)", "no such file")
    if path.suffix.lower() == ".exr":
        return _read_exr_photo(path, allow_grey)
    from PIL import Image, UnidentifiedImageError

    depth = _png_bit_depth(path)
    if depth is not None and depth > 8:
        raise InputFileError(path, "an 8-bit image",
                             f"a {depth}-bit PNG; convert it to 8-bit sRGB (or give a linear .exr)")
    try:
        with Image.open(path) as im_file:
            data = _rgb8(path, _upright(im_file), allow_grey)
    except InputFileError:
        raise
    except Image.DecompressionBombError as e:
        raise InputFileError(path, f"an image at most {MAX_IMAGE_SIDE} pixels on each side",
                             f"a huge image ({e})") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise InputFileError(path, "a readable PNG, JPEG or EXR image",
                             f"unreadable or corrupt data ({type(e).__name__}: {e})") from None
    if data.ndim != 3 or data.shape[2] != 3:
        raise InputFileError(path, "an RGB image", f"pixel data of shape {data.shape}")
    return srgb_decode(data.astype(np.float32) / 255.0)


def _read_exr_photo(path: Path, allow_grey: bool) -> np.ndarray:
    """A linear photo from an EXR's R, G, B channels (or its one grey channel with ``allow_grey``)."""
    layers = read_exr(path)
    if "rgb" not in layers:
        grey = [k for k, v in layers.items() if v.ndim == 2]
        if allow_grey and len(grey) == 1:
            img = np.repeat(layers[grey[0]][..., None], 3, axis=2)
        else:
            raise InputFileError(path, "an EXR image with R, G and B channels", f"layers {sorted(layers)}")
    else:
        img = layers["rgb"]
    _check_size(path, *img.shape[:2])
    bad = ~np.isfinite(img)
    if bad.any():
        raise InputFileError(path, "finite pixel values", f"{int(bad.any(axis=-1).sum())} pixels with NaN or "
                             "infinity")
    return np.ascontiguousarray(img, np.float32)


def _rgb8(path: Path, im, allow_grey: bool) -> np.ndarray:
    """(H, W, 3) uint8 sRGB of an opened Pillow image; refuses alpha, 16-bit data and (unless
    ``allow_grey``) grey images, each with a message saying what to do."""
    mode = im.mode
    w, h = im.size
    _check_size(path, h, w)
    if mode in ("RGBA", "LA", "RGBa", "La", "PA"):
        raise InputFileError(path, "an RGB image without transparency",
                             f"a {mode} image with an alpha channel (drop the alpha channel, "
                             "e.g. flatten it onto a background, and save as RGB)")
    if mode == "P" and "transparency" in im.info:
        raise InputFileError(path, "an RGB image without transparency",
                             "a palette image with a transparent colour (drop the alpha channel and save as RGB)")
    if mode in ("I;16", "I;16B", "I;16L", "I;16N", "I", "F") or mode.startswith("I;16"):
        raise InputFileError(path, "an 8-bit image", f"16-bit or 32-bit data (mode {mode}); convert it to 8-bit "
                                                     "sRGB (or give a linear .exr)")
    if mode in ("1", "L"):
        if not allow_grey:
            raise InputFileError(path, "a colour (RGB) image",
                                 f"a grey image (mode {mode}); pass --allow-grey (allow_grey=True "
                                 "from Python) to use it with the same value in R, G and B")
        return np.repeat(np.asarray(im.convert("L"), dtype=np.uint8)[..., None], 3, axis=2)
    return np.asarray(im.convert("RGB"), dtype=np.uint8)  # RGB, palette, CMYK, YCbCr ... -> 8-bit RGB


# ------------------------------------------------------------------ writing
def _check_rgb(rgb, what: str = "image") -> np.ndarray:
    a = np.asarray(rgb, dtype=np.float32)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{what} must be (H, W, 3) RGB, got shape {a.shape}")
    return a


PNG_COMPRESS_LEVEL = 3
"""zlib level of the PNGs written (Pillow's default is 6): measured on a fit folder's
1024^2 albedo 0.093 s and 421 KB against 0.275 s and 345 KB (lit.png 0.10 s / 578 KB
against 0.26 s / 499 KB; level 1: 0.07 s / 464 KB); the pixels are the same."""


def write_png(path, linear_rgb) -> Path:
    """Write linear RGB as an 8-bit sRGB PNG (clipped to [0, 1], encoded by :func:`to_srgb8`).

    Args:
        linear_rgb: (H, W, 3) linear float RGB, or (H, W) grey.
    Returns:
        The path written.
    """
    from PIL import Image

    a = np.asarray(linear_rgb, dtype=np.float32)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    a = _check_rgb(a)
    if not np.all(np.isfinite(a)):
        raise ValueError("image contains NaN or infinity; refusing to write it")
    data = to_srgb8(a)
    path = Path(path)
    with atomic_output(path, ".png") as tmp:
        Image.fromarray(data, "RGB").save(tmp, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    return path


def _layer_suffixes(name: str) -> tuple[str, str, str]:
    low = name.lower()
    return ("X", "Y", "Z") if ("normal" in low or low == "nn") else ("R", "G", "B")


def write_exr(path, rgb, channels: dict[str, np.ndarray] | None = None) -> Path:
    """Write a linear float32 EXR (ZIP compression) with optional extra layers.

    Args:
        rgb: (H, W, 3) linear RGB -> channels ``R, G, B``.
        channels: extra layers by name: (H, W, 3) arrays (albedo, normals ...) become
            ``name.R/.G/.B`` (``name.X/.Y/.Z`` for normals), (H, W) arrays (depth,
            mask ...) a channel ``name``.
    Returns:
        The path written.
    """
    import OpenEXR

    a = _check_rgb(rgb)
    h, w = a.shape[:2]
    out: dict[str, np.ndarray] = {c: np.ascontiguousarray(a[..., i]) for i, c in enumerate("RGB")}
    for name, arr in (channels or {}).items():
        if not name or name in ("R", "G", "B", "rgb"):
            raise ValueError(f"extra EXR channel name {name!r} clashes with the main image")
        v = np.asarray(arr, dtype=np.float32)
        if v.shape[:2] != (h, w) or v.ndim not in (2, 3) or (v.ndim == 3 and v.shape[2] not in (1, 3)):
            raise ValueError(f"EXR layer {name!r} must be ({h}, {w}) or ({h}, {w}, 3), got {v.shape}")
        if v.ndim == 3 and v.shape[2] == 1:
            v = v[..., 0]
        if v.ndim == 2:
            out[name] = np.ascontiguousarray(v)
        else:
            for i, s in enumerate(_layer_suffixes(name)):
                out[f"{name}.{s}"] = np.ascontiguousarray(v[..., i])
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    path = Path(path)
    with atomic_output(path, ".exr") as tmp:
        with OpenEXR.File(header, out) as f:
            f.write(str(tmp))
    return path


_GROUP_ORDERS = (("R", "G", "B"), ("X", "Y", "Z"), ("U", "V", "W"))


def read_exr(path) -> dict[str, np.ndarray]:
    """Read every layer of a (single-part, scanline or tiled) EXR as float32.

    Returns:
        A dict: ``"rgb"`` (H, W, 3) for the main ``R, G, B`` channels (plus ``"alpha"``
        (H, W) if there is an ``A``); each layer ``name.R/.G/.B`` (or ``.X/.Y/.Z``) as
        ``name`` (H, W, 3); every other channel by its full name, (H, W).
    """
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "an OpenEXR image", "no such file")
    try:
        if not OpenEXR.isOpenExrFile(str(path)):
            raise InputFileError(path, "an OpenEXR image", "a file that is not OpenEXR")
        with OpenEXR.File(str(path), separate_channels=True) as f:
            raw = {name: np.asarray(ch.pixels, dtype=np.float32) for name, ch in f.channels().items()}
    except InputFileError:
        raise
    except Exception as e:  # the binding raises plain RuntimeError/Exception on damage
        raise InputFileError(path, "a readable OpenEXR image", f"corrupt data ({e})") from None
    result: dict[str, np.ndarray] = {}
    used: set[str] = set()
    prefixes = sorted({n.rsplit(".", 1)[0] if "." in n else "" for n in raw})
    for prefix in prefixes:
        for order in _GROUP_ORDERS:
            names = [f"{prefix}.{c}" if prefix else c for c in order]
            if all(n in raw for n in names):
                key = prefix if prefix else "rgb"
                if key in result:
                    continue
                result[key] = np.stack([raw[n] for n in names], axis=-1)
                used.update(names)
                break
    for name, v in raw.items():
        if name in used:
            continue
        result["alpha" if name == "A" else name] = v
    return result
