"""A synthetic, physically grounded colour (albedo) model of facial skin.

No redistributable database of registered face albedos exists, so the default model's
colour space is *built* from a biophysical skin model instead of measured exemplars:

1. **Skin optics** (per wavelength, 380-780 nm in 10 nm steps).  Two layers:

   * an epidermis of thickness ``d_e`` holding melanin at volume fraction ``C_m`` (a mix
     of eumelanin and pheomelanin) over bloodless tissue;
   * a semi-infinite dermis holding blood at volume fraction ``C_h`` with oxygen
     saturation ``s`` over bloodless tissue.

   Both are Kubelka–Munk media with ``K = 2 mu_a`` and ``S = mu_s'``: the epidermis a
   finite layer (reflectance R_e, transmittance T_e), the dermis semi-infinite,
   ``R_d = 1 + K/S - sqrt((K/S)^2 + 2 K/S)``; the layers combine as
   ``R = R_e + T_e^2 R_d / (1 - R_e R_d)``.  Specular surface reflection is not part of
   an albedo (the renderer adds it).

2. **Colour**: ``R(lambda)`` under CIE illuminant D65 with the CIE 1931 2° observer →
   XYZ (normalised so a perfect white diffuser has Y = 1) → linear sRGB (sRGB's white is
   D65, so no adaptation); all tables from colour-science.

3. **Faces**: each synthetic exemplar draws global chromophore levels from a population
   spanning very light to very dark skin, then modulates them with smooth regional fields
   on the mesh (redder lips, flushed cheeks, red nose tip, darker eyelids, hair-coloured
   eyebrows, optional beard shadow) and random low-frequency variation.

4. **PCA** of the exemplars' per-vertex linear RGB vectors
   (:func:`~mitsuface.model.pca.pca_from_data`) gives the colour :class:`PcaModel`.

Spectra and their sources (lambda in nm, absorption coefficients mu_a in 1/cm):

* eumelanin ``mu_a = 6.6e11 lambda^-3.33`` and pheomelanin ``mu_a = 2.9e14 lambda^-4.75``
  (S. L. Jacques, "Optical properties of biological tissues: a review", Phys. Med. Biol.
  58 (2013) R37, eqs. for melanosome interiors; also Jacques, "Skin optics", OMLC News
  1998);
* bloodless tissue baseline ``mu_a = 0.244 + 85.3 exp(-(lambda - 154) / 66.2)``
  (Jacques, "Skin optics", 1998);
* haemoglobin: molar extinction coefficients of HbO2 and Hb compiled by S. Prahl (OMLC,
  "Tabulated molar extinction coefficient for hemoglobin in water", data of Gratzer and
  Kollias), sampled here every 10 nm from the 2 nm table and interpolated log-linearly;
  ``mu_a,blood = ln(10) e (150 g/L) / (64 500 g/mol)``.  The 10 nm sampling smooths the
  narrow Q bands (542/576 nm) by a few per cent, well below what a per-vertex RGB albedo
  resolves;
* dermal reduced scattering ``mu_s' = 2e5 lambda^-1.5 + 2e12 lambda^-4`` (Mie + Rayleigh,
  Jacques, "Skin optics", 1998).

Two numbers are calibrated rather than taken from the literature: the epidermal thickness
(45 µm, within the 40-60 µm of facial skin) and the epidermal scattering (0.67 of the
dermal mu_s').  With them the population below spans CIELAB L* ~ 31-79, a* ~ 5-17,
b* ~ 8-25 (1st-99th percentiles of the global skin colours, very dark to very light
skin), close to published skin-colour surveys, and
light skin shows the usual spectral levels (R ~ 0.4 at 450 nm, the haemoglobin "W" at
540-580 nm, ~0.7 at 650 nm).  Carotene and bilirubin are left out, so the lightest skins
are slightly less yellow than real ones.  It is a model for plausible albedos, not a
measurement: the resulting colour space is labelled synthetic in the model's metadata.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Callable

import numpy as np

from .geometry import distance_to_polyline, inside_polygon

from .pca import PcaModel, pca_from_data

__all__ = [
    "DEFAULT_SKIN_ALBEDO",
    "WAVELENGTHS_NM", "eumelanin_absorption", "pheomelanin_absorption", "baseline_absorption",
    "blood_absorption", "dermal_scattering", "skin_reflectance", "reflectance_to_linear_srgb",
    "skin_albedo", "melanin_for_luminance", "SkinPopulation", "face_region_weights",
    "sample_albedo_exemplars", "build_color_model",
]

DEFAULT_SKIN_ALBEDO = (0.45, 0.30, 0.24)
"""Linear RGB albedo used as the constant colour of a model without a colour model: a
plausible mid skin tone (sRGB roughly (178, 149, 135))."""

WAVELENGTHS_NM = np.arange(380.0, 781.0, 10.0)
"""(41,) wavelengths of the spectral computation, nm (10 nm: CIE's coarsest recommended
step; albedos differ from a 5 nm computation by < 0.002)."""

# Prahl's molar extinction coefficients [cm^-1 / (mol/L)], every 10 nm:
#   lambda,   HbO2,     Hb
_HAEMOGLOBIN_TABLE = np.array([
    (380, 109564, 145232), (390, 167748, 167780), (400, 266232, 223296),
    (410, 466840, 303956), (420, 480360, 407560), (430, 246072, 528600),
    (440, 102580, 413280), (450, 62816, 103292), (460, 44480, 23388.8),
    (470, 33209.2, 16156.4), (480, 26629.2, 14550), (490, 23684.4, 16684),
    (500, 20932.8, 20862), (510, 20035.2, 25773.6), (520, 24202.4, 31589.6),
    (530, 39956.8, 39036.4), (540, 53236, 46592), (550, 43016, 53412),
    (560, 32613.2, 53788), (570, 44496, 45072), (580, 50104, 37020),
    (590, 14400.8, 28324.4), (600, 3200, 14677.2), (610, 1506, 9443.6),
    (620, 942, 6509.6), (630, 610, 5148.8), (640, 442, 4345.2),
    (650, 368, 3750.12), (660, 319.6, 3226.56), (670, 294, 2795.12),
    (680, 277.6, 2407.92), (690, 276, 2051.96), (700, 290, 1794.28),
    (710, 314, 1540.48), (720, 348, 1325.88), (730, 390, 1102.2),
    (740, 446, 1115.88), (750, 518, 1405.24), (760, 586, 1548.52),
    (770, 650, 1311.88), (780, 710, 1075.44),
], dtype=np.float64)
_BLOOD_HB_G_PER_L = 150.0      # haemoglobin in whole blood
_HB_G_PER_MOL = 64500.0        # gram molecular weight used by Prahl's table
EPIDERMIS_THICKNESS_CM = 0.0045  # 45 µm (facial epidermis: ~40 µm eyelids to ~60 µm cheeks)
EPIDERMIS_SCATTERING = 0.67      # epidermal mu_s' relative to the dermal one (calibrated, see above)


# ----------------------------------------------------------------------------- spectra
def eumelanin_absorption(wavelength_nm) -> np.ndarray:
    """mu_a of the melanosome interior, eumelanin, 1/cm (Jacques 2013)."""
    lam = np.asarray(wavelength_nm, np.float64)
    return 6.6e11 * lam ** -3.33


def pheomelanin_absorption(wavelength_nm) -> np.ndarray:
    """mu_a of the melanosome interior, pheomelanin, 1/cm (Jacques 2013)."""
    lam = np.asarray(wavelength_nm, np.float64)
    return 2.9e14 * lam ** -4.75


def baseline_absorption(wavelength_nm) -> np.ndarray:
    """mu_a of bloodless, melanin-free skin tissue, 1/cm (Jacques 1998)."""
    lam = np.asarray(wavelength_nm, np.float64)
    return 0.244 + 85.3 * np.exp(-(lam - 154.0) / 66.2)


def blood_absorption(wavelength_nm, saturation=0.75) -> np.ndarray:
    """mu_a of whole blood (150 g/L haemoglobin), 1/cm, at oxygen saturation ``saturation``.

    Log-linear interpolation of Prahl's table (10 nm steps); ``saturation`` broadcasts
    against the wavelengths (give it a trailing axis of size 1 for per-vertex values).
    """
    lam = np.asarray(wavelength_nm, np.float64)
    t = _HAEMOGLOBIN_TABLE
    e_oxy = np.exp(np.interp(lam, t[:, 0], np.log(t[:, 1])))
    e_deoxy = np.exp(np.interp(lam, t[:, 0], np.log(t[:, 2])))
    s = np.asarray(saturation, np.float64)
    e = s * e_oxy + (1.0 - s) * e_deoxy
    return np.log(10.0) * e * _BLOOD_HB_G_PER_L / _HB_G_PER_MOL


def dermal_scattering(wavelength_nm) -> np.ndarray:
    """Reduced scattering coefficient mu_s' of the dermis, 1/cm (Jacques 1998)."""
    lam = np.asarray(wavelength_nm, np.float64)
    return 2e5 * lam ** -1.5 + 2e12 * lam ** -4.0


