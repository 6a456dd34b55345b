<?xml version="1.0" encoding="utf-8"?>
<!--
    objects.xml: the face combined with other 3D objects (Blanz & Vetter's "combination
    with other 3D graphics"): a hat (a cylinder crown with a disk top and a disk brim,
    sized for the default ICT model's head), a plinth, a mirror-like sphere, a red box
    and a checkered floor, under a soft area light in front and a bluish sky ambient.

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
        <integer name="max_depth" value="8"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="38"/>
        <string name="fov_axis" value="smaller"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="0.05, 0.12, 0.95" target="0.0, -0.02, 0.0" up="0, 1, 0"/>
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
            <rotate y="1" angle="15"/>
        </transform>
        <bsdf type="principled">
            <texture type="mesh_attribute" name="base_color">
                <string name="name" value="vertex_color"/>
            </texture>
            <float name="roughness" value="0.45"/>
            <float name="specular" value="0.35"/>
        </bsdf>
    </shape>

    <!-- the hat, in the head's frame (centred over the scalp, 45 mm in front of the
         origin) and turned like the face (15 degrees about y) -->
    <bsdf type="principled" id="felt">
        <rgb name="base_color" value="0.05, 0.06, 0.12"/>
        <float name="roughness" value="0.8"/>
        <float name="specular" value="0.2"/>
    </bsdf>
    <shape type="cylinder">  <!-- crown: radius 90 mm, from 70 to 165 mm above the origin -->
        <point name="p0" x="0" y="0.07" z="0.045"/>
        <point name="p1" x="0" y="0.165" z="0.045"/>
        <float name="radius" value="0.09"/>
        <transform name="to_world">
            <rotate y="1" angle="15"/>
        </transform>
        <ref id="felt"/>
    </shape>
    <shape type="disk">  <!-- top of the crown -->
        <transform name="to_world">
            <scale value="0.09"/>
            <rotate x="1" angle="-90"/>
            <translate y="0.165" z="0.045"/>
            <rotate y="1" angle="15"/>
        </transform>
        <ref id="felt"/>
    </shape>
    <shape type="disk">  <!-- brim: radius 165 mm, seen from both sides -->
        <transform name="to_world">
            <scale value="0.165"/>
            <rotate x="1" angle="-90"/>
            <translate y="0.075" z="0.045"/>
            <rotate y="1" angle="15"/>
        </transform>
        <bsdf type="twosided">
            <ref id="felt"/>
        </bsdf>
    </shape>

    <!-- a plinth under the neck (the default model's neck ends 96 mm below its origin) -->
    <shape type="cylinder">
        <point name="p0" x="0" y="-0.26" z="0.025"/>
        <point name="p1" x="0" y="-0.094" z="0.025"/>
        <float name="radius" value="0.065"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.6, 0.58, 0.55"/>
        </bsdf>
    </shape>
    <shape type="disk">
        <transform name="to_world">
            <scale value="0.065"/>
            <rotate x="1" angle="-90"/>
            <translate y="-0.094" z="0.025"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.6, 0.58, 0.55"/>
        </bsdf>
    </shape>

    <!-- a mirror-like sphere on the right, a red box on the left -->
    <shape type="sphere">
        <point name="center" x="0.22" y="-0.17" z="0.1"/>
        <float name="radius" value="0.09"/>
        <bsdf type="roughconductor">
            <string name="material" value="Al"/>
            <float name="alpha" value="0.05"/>
        </bsdf>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale value="0.07"/>
            <rotate y="1" angle="30"/>
            <translate x="-0.24" y="-0.19" z="0.02"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.55, 0.06, 0.04"/>
        </bsdf>
    </shape>

    <!-- a checkered floor -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale value="2.0"/>
            <rotate x="1" angle="-90"/>
            <translate y="-0.26"/>
        </transform>
        <bsdf type="diffuse">
            <texture type="checkerboard" name="reflectance">
                <rgb name="color0" value="0.55, 0.55, 0.52"/>
                <rgb name="color1" value="0.12, 0.12, 0.13"/>
                <transform name="to_uv">
                    <scale x="16" y="16"/>
                </transform>
            </texture>
        </bsdf>
    </shape>

    <!-- lights: a soft panel in front of the face (above the left), and a bluish sky -->
    <shape type="rectangle">
        <transform name="to_world">
            <scale x="0.35" y="0.25"/>
            <lookat origin="-0.35, 0.4, 0.95" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="9.0, 8.8, 8.4"/>
        </emitter>
    </shape>
    <emitter type="constant">
        <rgb name="radiance" value="0.22, 0.26, 0.34"/>
    </emitter>
</scene>
