<?xml version="1.0" encoding="utf-8"?>
<!--
    studio.xml: a portrait studio.  A large soft key light (upper left), a dimmer fill
    (right), a rim light behind and above, a grey backdrop and floor, a faint ambient.

    mitsuface hook: the shape with id="face" loads "$face", a PLY that mitsuface writes
    before loading this file (mitsuface.render.scene_file.render_in_scene):
      * vertices in METRES in the model frame: x to the subject's left, y up, z out of the
        face (the default ICT model's origin is inside the head); this shape's own
        to_world places, turns and scales the face;
      * triangles counter-clockwise seen from outside (normals point out of the face);
      * per-vertex LINEAR albedo in [0, 1] as the mesh attribute "vertex_color", read by
        the BSDF through <texture type="mesh_attribute"><string name="name" value="vertex_color"/>.
    $spp, $width and $height are passed by mitsuface when given (defaults below).
-->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="width" value="256"/>
    <default name="height" value="256"/>

    <integrator type="path">
        <integer name="max_depth" value="6"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="24"/>
        <string name="fov_axis" value="smaller"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="0.0, 0.03, 0.9" target="0.0, 0.01, 0.0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <string name="pixel_format" value="rgb"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <!-- the face (the hook) -->
    <shape type="ply" id="face">
        <string name="filename" value="$face"/>
        <transform name="to_world">
            <rotate y="1" angle="-12"/>
        </transform>
        <bsdf type="principled">
            <texture type="mesh_attribute" name="base_color">
                <string name="name" value="vertex_color"/>
            </texture>
            <float name="roughness" value="0.45"/>
            <float name="specular" value="0.35"/>
        </bsdf>
    </shape>

    <!-- key light: a 0.5 m softbox at the upper left, front -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="0.25"/>
            <lookat origin="-0.7, 0.42, 0.45" target="0, 0.02, 0" up="0, 1, 0"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="11.0, 10.8, 10.4"/>
        </emitter>
    </shape>

    <!-- fill light: a larger, dimmer panel on the right -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="0.4"/>
            <lookat origin="0.9, 0.05, 0.6" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="1.0, 1.05, 1.15"/>
        </emitter>
    </shape>

    <!-- rim light: behind and above the head -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="0.12"/>
            <lookat origin="0.35, 0.55, -0.45" target="0, 0.08, 0" up="0, 1, 0"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="25, 25, 25"/>
        </emitter>
    </shape>

    <!-- backdrop and floor -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale x="1.6" y="1.2"/>
            <translate z="-0.8"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.28, 0.30, 0.33"/>
        </bsdf>
    </shape>
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="1.6"/>
            <rotate x="1" angle="-90"/>
            <translate y="-0.45"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.25, 0.25, 0.26"/>
        </bsdf>
    </shape>

    <!-- faint ambient, so that no shadow is pitch black -->
    <emitter type="constant">
        <rgb name="radiance" value="0.04, 0.04, 0.045"/>
    </emitter>
</scene>
