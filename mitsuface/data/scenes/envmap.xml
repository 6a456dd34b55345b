<?xml version="1.0" encoding="utf-8"?>
<!--
    envmap.xml: the face outdoors, lit only by an HDR environment map (a procedural sky
    with a sun, sky_envmap.exr, made by scripts/make_envmap.py), as a bust on a plinth
    whose shadow falls on the ground.  The map is turned 180 degrees about y so that the
    sun is in front of the face, above and to the image's left.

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
        <float name="fov" value="25"/>
        <string name="fov_axis" value="smaller"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="0.12, 0.03, 0.95" target="0.0, -0.01, 0.0" up="0, 1, 0"/>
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

    <emitter type="envmap">
        <string name="filename" value="sky_envmap.exr"/>
        <float name="scale" value="0.5"/>
        <transform name="to_world">
            <rotate y="1" angle="180"/>
        </transform>
    </emitter>

    <!-- the face (the hook) -->
    <shape type="ply" id="face">
        <string name="filename" value="$face"/>
        <transform name="to_world">
            <rotate y="1" angle="10"/>
        </transform>
        <bsdf type="principled">
            <texture type="mesh_attribute" name="base_color">
                <string name="name" value="vertex_color"/>
            </texture>
            <float name="roughness" value="0.45"/>
            <float name="specular" value="0.35"/>
        </bsdf>
    </shape>

    <!-- a plinth under the neck (the default model's neck ends 96 mm below its origin) -->
    <shape type="cube">
        <transform name="to_world">
            <scale x="0.075" y="0.1" z="0.075"/>
            <translate y="-0.197"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.55, 0.53, 0.50"/>
        </bsdf>
    </shape>

    <!-- the ground, out to the horizon -->
    <shape type="disk">
        <transform name="to_world">
            <scale value="60"/>
            <rotate x="1" angle="-90"/>
            <translate y="-0.297"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.30, 0.27, 0.22"/>
        </bsdf>
    </shape>
</scene>
