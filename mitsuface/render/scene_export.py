"""A fit written as a Mitsuba 3 scene file that ``mitsuba.load_file`` renders to the fit.

``scene.xml`` holds the fitted camera (perspective, x field of view and principal point
from the fitted focal length), the fitted lights as Mitsuba's own emitters (the directed
light as ``directional`` with ``direction`` = minus the direction towards the light, the
ambient as ``constant``), and the face: ``scene_face.ply`` (metres, the **camera frame**
of the fit, split along the UV seams, with the unsplit surface's normals and UVs) with a
principled BSDF (the fitted roughness and specular level; ``diffuse`` for Phong fits, whose
specular lobe Mitsuba has no plugin for) whose ``base_color`` is the linear albedo texture
(``raw``).  The colour transform's gains are folded into the light intensities; its
offsets and contrast are not representable and are left out (the default schedules keep
gains 1, offsets 0 and contrast 1 for colour photos).  The integrator is ``path``;
``$spp``, ``$width``, ``$height`` may be passed to ``load_file``.
"""
from __future__ import annotations

import math
from pathlib import Path

import mitsuba as mi
import numpy as np

from ..model.geometry import vertex_normals
from ..model.morphable import MorphableModel
from ..model.uv import UVLayout
from ..params import RenderParameters

__all__ = ["write_fit_scene", "write_uv_ply"]

MM = 1.0e-3


def write_uv_ply(path, model: MorphableModel, V_mm: np.ndarray) -> Path:
    """The mesh split per UV (Mitsuba texcoords, v down) with unsplit normals, as PLY (metres)."""
    lay = UVLayout.from_model(model)
    N = vertex_normals(V_mm, model.triangles, weighting="angle")[lay.uv_vertex]
    V = np.asarray(V_mm, np.float64)[lay.uv_vertex] * MM
    uv = np.stack([lay.uv[:, 0], 1.0 - lay.uv[:, 1]], 1)
    mesh = mi.Mesh("face", V.shape[0], lay.triangles.shape[0], has_vertex_normals=True, has_vertex_texcoords=True)
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(V.astype(np.float32).reshape(-1))
    p["faces"] = mi.UInt32(lay.triangles.astype(np.uint32).reshape(-1))
    p["vertex_texcoords"] = mi.Float(uv.astype(np.float32).reshape(-1))
    p["vertex_normals"] = mi.Float(N.astype(np.float32).reshape(-1))
    p.update()
    path = Path(path)
    mesh.write_ply(str(path))
    return path


def _v(a) -> str:
    return ", ".join(f"{float(x):.9g}" for x in a)


def scene_xml(p: RenderParameters, *, mesh_file: str, texture_file: str, renderer: str = "pbr",
              spp: int = 64, max_depth: int = 4) -> str:
    cam, il, ct, mat = p.camera, p.illumination, p.color_transform, p.material
    cx, cy = cam.principal_point
    ppx = (cam.width_px / 2 - cx) / cam.width_px
    ppy = (cam.height_px / 2 - cy) / cam.height_px
    g = np.asarray(ct.gains, np.float64)
    E = np.asarray(il.directed_rgb, np.float64) * g
    A = np.asarray(il.ambient_rgb, np.float64) * g
    d = -il.direction
    def texture(name: str) -> str:
        return f"""<texture type="bitmap" name="{name}">
                <string name="filename" value="{texture_file}"/>
                <boolean name="raw" value="true"/>
                <string name="wrap_mode" value="clamp"/>
            </texture>"""

    if renderer == "pbr":
        bsdf = f"""<bsdf type="principled">
            {texture("base_color")}
            <float name="roughness" value="{mat.roughness:.6g}"/>
            <float name="specular" value="{mat.specular:.6g}"/>
        </bsdf>"""
    else:
        bsdf = f"""<bsdf type="diffuse">
            {texture("reflectance")}
        </bsdf>"""
    return f"""<?xml version="1.0" encoding="utf-8"?>
<!-- mitsuface fit as a Mitsuba 3 scene (format mitsuface-fit-scene 1, model {p.model_id}).
     Camera frame: camera at the origin looking down -z; metres.  Albedo: linear ({texture_file}).
     Colour transform: gains {_v(g)} folded into the lights; offsets {_v(ct.offsets)} and contrast
     {ct.contrast:.4g} not represented. -->
<scene version="3.0.0">
    <default name="spp" value="{int(spp)}"/>
    <default name="width" value="{cam.width_px}"/>
    <default name="height" value="{cam.height_px}"/>
    <integrator type="path">
        <integer name="max_depth" value="{int(max_depth)}"/>
        <boolean name="hide_emitters" value="true"/>
    </integrator>
    <sensor type="perspective">
        <string name="fov_axis" value="x"/>
        <float name="fov" value="{math.degrees(2 * math.atan(cam.width_px / (2 * cam.focal_px))):.9g}"/>
        <float name="principal_point_offset_x" value="{ppx:.9g}"/>
        <float name="principal_point_offset_y" value="{ppy:.9g}"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="0, 0, 0" target="0, 0, -1" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <string name="pixel_format" value="rgba"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>
    <emitter type="directional" id="light">
        <vector name="direction" value="{_v(d)}"/>
        <rgb name="irradiance" value="{_v(E)}"/>
    </emitter>
    <emitter type="constant" id="ambient">
        <rgb name="radiance" value="{_v(A)}"/>
    </emitter>
    <shape type="ply" id="face">
        <string name="filename" value="{mesh_file}"/>
        {bsdf}
    </shape>
</scene>
"""


def write_fit_scene(model: MorphableModel, p: RenderParameters, folder, *, texture_file: str = "albedo.exr",
                    renderer: str = "pbr", spp: int = 64) -> dict[str, Path]:
    """Write ``scene.xml`` and ``scene_face.ply`` into ``folder`` (the texture file must be
    written there too, under ``texture_file``)."""
    folder = Path(folder)
    V_cam = p.pose.transform(model.vertices(p.coefficients))
    ply = write_uv_ply(folder / "scene_face.ply", model, V_cam)
    xml = folder / "scene.xml"
    xml.write_text(scene_xml(p, mesh_file=ply.name, texture_file=texture_file, renderer=renderer, spp=spp))
    return {"scene.xml": xml, "scene_face.ply": ply}