def _kubelka_munk_layer(k: np.ndarray, s: np.ndarray, thickness: float):
    """Reflectance and transmittance of a finite Kubelka–Munk layer (no backing)."""
    a = 1.0 + k / s
    b = np.sqrt(a * a - 1.0)
    bsd = np.minimum(b * s * thickness, 50.0)
    sh, ch = np.sinh(bsd), np.cosh(bsd)
    den = a * sh + b * ch
    return sh / den, b / den


def skin_reflectance(melanin, haemoglobin, *, eumelanin_fraction=0.8, saturation=0.75,
                     epidermis_cm: float = EPIDERMIS_THICKNESS_CM,
                     wavelength_nm: np.ndarray = WAVELENGTHS_NM) -> np.ndarray:
    """Diffuse spectral reflectance (albedo) of the two-layer skin model.

    Epidermis: a Kubelka–Munk layer with ``K = 2 mu_a,e`` and ``S = EPIDERMIS_SCATTERING
    * mu_s',d``; dermis: semi-infinite, ``K = 2 mu_a,d``, ``S = mu_s',d``; combined with
    the two-layer KM formula ``R = R_e + T_e^2 R_d / (1 - R_e R_d)``.

    Args:
        melanin: epidermal melanosome volume fraction C_m, any shape (e.g. (n,)),
            typically 0.01 (very light) to 0.45 (very dark).
        haemoglobin: dermal blood volume fraction C_h, same shape, typically 0.005-0.07.
        eumelanin_fraction: share of eumelanin in the melanin (rest pheomelanin).
        saturation: oxygen saturation of the blood, 0..1.
        epidermis_cm: epidermis thickness, cm.
    Returns:
        (..., L) reflectance in [0, 1] at ``wavelength_nm``.
    """
    lam = np.asarray(wavelength_nm, np.float64)
    cm = np.asarray(melanin, np.float64)[..., None]
    ch = np.asarray(haemoglobin, np.float64)[..., None]
    beta = np.asarray(eumelanin_fraction, np.float64)[..., None]
    sat = np.asarray(saturation, np.float64)[..., None]
    base = baseline_absorption(lam)
    mel = beta * eumelanin_absorption(lam) + (1.0 - beta) * pheomelanin_absorption(lam)
    mua_e = cm * mel + (1.0 - cm) * base
    mua_d = ch * blood_absorption(lam, sat) + (1.0 - ch) * base
    mus = dermal_scattering(lam)
    r_e, t_e = _kubelka_munk_layer(2.0 * mua_e, EPIDERMIS_SCATTERING * mus, epidermis_cm)
    ks = 2.0 * mua_d / mus
    r_d = 1.0 + ks - np.sqrt(ks * ks + 2.0 * ks)
    return np.clip(r_e + t_e * t_e * r_d / (1.0 - r_e * r_d), 0.0, 1.0)


