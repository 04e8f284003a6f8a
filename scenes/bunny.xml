<?xml version="1.0" encoding="utf-8"?>
<!--
  The paper's scene 1 (docs/apit.md, section 7): the Stanford Bunny (bunny.ply, 4,968
  triangles) in Fresnel glass (n = 1.5) inside a closed box [-1, 1]^3, between two perfect
  mirrors (the left and right walls), three textured opaque walls (floor, back, ceiling:
  Mitsuba checkerboard textures, generated, nothing downloaded) and a plain front wall behind
  the camera; one point light; 512 x 512.

  Parameters (mi.load_file(path, name=value) or `apit render -D name=value`):
    data_dir    folder that holds bunny.ply ($APIT_DATA_DIR; apit_mitsuba.scenes.load_scene
                fills it in and says where to get the mesh when it is missing)
    resx, resy  film size (default 512 x 512)
    spp         samples per pixel of the sampler (default 1)
    backend     apit_whitted backend: mitsuba | apit | abuffer (default apit)
    resolution  A-Buffer pixels per cube-face side (default 128)
    max_depth   path segments, Mitsuba's convention (default 8)
  The A-PIT cube is centred on the camera (the integrator's default).
  Bunny placement: bbox (-0.95428, -0.92544, -0.73048)..(0.88330, 0.89470, 0.69537) moved to
  its base centre, scaled to 0.9 high, standing on the floor at (0, -1, -0.3).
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
            <lookat origin="0, 0, 0.9" target="0, -0.45, -1" up="0, 1, 0"/>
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
        <point name="position" x="0" y="0.5" z="0.1"/>
        <rgb name="intensity" value="1.6, 1.6, 1.6"/>
    </emitter>

    <bsdf type="conductor" id="mirror">
        <string name="material" value="none"/>
    </bsdf>

    <shape type="ply" id="bunny">
        <string name="filename" value="$data_dir/bunny.ply"/>
        <transform name="to_world">
            <translate x="0.03549" y="0.92544" z="0.017555"/>
            <scale value="0.494468"/>
            <translate x="0" y="-0.999" z="-0.3"/>
        </transform>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.5"/>
            <float name="ext_ior" value="1.0"/>
        </bsdf>
    </shape>

    <!-- The box: rectangles are [-1, 1]^2 in z = 0 facing +z, turned to face inwards. -->
    <shape type="rectangle" id="wall_left">
        <transform name="to_world"><rotate y="1" angle="90"/><translate x="-1"/></transform>
        <ref id="mirror"/>
    </shape>
    <shape type="rectangle" id="wall_right">
        <transform name="to_world"><rotate y="1" angle="-90"/><translate x="1"/></transform>
        <ref id="mirror"/>
    </shape>
    <shape type="rectangle" id="wall_floor">
        <transform name="to_world"><rotate x="1" angle="-90"/><translate y="-1"/></transform>
        <bsdf type="diffuse">
            <texture type="checkerboard" name="reflectance">
                <rgb name="color0" value="0.85, 0.85, 0.8"/>
                <rgb name="color1" value="0.15, 0.15, 0.2"/>
                <transform name="to_uv"><scale x="4" y="4"/></transform>
            </texture>
        </bsdf>
    </shape>
    <shape type="rectangle" id="wall_back">
        <transform name="to_world"><translate z="-1"/></transform>
        <bsdf type="diffuse">
            <texture type="checkerboard" name="reflectance">
                <rgb name="color0" value="0.75, 0.55, 0.35"/>
                <rgb name="color1" value="0.3, 0.2, 0.15"/>
                <transform name="to_uv"><scale x="3" y="3"/></transform>
            </texture>
        </bsdf>
    </shape>
    <shape type="rectangle" id="wall_ceiling">
        <transform name="to_world"><rotate x="1" angle="90"/><translate y="1"/></transform>
        <bsdf type="diffuse">
            <texture type="checkerboard" name="reflectance">
                <rgb name="color0" value="0.7, 0.75, 0.8"/>
                <rgb name="color1" value="0.35, 0.4, 0.5"/>
                <transform name="to_uv"><scale x="2" y="2"/></transform>
            </texture>
        </bsdf>
    </shape>
    <shape type="rectangle" id="wall_front">
        <transform name="to_world"><rotate y="1" angle="180"/><translate z="1"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.5, 0.5, 0.6"/></bsdf>
    </shape>
</scene>
