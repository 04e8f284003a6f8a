<?xml version="1.0" encoding="utf-8"?>
<!--
  The paper's scene 2 (docs/apit.md, section 7): the Stanford Armadillo (armadillo.ply, 69,188
  triangles), opaque (diffuse), a perfect mirror plane on its right and a textured opaque floor
  (a generated Mitsuba checkerboard); not enclosed: rays that leave see black. One point
  light; 512 x 512.

  Parameters: data_dir (folder with armadillo.ply), resx, resy, spp, backend, resolution,
  max_depth, as in bunny.xml.
  Armadillo placement: bbox (-63.4968, -54.2200, -57.7145)..(63.5171, 97.0971, 57.6965) moved
  to its base centre, scaled to 1.6 high, turned to face the camera, standing on y = 0.
-->
<scene version="3.0.0">
    <default name="data_dir" value="."/>
    <default name="resx" value="512"/>
    <default name="resy" value="512"/>
    <default name="spp" value="1"/>
    <default name="backend" value="apit"/>
    <default name="resolution" value="128"/>
    <default name="max_depth" value="8"/>

    <integrator type="apit_whitted">
        <string name="backend" value="$backend"/>
        <integer name="resolution" value="$resolution"/>
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="45"/>
        <transform name="to_world">
            <lookat origin="-0.9, 1.3, 3.6" target="0.25, 0.7, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <string name="pixel_format" value="rgb"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <emitter type="point">
        <point name="position" x="-1.5" y="3.0" z="2.5"/>
        <rgb name="intensity" value="14, 14, 14"/>
    </emitter>

    <shape type="ply" id="armadillo">
        <string name="filename" value="$data_dir/armadillo.ply"/>
        <transform name="to_world">
            <translate x="-0.01015" y="54.22" z="0.009"/>
            <scale value="0.0105737"/>
            <rotate y="1" angle="180"/>
            <translate x="0" y="0.001" z="0"/>
        </transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.7, 0.62, 0.5"/></bsdf>
    </shape>

    <!-- The mirror on the armadillo's right (the viewer's right): the plane x = 1.1, facing -x. -->
    <shape type="rectangle" id="mirror">
        <transform name="to_world">
            <scale x="1.6" y="1.1"/>
            <rotate y="1" angle="-90"/>
            <translate x="1.1" y="1.1" z="0"/>
        </transform>
        <bsdf type="conductor"><string name="material" value="none"/></bsdf>
    </shape>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="4"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <texture type="checkerboard" name="reflectance">
                <rgb name="color0" value="0.8, 0.8, 0.75"/>
                <rgb name="color1" value="0.2, 0.25, 0.3"/>
                <transform name="to_uv"><scale x="10" y="10"/></transform>
            </texture>
        </bsdf>
    </shape>
</scene>
