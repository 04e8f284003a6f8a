<?xml version="1.0" encoding="utf-8"?>
<!--
  The paper's scene 3 (docs/apit.md, section 7): the Stanford Happy Buddha (happy_buddha.ply,
  100,000 triangles) in Fresnel glass (n = 1.5), a perfect mirror on its right (the wall
  x = 1) and four opaque walls of different colours (floor, back, left, ceiling of the box
  [-1, 1]^3; the side behind the camera is open). One point light; 512 x 512.

  Parameters: data_dir (folder with happy_buddha.ply), resx, resy, spp, backend, resolution,
  max_depth, as in bunny.xml.
  Buddha placement: bbox (-20.3300, -0.000267, -20.3583)..(20.3300, 99.0123, 20.3583), y up,
  scaled to 1.3 high, standing on the floor at (0, -1, -0.4).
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
        <float name="fov" value="65"/>
        <transform name="to_world">
            <lookat origin="0, -0.05, 0.95" target="0, -0.35, -1" up="0, 1, 0"/>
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
        <point name="position" x="-0.3" y="0.7" z="0.3"/>
        <rgb name="intensity" value="1.6, 1.6, 1.6"/>
    </emitter>

    <shape type="ply" id="buddha">
        <string name="filename" value="$data_dir/happy_buddha.ply"/>
        <transform name="to_world">
            <translate x="0" y="0.000267" z="0"/>
            <scale value="0.0131296"/>
            <translate x="0" y="-0.999" z="-0.4"/>
        </transform>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.5"/>
            <float name="ext_ior" value="1.0"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="mirror_right">
        <transform name="to_world"><rotate y="1" angle="-90"/><translate x="1"/></transform>
        <bsdf type="conductor"><string name="material" value="none"/></bsdf>
    </shape>
    <shape type="rectangle" id="wall_floor">
        <transform name="to_world"><rotate x="1" angle="-90"/><translate y="-1"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.75, 0.75, 0.72"/></bsdf>
    </shape>
    <shape type="rectangle" id="wall_back">
        <transform name="to_world"><translate z="-1"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.25, 0.35, 0.7"/></bsdf>
    </shape>
    <shape type="rectangle" id="wall_left">
        <transform name="to_world"><rotate y="1" angle="90"/><translate x="-1"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.7, 0.25, 0.2"/></bsdf>
    </shape>
    <shape type="rectangle" id="wall_ceiling">
        <transform name="to_world"><rotate x="1" angle="90"/><translate y="1"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.3, 0.65, 0.3"/></bsdf>
    </shape>
</scene>