@lru_cache(maxsize=4)
def _spectral_to_rgb_matrix(wavelengths: tuple[float, ...]) -> np.ndarray:
    """(L, 3) matrix: linear sRGB = R(lambda) @ M under D65, CIE 1931 2°, white -> (1,1,1)."""
    import colour

    lam = np.asarray(wavelengths, np.float64)
    step = float(lam[1] - lam[0])
    shape = colour.SpectralShape(float(lam[0]), float(lam[-1]), step)
    cmfs = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"].copy().align(shape)
    illuminant = colour.SDS_ILLUMINANTS["D65"].copy().align(shape)
    xyz_bar = cmfs.values  # (L, 3)
    s = illuminant.values  # (L,)
    w = s[:, None] * xyz_bar
    w /= np.sum(s * xyz_bar[:, 1])  # perfect white diffuser: Y = 1
    m = np.asarray(colour.RGB_COLOURSPACES["sRGB"].matrix_XYZ_to_RGB, np.float64)
    return w @ m.T


def reflectance_to_linear_srgb(reflectance: np.ndarray, wavelength_nm: np.ndarray = WAVELENGTHS_NM) -> np.ndarray:
    """Spectral reflectance (..., L) -> linear sRGB albedo (..., 3) under D65 (not clipped)."""
    m = _spectral_to_rgb_matrix(tuple(float(x) for x in np.asarray(wavelength_nm)))
    return np.asarray(reflectance, np.float64) @ m


