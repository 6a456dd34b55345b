"""Finite-difference checks of the renderers' gradients, and of kernel recompilation.

What is checked: the gradient of the image error ``E_I = mean_pixels |I(theta) - T|^2``
(T a fixed target rendered at perturbed parameters) that ``FaceRenderer.render`` +
``dr.backward`` produce, against central finite differences, for a shape, a colour and
an expression coefficient, azimuth, translation x and z, focal length, ambient and
directed light intensity, light azimuth, a gain, an offset and the colour contrast —
for the PBR renderer (``direct`` integrator) and the Phong baseline.

How it is made exact rather than statistical
--------------------------------------------
* **No silhouette in view.**  The 40x40 view shows only the inside of the tiny model's
  150 x 200 mm face (the frame spans about +-50 mm at 500 mm; the fixture asserts that
  every pixel is covered).  ``direct`` (and ``prb``, ``mf_phong``) differentiate the
  integrand only and omit the visibility (silhouette) terms; MITSUBA_FACTS measured
  3-10 % errors on shape/yaw with silhouettes in view.  Without silhouettes the
  interior derivative is the whole derivative of the primary-visibility part.
* **Seeds as ``mi.render`` uses them.**  ``mi.render(seed=a, seed_grad=b)`` renders the
  primal image ``I_a`` with seed a and differentiates the render with seed b, so the
  gradient of a render parameter is ``2 mean((I'_a - T) * d I'_b)`` (I' after the
  colour transform) — an estimate of the gradient of ``(E[I] - T)^2``.  Averaging the
  AD gradients of (a, b) and (b, a) gives *exactly* the derivative of the cross error
  ``F(theta) = mean((I'_a - T) . (I'_b - T))`` with both seeds fixed, which central
  differences with the same two seeds at +h and -h estimate to O(h^2) — independent of
  the Monte Carlo noise, so 16-32 spp suffice.
* **Post-render parameters are different.**  Gains, offsets and contrast act on the
  primal image ``I_a`` outside ``mi.render``; their AD gradient is
  ``2 mean((I'_a - T) * dI'_a/dtheta)``, the derivative of the *same-seed* error
  ``mean |I'_a - T|^2``, whose expectation includes the variance of the render
  (``gain^2 Var(I)``).  They are compared with same-seed differences, averaged over
  seeds a and b.  (With a noisy renderer the gain gradient therefore carries a bias of
  ``2 gain Var(I)``: measured -5.5 % on gains[0] at 64 spp for ``pbr``/``direct``.
  ``mf_phong`` is nearly noise-free and shows none.)
* **Secondary visibility.**  The PBR scene's ``constant`` ambient environment is partly
  occluded by the face itself; moving the geometry moves those occlusion boundaries,
  another visibility term that ``direct`` omits.  The geometry parameters are therefore
  checked exactly with the ambient switched off (``pbr-noamb``), and the size of the
  omitted term with the ambient on is measured by a looser test (``pbr-amb-geometry``).
  Colour and light parameters do not move any boundary and are checked with the ambient
  on.  The light is 33 degrees off the view axis, while the tiny face's slopes stay
  below about 40 degrees, so it casts no shadow on itself and the shadow rays add no
  boundary either.

Measured relative errors |AD - FD| / |FD| (this machine, 2 cores, fixed seeds) are in
the comments above ``CASES``; each tolerance leaves a margin of 2.4x (the noisy
``pbr-amb-geometry`` case) to 6x or more over them.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from mitsuface.model.morphable import FaceCoefficients
from mitsuface.params import Camera, ColorTransform, Illumination, Pose, RenderParameters

RES = 40
FOCAL_PX = 200.0  # 40 px span 40 / 200 * 500 mm = 100 mm of the 150 x 200 mm face
SEEDS = (3, 7)  # a, b of the symmetric estimator (see the module docstring)
TARGET_SEED, TARGET_SPP = 12345, 256

# (variable, index): (target offset, FD step).  Steps are small enough that the O(h^2)
# truncation is < 0.05 % (halving h changed no FD by more than that) and large enough
# that the float32 render's rounding stays < 0.05 % of E(+h) - E(-h).
PARAMS = {
    ("shape", 0): (0.3, 0.05),
    ("color", 0): (0.3, 0.05),
    ("expression", 0): (0.3, 0.05),
    ("rotation", 0): (0.03, 0.005),  # azimuth, rad
    ("translation", 0): (3.0, 0.5),  # mm
    ("translation", 2): (10.0, 2.0),  # mm
    ("focal", 0): (5.0, 1.0),  # px
    ("ambient", 1): (0.05, 0.01),
    ("directed", 0): (0.1, 0.02),
    ("light", 0): (0.05, 0.005),  # light azimuth, rad
    ("gains", 0): (0.05, 0.01),
    ("offsets", 0): (0.02, 0.005),
    ("contrast", 0): (0.05, 0.01),
}
GEOMETRY = [("shape", 0), ("expression", 0), ("rotation", 0), ("translation", 0), ("translation", 2),
            ("focal", 0)]
NON_GEOMETRY = [k for k in PARAMS if k not in GEOMETRY]
POST_RENDER = {"gains", "offsets", "contrast"}


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    renderer: str
    ambient: float
    spp: int
    params: tuple
    tolerance: float


# Measured errors (max over the case's parameters, 2 runs):
#   phong            all 13:       <= 0.16 % (translation x; float32 rounding of a small
#                                  gradient), the rest <= 0.05 %           -> 1 %
#   pbr (amb 0.3)    colour/light: <= 0.01 %                               -> 1 %
#   pbr-noamb        geometry:     <= 0.31 % (translation x), rest <= 0.05 % -> 2 %
#   pbr-amb-geometry geometry:     1-10 % (the omitted self-occlusion term of the
#                                  ambient; FD noisy at 256 spp: translation z 7.6 %
#                                  with h, 10.2 % with h/2)                 -> 25 %
CASES = {
    "phong": Case("phong", "phong", 0.3, 16, tuple(PARAMS), 0.01),
    "pbr": Case("pbr", "pbr", 0.3, 32, tuple(NON_GEOMETRY), 0.01),
    "pbr-noamb": Case("pbr-noamb", "pbr", 0.0, 16, tuple(GEOMETRY), 0.02),
    "pbr-amb-geometry": Case("pbr-amb-geometry", "pbr", 0.3, 256, tuple(GEOMETRY), 0.25),
}


def base_parameters(ambient: float, camera: Camera) -> RenderParameters:
    return RenderParameters(
        coefficients=FaceCoefficients(np.array([0.5, -0.3, 0, 0, 0, 0], np.float32),
                                      np.array([0.4, 0, 0, 0], np.float32),
                                      np.array([0.3, 0, 0], np.float32)),
        pose=Pose(azimuth_rad=0.1, elevation_rad=0.05, translation_mm=(0.0, 0.0, -500.0)),
        camera=camera,
        illumination=Illumination((ambient,) * 3, (2.0, 2.0, 2.0), 0.5, 0.3),
        color_transform=ColorTransform((1.1, 1.0, 0.9), (0.02, 0.0, 0.01), 0.9))


# ----------------------------------------------------------------- helpers
def _to_dr(values: dict[str, np.ndarray]):
    import mitsuba as mi

    return {k: mi.Float(np.asarray(x, np.float32)) for k, x in values.items()}


def _render_np(r, values, seed, spp=None) -> np.ndarray:
    import drjit as dr

    with dr.suspend_grad():
        return r.render(_to_dr(values), seed=seed, spp=spp).numpy_rgb().astype(np.float64)


def ad_gradients(r, values, target_np, seeds=SEEDS) -> dict[str, np.ndarray]:
    """Symmetrised AD gradient of E_I: mean over (seed, seed_grad) = (a, b) and (b, a)."""
    import drjit as dr
    import mitsuba as mi

    T = mi.Array3f(*[mi.Float(target_np[..., c].reshape(-1).astype(np.float32)) for c in range(3)])
    out = []
    for sa, sb in (seeds, seeds[::-1]):
        v = _to_dr(values)
        for x in v.values():
            dr.enable_grad(x)
        img = r.render(v, seed=sa, seed_grad=sb)
        dr.backward(dr.mean(dr.squared_norm(img.rgb - T)))
        out.append({k: np.asarray(dr.grad(x).numpy(), np.float64) for k, x in v.items()})
    return {k: 0.5 * (out[0][k] + out[1][k]) for k in values}


def fd_gradient(r, values, target_np, key, index, h, seeds=SEEDS) -> float:
    """Central difference of the error estimator that AD differentiates (module docstring)."""
    def err(vals):
        Ia, Ib = (_render_np(r, vals, s) - target_np for s in seeds)
        if key in POST_RENDER:  # same-seed error, averaged over both seeds
            return 0.5 * (np.mean(np.sum(Ia * Ia, -1)) + np.mean(np.sum(Ib * Ib, -1)))
        return np.mean(np.sum(Ia * Ib, -1))  # cross error

    plus = {k: x.copy() for k, x in values.items()}
    minus = {k: x.copy() for k, x in values.items()}
    plus[key][index] += h
    minus[key][index] -= h
    return (err(plus) - err(minus)) / (2.0 * h)


@dataclasses.dataclass
class Setup:
    renderer: object
    values: dict
    target: np.ndarray
    ad: dict
    alpha_min: float


def make_setup(model, case: Case) -> Setup:
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    cam = Camera(RES, RES, FOCAL_PX)
    p = base_parameters(case.ambient, cam)
    r = FaceRenderer(model, cam, RenderSettings(renderer=case.renderer, integrator="direct", spp=case.spp))
    r.set_material(p)
    values = {k: np.asarray(x.numpy(), np.float64) for k, x in r.variables(p).items()}
    perturbed = {k: x.copy() for k, x in values.items()}
    for (k, i), (d, _) in PARAMS.items():
        perturbed[k][i] += d
    target = _render_np(r, perturbed, TARGET_SEED, TARGET_SPP)
    import drjit as dr

    with dr.suspend_grad():
        alpha_min = float(r.render(_to_dr(values), seed=1).alpha.numpy().min())
    return Setup(r, values, target, ad_gradients(r, values, target), alpha_min)


_SETUPS: dict[str, Setup] = {}


@pytest.fixture(scope="module")
def setups(variant, tiny_model):
    yield lambda name: _SETUPS.setdefault(name, make_setup(tiny_model, CASES[name]))
    _SETUPS.clear()


def _case_params():
    return [pytest.param(c.name, k, i, id=f"{c.name}-{k}[{i}]",
                         marks=[pytest.mark.slow] if c.spp > 64 else [])
            for c in CASES.values() for (k, i) in c.params]


# ------------------------------------------------------------------- tests
@pytest.mark.parametrize("case_name, key, index", _case_params())
def test_gradient_matches_finite_differences(setups, case_name, key, index):
    case = CASES[case_name]
    s = setups(case_name)
    assert s.alpha_min == 1.0, "the view must show no silhouette (see the module docstring)"
    fd = fd_gradient(s.renderer, s.values, s.target, key, index, PARAMS[(key, index)][1])
    ad = float(s.ad[key][index])
    assert fd != 0.0
    rel = abs(ad - fd) / abs(fd)
    assert rel < case.tolerance, f"{case_name} {key}[{index}]: AD {ad:.6e} FD {fd:.6e} rel. error {rel:.2%}"


# --------------------------------------------- silhouettes: direct_projective
@pytest.mark.slow
def test_projective_integrator_recovers_silhouette_gradient(variant, tiny_model):
    """With the face's outline in view, ``direct_projective`` (sppi = 0, primary
    silhouettes only) gets the azimuth gradient closer to FD than ``direct``.

    The ambient is off so that only primary visibility is at stake (``sppi = 0`` does not
    estimate the ambient's self-occlusion term either, see ``pbr-amb-geometry``).  FD of a
    discontinuous integrand is noisy; it is averaged over 2 seed pairs at 64 spp with a
    larger step (0.03 rad).  Measured (38 % of the pixels covered, target at +0.1 rad),
    with 3 seed pairs at 128 spp: FD -1.704e-2 (spread over the pairs 1 %), ``direct``
    -0.335e-2 (80 % error: here most of the gradient comes from the outline),
    ``direct_projective`` -1.697e-2 (0.4 %); with the test's 2 pairs at 64 spp: FD
    -1.620e-2, ``direct`` 79 %, ``direct_projective`` 4.2 % (the FD's noise).  Tolerance
    10 %, and at most half of ``direct``'s error.
    """
    res = measure_silhouette(tiny_model)
    fd, ad_direct, ad_proj = res["fd"], res["direct"], res["direct_projective"]
    e_direct = abs(ad_direct - fd) / abs(fd)
    e_proj = abs(ad_proj - fd) / abs(fd)
    assert e_proj < 0.5 * e_direct, res
    assert e_proj < SILHOUETTE_TOLERANCE, res


SILHOUETTE_TOLERANCE = 0.10
SIL_RES, SIL_FOCAL, SIL_Z = 48, 120.0, -700.0


def measure_silhouette(model, spp: int = 64, h: float = 0.03, seed_pairs=((3, 7), (11, 13))):
    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    cam = Camera(SIL_RES, SIL_RES, SIL_FOCAL)
    p = base_parameters(0.0, cam).replace(pose=Pose(azimuth_rad=0.25, elevation_rad=0.05,
                                                    translation_mm=(0.0, 0.0, SIL_Z)))
    out = {}
    target = None
    for integ in ("direct", "direct_projective"):
        r = FaceRenderer(model, cam, RenderSettings(renderer="pbr", integrator=integ, spp=spp))
        r.set_material(p)
        values = {k: np.asarray(x.numpy(), np.float64) for k, x in r.variables(p).items()}
        if target is None:
            tv = {k: x.copy() for k, x in values.items()}
            tv["rotation"][0] += 0.1
            target = _render_np(r, tv, TARGET_SEED, TARGET_SPP)
            alpha = r.render_numpy(p, seed=1)[1]
            out["coverage"] = float(alpha.mean())
            fds = [fd_gradient(r, values, target, "rotation", 0, h, sp) for sp in seed_pairs]
            out["fd"] = float(np.mean(fds))
            out["fd_spread"] = float(np.std(fds))
        ads = [ad_gradients(r, values, target, sp)["rotation"][0] for sp in seed_pairs]
        out[integ] = float(np.mean(ads))
    return out


# --------------------------------------------------------- kernel recompilation
@pytest.mark.parametrize("renderer, integrator", [("pbr", "direct"), ("pbr", "prb"), ("phong", "direct")])
def test_no_kernel_recompilation_in_steady_state(variant, tiny_model, renderer, integrator):
    """After two warm-up iterations of a fitting loop (render, error, backward, Adam step),
    an iteration with changed variable values compiles no new kernel.

    A kernel counts as new when it was not in the in-memory cache or was loaded from the
    on-disk cache: both mean it was not compiled before in this process.  (Seen:
    iteration 1 may add one small kernel; the variables rebuilt from numpy every
    iteration can also change a scalar load's alignment in the IR and so its hash — the
    Adam loop below keeps them as Dr.Jit arrays, as a fit does.)
    """
    import drjit as dr
    import mitsuba as mi

    from mitsuface.render.face_renderer import FaceRenderer, RenderSettings

    cam = Camera(32, 32, 160.0)
    r = FaceRenderer(tiny_model, cam, RenderSettings(renderer=renderer, integrator=integrator, spp=2))
    p = base_parameters(0.3, cam)
    target = dr.zeros(mi.Array3f, 32 * 32) + 0.3
    opt = mi.ad.Adam(lr=0.01, params=r.variables(p))
    keys = list(opt.keys())
    was = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        counts, before = [], None
        for it in range(4):
            dr.kernel_history()  # clears it
            img = r.render({k: opt[k] for k in keys}, seed=it + 1)
            dr.backward(dr.mean(dr.squared_norm(img.rgb - target)))
            opt.step()
            dr.eval([opt[k] for k in keys])
            dr.sync_thread()
            hist = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
            counts.append(sum(1 for k in hist if not k.get("cache_hit") or k.get("cache_disk")))
            if it == 2:
                before = np.asarray(opt["shape"].numpy()).copy()
        assert not np.allclose(before, opt["shape"].numpy()), "the values must change between iterations"
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, was)
    assert counts[2] == 0 and counts[3] == 0, f"new kernels per iteration: {counts}"


# ------------------------------------------------------------ measurement
if __name__ == "__main__":  # print the measured errors behind the tolerances
    import sys

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from conftest import make_grid_face

    from mitsuface.render import choose_variant

    choose_variant()
    m = make_grid_face()
    for c in CASES.values():
        t = time.time()
        s = make_setup(m, c)
        for (k, i) in c.params:
            h = PARAMS[(k, i)][1]
            fd = fd_gradient(s.renderer, s.values, s.target, k, i, h)
            fd2 = fd_gradient(s.renderer, s.values, s.target, k, i, h / 2)
            ad = s.ad[k][i]
            print(f"{c.name:18s} {k}[{i}]  AD {ad:+.5e}  FD {fd:+.5e}  rel {abs(ad - fd) / abs(fd):7.3%}"
                  f"  (h/2: {abs(ad - fd2) / abs(fd2):7.3%})")
        print(f"  {c.name}: {time.time() - t:.1f} s, alpha min {s.alpha_min}")
    t = time.time()
    print("silhouette:", measure_silhouette(m), f"{time.time() - t:.1f} s")
