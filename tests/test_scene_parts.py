"""The scene parts written once (render/scene_parts.py) and the renderer chosen by type
(render/shading.py): what the call sites rely on.  No Mitsuba variant is needed."""
from __future__ import annotations

import numpy as np
import pytest

from mitsuface.model.uv import split_uv_seams
from mitsuface.params import Camera, Illumination, Material, RenderParameters


def test_split_uv_seams_gives_one_vertex_per_corner_pair():
    T = np.array([[0, 1, 2], [2, 1, 3]])
    FT = np.array([[0, 1, 2], [4, 1, 3]])  # vertex 2 has two UVs (2 and 4): a seam
    vid, uvid, tri = split_uv_seams(T, FT)
    assert len(vid) == 5 and tri.shape == T.shape
    np.testing.assert_array_equal(vid[tri], T)  # the same corners, the same winding
    np.testing.assert_array_equal(uvid[tri], FT)


def test_shading_is_chosen_by_name():
    from mitsuface.render.face_renderer import RENDERERS, RenderSettings
    from mitsuface.render.shading import PBR, PHONG, Pbr, Phong, shading_for

    assert RENDERERS == ("pbr", "phong")
    assert isinstance(RenderSettings().shading, Pbr) and isinstance(RenderSettings(renderer="phong").shading, Phong)
    assert shading_for(PHONG) is PHONG and shading_for("pbr") is PBR
    with pytest.raises(ValueError, match="renderer must be one of"):
        RenderSettings(renderer="raytrace")
    with pytest.raises(ValueError, match="integrator must be one of"):
        RenderSettings(integrator="bdpt")
    RenderSettings(renderer="phong", integrator="bdpt")  # mf_phong whatever the name
    assert PBR.final_integrator("path") == "path" and PHONG.final_integrator("path") == "direct"
    assert PBR.scene_emitters and PBR.ambient_occluded and set(PBR.emitters()) == {"light", "ambient"}
    assert not PHONG.scene_emitters and not PHONG.ambient_occluded and PHONG.emitters() == {}


def test_material_numbers_come_from_the_material():
    from mitsuface.render.scene_parts import principled
    from mitsuface.render.shading import PBR, PHONG

    m = Material(roughness=0.3, specular=0.2)
    albedo = {"type": "rgb", "value": [0.5] * 3}
    assert PBR.bsdf(albedo, m) == principled(albedo, m) == {"type": "principled", "base_color": albedo,
                                                            "roughness": 0.3, "specular": 0.2}
    assert PHONG.bsdf(albedo, m) == {"type": "diffuse", "reflectance": albedo}


def test_lights_follow_the_conventions():
    from mitsuface.render.scene_parts import lights, principal_point_offsets

    il = Illumination((0.2, 0.3, 0.4), (1.0, 2.0, 3.0), 0.4, 0.2)
    d = lights(il, (2.0, 1.0, 0.5))
    assert list(d) == ["light_0", "ambient"]
    np.testing.assert_allclose(d["light_0"]["direction"], -il.direction)  # Mitsuba: where the light travels
    np.testing.assert_allclose(d["light_0"]["irradiance"]["value"], [2.0, 2.0, 1.5])
    np.testing.assert_allclose(d["ambient"]["radiance"]["value"], [0.4, 0.3, 0.2])
    assert list(lights(il, envmap_file="sky.exr")) == ["light_0", "env"]
    assert list(lights(il, directed=[], ambient=False)) == []
    assert principal_point_offsets(Camera(200, 100, 300.0)) == (0.0, 0.0)
    assert principal_point_offsets(Camera(200, 100, 300.0, (90.0, 60.0))) == (0.05, -0.1)


def test_parameter_files_with_the_old_envmap_fields_still_load():
    p = RenderParameters(illumination=Illumination((0.2, 0.3, 0.4), (1.0, 2.0, 3.0), 0.4, 0.2))
    d = p.to_dict()
    assert "envmap" not in d["illumination"]
    d["illumination"].update(envmap=None, envmap_scale=1.0)  # as files written before
    assert RenderParameters.from_dict(d).illumination == p.illumination


def test_bounds_fix_the_scene_box_and_are_never_hit(variant):
    """The bounds triangle (render/scene_parts.bounds) sets the scene's bounding box, whatever
    the face's pose, and no ray hits it, not even one aimed at its diagonal."""
    import mitsuba as mi

    from mitsuface.render.scene_parts import BOUNDS_M, bounds, mesh

    quad = mesh("q", np.array([[-0.1, -0.1, -1.0], [0.1, -0.1, -1.0], [0.1, 0.1, -1.0], [-0.1, 0.1, -1.0]]),
                np.array([[0, 1, 2], [0, 2, 3]]))
    scene = mi.load_dict({"type": "scene", "q": quad, "bounds": bounds()})
    np.testing.assert_allclose(np.array(scene.bbox().min), BOUNDS_M[0])
    np.testing.assert_allclose(np.array(scene.bbox().max), BOUNDS_M[1])
    only = mi.load_dict({"type": "scene", "bounds": bounds()})
    rng = np.random.default_rng(1)
    n = 200_000
    lo, hi = (np.asarray(c) for c in BOUNDS_M)
    t = rng.random(n)
    on_diagonal = lo + t[:, None] * (hi - lo)  # points of the degenerate triangle
    o = rng.uniform(lo, hi, (n, 3))
    d = on_diagonal - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ray = mi.Ray3f(mi.Point3f(*(mi.Float(o[:, k].astype(np.float32)) for k in range(3))),
                   mi.Vector3f(*(mi.Float(d[:, k].astype(np.float32)) for k in range(3))))
    assert not only.ray_test(ray).numpy().any()
    assert not only.ray_intersect(ray).is_valid().numpy().any()
