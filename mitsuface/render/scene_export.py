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

The camera, the lights and the BSDF are the scene parts the renderers use
(:mod:`.scene_parts`, the BSDF of the fit's :mod:`.shading`), written out as XML.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..model.geometry import vertex_normals
from ..model.morphable import MorphableModel
from ..model.uv import UVLayout
from ..params import RenderParameters
from .scene_parts import LOOK_AT, MM, constant, directional, mesh, sensor
from .shading import shading_for

__all__ = ["write_fit_scene", "write_uv_ply"]



def write_uv_ply(path, model: MorphableModel, V_mm: np.ndarray) -> Path:
    """The mesh split per UV (Mitsuba texcoords, v down) with unsplit normals, as PLY (metres)."""
    lay = UVLayout.from_model(model)
    N = vertex_normals(V_mm, model.triangles, weighting="angle")[lay.uv_vertex]
    V = np.asarray(V_mm, np.float64)[lay.uv_vertex] * MM
    uv = np.stack([lay.uv[:, 0], 1.0 - lay.uv[:, 1]], 1)
    path = Path(path)
    mesh("face", V, lay.triangles, uv=uv, normals=N).write_ply(str(path))
    return path


def _v(a) -> str:
    return ", ".join(f"{float(x):.9g}" for x in a)


def _element(tag: str, d: dict, indent: str, *, name: str | None = None, element_id: str | None = None,
             fmt: str = ".9g") -> str:
    """A scene-dict entry ``d`` (plugin ``type`` and its properties) as an XML element;
    nested plugins are written as ``texture`` elements, ``{"type": "rgb"}`` as ``rgb``."""
    named = (("type", d["type"]), ("name", name), ("id", element_id))
    attrs = "".join(f' {k}="{v}"' for k, v in named if v is not None)
    lines = [f"{indent}<{tag}{attrs}>"]
    inner = indent + "    "
    for k, v in d.items():
        if k == "type":
            continue
        if isinstance(v, dict) and v["type"] == "rgb":
            lines.append(f'{inner}<rgb name="{k}" value="{_v(v["value"])}"/>')
        elif isinstance(v, dict):
            lines.append(_element("texture", v, inner, name=k, fmt=fmt))
        elif isinstance(v, bool):
            lines.append(f'{inner}<boolean name="{k}" value="{str(v).lower()}"/>')
        elif isinstance(v, str):
            lines.append(f'{inner}<string name="{k}" value="{v}"/>')
        elif isinstance(v, (list, tuple)):
            lines.append(f'{inner}<vector name="{k}" value="{_v(v)}"/>')
        else:
            lines.append(f'{inner}<float name="{k}" value="{float(v):{fmt}}"/>')
    return "\n".join(lines + [f"{indent}</{tag}>"])


def scene_xml(p: RenderParameters, *, mesh_file: str, texture_file: str, renderer: str = "pbr",
              spp: int = 64, max_depth: int = 4) -> str:
    """The fit's scene as Mitsuba 3 XML (module docstring); ``renderer``: the fit's
    (:func:`.shading.shading_for`), which chooses the BSDF."""
    cam, il, ct = p.camera, p.illumination, p.color_transform
    g = np.asarray(ct.gains, np.float64)
    s = sensor(cam, spp, pixel_filter="gaussian")
    film = s["film"]
    albedo = {"type": "bitmap", "filename": texture_file, "raw": True, "wrap_mode": "clamp"}
    bsdf = _element("bsdf", shading_for(renderer).bsdf(albedo, p.material), " " * 8, fmt=".6g")
    light = _element("emitter", directional(il.direction, il.directed_rgb, g), " " * 4, element_id="light")
    ambient = _element("emitter", constant(il.ambient_rgb, g), " " * 4, element_id="ambient")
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
    <sensor type="{s["type"]}">
        <string name="fov_axis" value="{s["fov_axis"]}"/>
        <float name="fov" value="{s["fov"]:.9g}"/>
        <float name="principal_point_offset_x" value="{s["principal_point_offset_x"]:.9g}"/>
        <float name="principal_point_offset_y" value="{s["principal_point_offset_y"]:.9g}"/>
        <float name="near_clip" value="{s["near_clip"]:.9g}"/>
        <float name="far_clip" value="{s["far_clip"]:.9g}"/>
        <transform name="to_world">
            <lookat origin="{_v(LOOK_AT["origin"])}" target="{_v(LOOK_AT["target"])}" up="{_v(LOOK_AT["up"])}"/>
        </transform>
        <sampler type="{s["sampler"]["type"]}">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="{film["type"]}">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <string name="pixel_format" value="{film["pixel_format"]}"/>
            <rfilter type="{film["rfilter"]["type"]}"/>
        </film>
    </sensor>
{light}
{ambient}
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
