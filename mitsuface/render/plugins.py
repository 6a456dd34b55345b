"""Mitsuba plugins of mitsuface, written in Python and registered by ``choose_variant``.

* ``mf_directional``: a directional light whose *direction* is differentiable (Mitsuba's
  own ``directional`` emitter takes its direction from a non-differentiable transform).
  Parameters ``direction`` (towards the light, world frame) and ``irradiance`` (RGB).
* ``mf_phong``: the paper's illumination model as an integrator, the baseline renderer:
  per primary ray, ``L = rho * (ambient + E/pi * max(0, n.l) * V) + E/pi * ks * max(0, r.v)^nu * V``
  with ``rho`` the diffuse reflectance of the shape's BSDF (the albedo source's per-vertex
  attribute or UV bitmap), ``E`` the directed
  irradiance, ``l`` the light direction, ``V`` the cast-shadow visibility (optional, as in
  the paper), ``r`` the reflected light direction and ``v`` the view direction.  The
  ambient term has no occlusion and no noise, like the paper's.  Differentiable in every
  parameter by automatic differentiation of the (loop-free) estimator; silhouette terms
  are not included, as with Mitsuba's ``direct`` integrator.
"""
from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi

__all__ = ["register", "DiffDirectionalEmitter", "PhongIntegrator"]

_FAR = 1.0e4  # metres: where the directional light's sample point is put


class DiffDirectionalEmitter(mi.Emitter):
    """Directional light with differentiable direction and irradiance."""

    def __init__(self, props: mi.Properties):
        mi.Emitter.__init__(self, props)
        d = props.get("direction", mi.ScalarVector3f(0.0, 0.0, 1.0))
        self.direction = mi.Vector3f(d)
        self.irradiance = mi.Color3f(props.get("irradiance", mi.ScalarColor3f(1.0)))
        self.m_flags = mi.EmitterFlags.DeltaDirection | mi.EmitterFlags.Infinite

    def sample_direction(self, it, sample, active=True):
        d = dr.normalize(self.direction)
        ds = dr.zeros(mi.DirectionSample3f)
        ds.p = it.p + d * _FAR
        ds.n = -d
        ds.d = d
        ds.dist = mi.Float(_FAR)
        ds.pdf = mi.Float(1.0)
        ds.delta = mi.Bool(True)
        ds.emitter = mi.EmitterPtr(self)
        return ds, mi.Spectrum(self.irradiance)

    def pdf_direction(self, it, ds, active=True):
        return mi.Float(0.0)

    def eval_direction(self, it, ds, active=True):
        return mi.Spectrum(0.0)

    def eval(self, si, active=True):
        return mi.Spectrum(0.0)

    def sample_wavelengths(self, si, sample, active=True):
        return mi.Spectrum(1.0), mi.Spectrum(1.0)

    def sample_ray(self, time, wavelength_sample, spatial_sample, direction_sample, active=True):
        raise NotImplementedError("mf_directional supports only direct and path integrators")

    def traverse(self, cb):
        cb.put("direction", self.direction, mi.ParamFlags.Differentiable)
        cb.put("irradiance", self.irradiance, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys):
        pass

    def to_string(self):
        return "DiffDirectionalEmitter[]"


class PhongIntegrator(mi.ad.integrators.common.ADIntegrator):
    """The paper's Phong illumination model (the baseline renderer), see module docstring.

    Properties: ``ambient`` (RGB radiance), ``light_direction`` (towards the light),
    ``light_irradiance`` (RGB), ``ks``, ``shininess``, ``shadows`` (bool).
    """

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        self.ambient = mi.Color3f(props.get("ambient", mi.ScalarColor3f(0.5)))
        self.light_direction = mi.Vector3f(props.get("light_direction", mi.ScalarVector3f(0, 0, 1)))
        self.light_irradiance = mi.Color3f(props.get("light_irradiance", mi.ScalarColor3f(1.0)))
        self.ks = mi.Float(props.get("ks", 0.05))
        self.shininess = mi.Float(props.get("shininess", 20.0))
        self.shadows = bool(props.get("shadows", True))

    def traverse(self, cb):
        D = mi.ParamFlags.Differentiable
        cb.put("ambient", self.ambient, D)
        cb.put("light_direction", self.light_direction, D)
        cb.put("light_irradiance", self.light_irradiance, D)
        cb.put("ks", self.ks, D)
        cb.put("shininess", self.shininess, D)

    def parameters_changed(self, keys):
        pass

    def aov_names(self):
        return []

    def sample(self, mode, scene, sampler, ray, depth=None, δL=None, δaovs=None, state_in=None,
               active=True, **kwargs):
        primal = mode == dr.ADMode.Primal
        with dr.resume_grad(when=not primal):
            si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True, active=active)
            valid = si.is_valid() & active
            # the face BSDF's diffuse colour: the albedo source's texture (per-vertex
            # attribute or UV bitmap, see mitsuface.render.albedo_source)
            albedo = si.bsdf().eval_diffuse_reflectance(si, valid)
            v = -ray.d
            n = si.sh_frame.n
            n = dr.select(dr.dot(n, v) < 0, -n, n)
            l = dr.normalize(self.light_direction)
            ndotl = dr.maximum(dr.dot(n, l), 0.0)
            lit = valid & (ndotl > 0)
            if self.shadows:
                with dr.suspend_grad():
                    blocked = scene.ray_test(si.spawn_ray(l), lit)
                lit &= ~blocked
            r = 2.0 * dr.dot(n, l) * n - l
            rdotv = dr.maximum(dr.dot(r, v), 0.0)
            spec = self.ks * dr.power(rdotv + 1e-12, self.shininess)
            E = mi.Spectrum(self.light_irradiance) * (1.0 / math.pi)
            direct = dr.select(lit, E * (albedo * ndotl + spec), 0.0)
            L = dr.select(valid, albedo * mi.Spectrum(self.ambient) + direct, 0.0)
        # ADIntegrator.render_forward/backward differentiate the returned L themselves.
        return L, valid, [], None

    def to_string(self):
        return "PhongIntegrator[]"


_REGISTERED = False


def register() -> None:
    """Register the plugins with the current Mitsuba variant (idempotent per process)."""
    global _REGISTERED
    if _REGISTERED:
        return
    mi.register_emitter("mf_directional", lambda props: DiffDirectionalEmitter(props))
    mi.register_integrator("mf_phong", lambda props: PhongIntegrator(props))
    _REGISTERED = True