def skin_albedo(melanin, haemoglobin, **kwargs) -> np.ndarray:
    """Linear sRGB albedo (..., 3) of skin with the given chromophores (see skin_reflectance)."""
    return reflectance_to_linear_srgb(skin_reflectance(melanin, haemoglobin, **kwargs))


# ------------------------------------------------------------------- the population
@dataclass(frozen=True)
class SkinPopulation:
    """Ranges from which synthetic exemplars draw their global skin parameters.

    Melanin is drawn through the luminance Y of a reference skin (see
    :func:`melanin_for_luminance`): Y is normal, centred between the Y of the darkest and
    the lightest skin of ``melanin_range`` with a fifth of that span as its standard
    deviation, and clipped to the span (so the extremes lie at +-2.5 std).  Light, medium
    and dark skin are all represented, and the distribution is symmetric and bell-shaped
    in the linear RGB the PCA works in, so the PCA's Gaussian reproduces it: a skewed
    (e.g. log-uniform) or flat draw makes the Gaussian overshoot the dark end, where blue
    albedo is already near zero, into impossible colours.  (A linear model of a curved
    set still leaves it a little: in the far dark tail of the prior, first colour
    coefficient below about -2, colours turn too saturated, red-brown.)  Blood is drawn
    log-uniformly.
    Defaults follow Jacques' skin optics notes (melanosome fraction 1.3-6.3 % light, 11-16 % medium,
    18-43 % dark; dermal blood 0.2-7 %).

    Attributes:
        melanin_range: (low, high) epidermal melanosome volume fraction.
        haemoglobin_range: (low, high) dermal blood volume fraction.
        saturation_range: (low, high) oxygen saturation.
        eumelanin_range: (low, high) eumelanin share for the lightest skin; darker skin
            moves towards ``eumelanin_dark``.
        eumelanin_dark: eumelanin share of the darkest skin.
        regional_scale: multiplies all regional contrasts (lips, cheeks, ...).
        noise_log_std: std of the low-frequency random variation of log C_m and log C_h.
        noise_fields: how many fixed smooth fields (random plane waves, 50-160 mm
            wavelength) the variation combines with random weights per exemplar; a small
            number keeps the variation low-dimensional, so the PCA captures it in a few
            components instead of spreading it as noise over all of them.
        beard_probability: share of exemplars with a beard shadow.
    """

    melanin_range: tuple[float, float] = (0.012, 0.40)
    haemoglobin_range: tuple[float, float] = (0.008, 0.05)
    saturation_range: tuple[float, float] = (0.65, 0.85)
    eumelanin_range: tuple[float, float] = (0.55, 0.85)
    eumelanin_dark: float = 0.95
    regional_scale: float = 1.0
    noise_log_std: float = 0.12
    noise_fields: int = 4
    beard_probability: float = 0.35

    def __post_init__(self) -> None:
        for name in ("melanin_range", "haemoglobin_range", "saturation_range", "eumelanin_range"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi <= 1:
                raise ValueError(f"SkinPopulation.{name} must satisfy 0 < low <= high <= 1, got {(lo, hi)}")


# ------------------------------------------------------------------ regional fields
def _mesh_neighbours(triangles: np.ndarray, n: int):
    """Edge list (both directions) and vertex degrees of a triangle mesh."""
    t = np.asarray(triangles, np.int64)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    deg = np.bincount(src, minlength=n).astype(np.float64)
    return src, dst, deg


def _smooth(values: np.ndarray, src, dst, deg, iterations: int) -> np.ndarray:
    """Umbrella-operator smoothing of per-vertex values (soft region borders)."""
    v = np.asarray(values, np.float64).copy()
    for _ in range(iterations):
        acc = np.zeros_like(v)
        np.add.at(acc, src, v[dst])
        v = 0.5 * v + 0.5 * acc / np.maximum(deg, 1.0)
    return v


def face_region_weights(vertices: np.ndarray, triangles: np.ndarray, ibug68: np.ndarray) -> dict[str, np.ndarray]:
    """Soft per-vertex weights (0..1) of the regions whose skin colour differs.

    Regions are placed from the 68 iBUG landmarks on a mesh in the model frame (mm; x to
    the subject's left, y up, z out of the face) and smoothed on the mesh:

    * ``lips``: inside the outer lip contour (landmarks 48-59), frontal projection;
    * ``cheeks``: 16 mm Gaussians on the cheek apples (between landmarks 1/15 and the
      nose wings 31/35, raised towards the eyes);
    * ``nose``: 8 mm Gaussian at the tip (30) and 6 mm at the wings (31, 35);
    * ``eyelids``: falls off over ~7 mm from the eye contours (36-41, 42-47);
    * ``brows``: a 9 mm-wide band just below the brow landmarks (17-21, 22-26), tapering
      towards the temples — where eyebrow hair grows;
    * ``beard``: below a line from under the nose (midline) to the jaw landmarks 1/15
      (sides): upper lip, chin, jaw and the neck stub, not the lips or nose;
    * ``forehead``: above the brows (slightly more sun-tanned);
    * ``ears``: beyond the jaw's upper ends (landmarks 0, 16), behind the face, between
      12 mm above landmarks 0/16 and 12 mm below 2/14.

    Args:
        vertices: (n, 3) mesh (e.g. the shape mean), mm.
        triangles: (F, 3) vertex ids.
        ibug68: (68,) vertex ids of the iBUG landmarks.
    Returns:
        dict name -> (n,) float64 in [0, 1].
    """
    V = np.asarray(vertices, np.float64)
    lm = V[np.asarray(ibug68, np.int64)]
    n = V.shape[0]
    src, dst, deg = _mesh_neighbours(triangles, n)

    def gauss(centre, sigma):
        return np.exp(-0.5 * np.sum((V - centre) ** 2, axis=1) / sigma**2)

    out: dict[str, np.ndarray] = {}
    front = V[:, 2] > lm[[0, 16], 2].mean()  # in front of the jaw's upper ends
    inside_lips = inside_polygon(V, lm[48:60]) & (V[:, 2] > lm[[48, 54], 2].min() - 12.0)
    out["lips"] = np.clip(_smooth(inside_lips.astype(float), src, dst, deg, 4), 0, 1)
    cheeks = np.zeros(n)
    for jaw, wing, eye in ((1, 31, 39), (15, 35, 42)):
        c = 0.40 * lm[jaw] + 0.40 * lm[wing] + 0.20 * lm[eye]
        c = V[np.argmin(np.linalg.norm(V - c, axis=1))]  # onto the surface
        cheeks = np.maximum(cheeks, gauss(c, 16.0))
    out["cheeks"] = cheeks * front
    out["nose"] = np.maximum.reduce([gauss(lm[30], 8.0), gauss(lm[31], 6.0), gauss(lm[35], 6.0)])
    d_eye = np.minimum(distance_to_polyline(V, lm[36:42], closed=True),
                       distance_to_polyline(V, lm[42:48], closed=True))
    out["eyelids"] = np.exp(-0.5 * (d_eye / 7.0) ** 2) * front
    brow_w = _brow_band(V, lm) * front
    out["brows"] = np.clip(_smooth(brow_w, src, dst, deg, 2), 0, 1)
    below_line = _below_beard_line(V, lm)
    beard = below_line * (1.0 - out["lips"]) * (1.0 - np.clip(out["nose"] * 1.5, 0, 1)) * front
    out["beard"] = np.clip(_smooth(beard, src, dst, deg, 3), 0, 1)
    brow_top = lm[17:27, 1].max()
    out["forehead"] = np.clip((V[:, 1] - brow_top) / 25.0, 0.0, 1.0) * front
    ear_top, ear_bottom = lm[[0, 16], 1].mean() + 12.0, lm[[2, 14], 1].mean() - 12.0
    ears = (np.clip((np.abs(V[:, 0]) - np.abs(lm[[0, 16], 0]).mean() + 8.0) / 8.0, 0, 1)
            * np.clip((lm[[0, 16], 2].mean() + 10.0 - V[:, 2]) / 10.0, 0, 1)
            * np.clip((ear_top - V[:, 1]) / 8.0, 0, 1) * np.clip((V[:, 1] - ear_bottom) / 8.0, 0, 1))
    out["ears"] = np.clip(_smooth(ears, src, dst, deg, 3), 0, 1)
    return out


def _brow_band(V: np.ndarray, lm: np.ndarray) -> np.ndarray:
    """(n,) where eyebrow hair grows: a band just below each brow's landmarks, thinner towards
    the temple, above the eyes."""
    eye_height = lm[36:48, 1].mean()
    brow_w = np.zeros(V.shape[0])
    for ids in (range(17, 22), range(22, 27)):
        line = lm[list(ids)] - np.array([0.0, 4.5, 0.0])  # the brow hair lies below the landmarks
        d = distance_to_polyline(V, line)
        # taper: thinner towards the temple end of each brow
        outer = lm[17] if ids.start == 17 else lm[26]
        inner = lm[21] if ids.start == 17 else lm[22]
        along = np.clip(np.sum((V - inner) * (outer - inner), axis=1) / np.sum((outer - inner) ** 2), 0, 1)
        width = 4.5 - 1.5 * along
        band = 1.0 - np.clip((d - width) / 1.8, 0.0, 1.0)
        brow_w = np.maximum(brow_w, band * (V[:, 1] > eye_height + 4.0))
    return brow_w


def _below_beard_line(V: np.ndarray, lm: np.ndarray) -> np.ndarray:
    """(n,) 1 below the beard line: from under the nose at the midline up to the jaw contour's
    landmark 1/15 at the sides (sideburns), thinned on the outer cheeks above the jaw angle."""
    half_width = np.abs(lm[[1, 15], 0]).mean()
    frac = np.clip(np.abs(V[:, 0] - lm[27, 0]) / half_width, 0.0, 1.0)
    line_y = (1 - frac) * (lm[33, 1] - 2.0) + frac * lm[[1, 15], 1].mean()
    below_line = 1.0 - np.clip((V[:, 1] - line_y) / 6.0, 0.0, 1.0)
    return below_line * (1.0 - (np.clip((frac - 0.55) / 0.45, 0.0, 1.0)
                                * np.clip((V[:, 1] - lm[[4, 12], 1].mean()) / 25.0, 0.0, 1.0)))


def _random_field(vertices: np.ndarray, rng: np.random.Generator, n_waves: int = 8,
                  wavelength_mm: tuple[float, float] = (50.0, 160.0)) -> np.ndarray:
    """A smooth random field on the vertices, unit variance over random draws (n,)."""
    V = np.asarray(vertices, np.float64)
    d = rng.standard_normal((n_waves, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    k = 2 * np.pi / rng.uniform(*wavelength_mm, n_waves)
    ph = rng.uniform(0, 2 * np.pi, n_waves)
    return np.sqrt(2.0 / n_waves) * np.cos((V @ d.T) * k + ph).sum(axis=1)


def _reference_luminance(melanin) -> np.ndarray:
    """Y (0..1) of skin with the given melanin and reference blood (2 %, 75 % saturated)."""
    import colour

    rgb = skin_albedo(np.asarray(melanin, np.float64), np.full(np.shape(melanin), 0.02), eumelanin_fraction=0.75)
    m = np.asarray(colour.RGB_COLOURSPACES["sRGB"].matrix_RGB_to_XYZ, np.float64)
    return rgb @ m[1]


def melanin_for_luminance(luminance, melanin_range: tuple[float, float] = (0.012, 0.40)) -> np.ndarray:
    """Inverse of the reference skin's luminance Y(C_m) on ``melanin_range`` (monotone)."""
    grid = np.exp(np.linspace(np.log(melanin_range[0]), np.log(melanin_range[1]), 256))
    y = _reference_luminance(grid)  # decreasing
    return np.interp(np.asarray(luminance, np.float64), y[::-1], grid[::-1])


def _log_uniform(rng, lo, hi):
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def sample_albedo_exemplars(vertices: np.ndarray, triangles: np.ndarray, ibug68: np.ndarray,
                            rng: np.random.Generator, n_exemplars: int = 500,
                            population: SkinPopulation = SkinPopulation(),
                            progress: Callable[[str, float], None] | None = None) -> tuple[np.ndarray, list[dict]]:
    """Synthetic per-vertex albedo exemplars.

    Per exemplar: global C_m (bell-shaped in luminance, see :class:`SkinPopulation`), C_h
    (log-uniform), saturation and eumelanin share; then per
    vertex ``log C = log C_global + sum_r w_r(v) a_r + noise(v)`` with the regional
    contrasts a_r drawn around these means (natural logs):

    ========== =============== ================ ===============================
    region     melanin          haemoglobin      other
    ========== =============== ================ ===============================
    lips       -0.30 (thinner)  +1.6 +- 0.25 (~x5)
    cheeks     0                +0.2 .. +0.9     (flush, random per face)
    nose       0                +0.45
    eyelids    +0.25            +0.15            saturation -0.10 (bluish)
    forehead   +0.10            0
    ears       0                +0.35
    ========== =============== ================ ===============================

    Eyebrow hair replaces the skin colour with weight ``brows * density`` (density
    0.45-0.9) by a hair albedo tied to the skin's melanin (dark brown to near black);
    a beard shadow (probability ``population.beard_probability``) blends 10-35 % of a
    dark hair colour into the beard region.

    Args:
        vertices: (n, 3) reference mesh (the shape mean), mm.
        triangles: (F, 3).
        ibug68: (68,) landmark vertex ids.
        rng: the random generator (seed it for reproducible builds).
        n_exemplars: m.
    Returns:
        ``(X, params)``: (m, 3n) float32 linear sRGB vectors (r1, g1, b1, ...) in [0, 1] and
        per exemplar the drawn global parameters.
    """
    V = np.asarray(vertices, np.float64)
    n = V.shape[0]
    regions = face_region_weights(V, triangles, ibug68)
    report = progress or (lambda stage, frac: None)
    pop = population
    X = np.zeros((n_exemplars, 3 * n), np.float32)
    params = []
    fields = np.array([_random_field(V, rng) for _ in range(pop.noise_fields)])  # (f, n)
    y_dark, y_light = _reference_luminance(np.array([pop.melanin_range[1], pop.melanin_range[0]]))

    def noise(r):
        return r.standard_normal(fields.shape[0]) @ fields / np.sqrt(max(fields.shape[0], 1))

    for i in range(n_exemplars):
        rgb, drawn = _one_exemplar(rng, regions, noise, pop, (y_dark, y_light))
        X[i] = np.clip(rgb, 0.0, 1.0).astype(np.float32).reshape(-1)
        params.append(drawn)
        if (i + 1) % 50 == 0:
            report("exemplars", (i + 1) / n_exemplars)
    return X, params


def _one_exemplar(rng: np.random.Generator, regions: dict, noise, pop: SkinPopulation, y_range) -> tuple:
    """One exemplar's (n, 3) linear albedo and its drawn global parameters (see
    :func:`sample_albedo_exemplars`; the draws are made in a fixed order, so a seed gives one model)."""
    g = pop.regional_scale
    lo_m, hi_m = pop.melanin_range
    y_dark, y_light = y_range
    y = np.clip(rng.normal(0.5 * (y_dark + y_light), (y_light - y_dark) / 5.0), y_dark, y_light)
    cm = float(melanin_for_luminance(y, pop.melanin_range))
    ch = _log_uniform(rng, *pop.haemoglobin_range)
    sat = rng.uniform(*pop.saturation_range)
    darkness = np.log(cm / lo_m) / np.log(hi_m / lo_m) if hi_m > lo_m else 0.0
    beta = (1 - darkness) * rng.uniform(*pop.eumelanin_range) + darkness * pop.eumelanin_dark
    flush = rng.uniform(0.2, 0.9)
    lip_h = rng.normal(1.6, 0.25)
    log_m = (np.log(cm) + g * (-0.30 * regions["lips"] + 0.25 * regions["eyelids"] + 0.10 * regions["forehead"])
             + pop.noise_log_std * noise(rng))
    log_h = (np.log(ch) + g * (lip_h * regions["lips"] + flush * regions["cheeks"] + 0.45 * regions["nose"]
                               + 0.15 * regions["eyelids"] + 0.35 * regions["ears"])
             + pop.noise_log_std * noise(rng))
    s = np.clip(sat - g * 0.10 * regions["eyelids"], 0.3, 0.99)
    rgb = skin_albedo(np.clip(np.exp(log_m), 0, 0.8), np.clip(np.exp(log_h), 0, 0.5),
                      eumelanin_fraction=beta, saturation=s)
    # hair: dark brown (light skin) to near black (dark skin), some individual spread
    hair_dark = np.clip(0.45 + 0.5 * darkness + rng.normal(0, 0.15), 0.0, 1.0)
    hair = (1 - hair_dark) * np.array([0.11, 0.065, 0.035]) + hair_dark * np.array([0.025, 0.018, 0.014])
    density = rng.uniform(0.45, 0.9)
    w = (regions["brows"] * density)[:, None]
    rgb = (1 - w) * rgb + w * hair
    beard = 0.0
    if rng.uniform() < pop.beard_probability:
        beard = rng.uniform(0.10, 0.35)
        wb = (regions["beard"] * beard)[:, None]
        rgb = (1 - wb) * rgb + wb * hair
    return rgb, {"melanin": cm, "haemoglobin": ch, "saturation": float(sat), "eumelanin_fraction": float(beta),
                 "cheek_flush": float(flush), "brow_density": float(density), "beard": float(beard)}


def build_color_model(vertices: np.ndarray, triangles: np.ndarray, ibug68: np.ndarray,
                      rng: np.random.Generator, *, n_exemplars: int = 500,
                      variance_fraction: float = 0.99, min_components: int = 12,
                      max_components: int = 20,
                      population: SkinPopulation = SkinPopulation(),
                      progress: Callable[[str, float], None] | None = None) -> tuple[PcaModel, dict]:
    """The synthetic colour PCA model and a description for the model's metadata.

    Keeps the fewest components reaching ``variance_fraction`` of the exemplars' variance,
    but at least ``min_components`` (the small trailing components carry the regional
    variation — flush, brow density, beard shadow — that matters to the eye more than to
    the variance) and at most ``max_components``.

    Returns:
        ``(pca, info)``: a :class:`PcaModel` of dim 3n (linear sRGB albedo) and a
        JSON-serialisable dict saying how it was made.
    """
    X, params = sample_albedo_exemplars(vertices, triangles, ibug68, rng, n_exemplars, population, progress)
    full = pca_from_data(X, n_components=min(max_components, n_exemplars - 1) if max_components else None)
    k = min(max(full.components_for_fraction(variance_fraction), min_components), max_components,
            full.n_components)
    pca = full.truncated(k)
    mean_rgb = X.reshape(n_exemplars, -1, 3).mean(axis=1)
    info = {
        "kind": "synthetic",
        "description": (
            "Synthetic, physically grounded albedo model: per-vertex linear sRGB albedo of "
            f"{n_exemplars} synthetic faces from a two-layer skin model (epidermal eumelanin/"
            "pheomelanin over a Kubelka-Munk dermis with oxy/deoxy-haemoglobin; Jacques 1998/2013 "
            "spectra, Prahl haemoglobin table) rendered under D65 with the CIE 1931 2-degree "
            "observer to linear sRGB, with regional variation (lips, cheeks, nose, eyelids, "
            "eyebrow hair, beard shadow, forehead, ears) and smooth random variation; then PCA. "
            "Not measured from real faces."),
        "module": "mitsuface.model.albedo",
        "n_exemplars": n_exemplars,
        "components": int(k),
        "variance_kept": round(pca.variance_fraction(), 5),
        "population": asdict(population),
        "epidermis_thickness_mm": EPIDERMIS_THICKNESS_CM * 10,
        "illuminant": "D65", "observer": "CIE 1931 2 degree", "colourspace": "linear sRGB",
        "mean_skin_rgb_range": {
            "min": [round(float(x), 4) for x in mean_rgb.min(axis=0)],
            "max": [round(float(x), 4) for x in mean_rgb.max(axis=0)],
        },
    }
    return pca, info

