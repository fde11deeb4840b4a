<?xml version="1.0" encoding="utf-8"?>
<!-- A user's own scene, Y-up as Mitsuba XML scenes often are: a sphere, a cube and a
     cylinder with diffuse and rough plastic materials, lit by one directional light.
     The dataset generator replaces the sensor below with its own cameras. -->
<scene version="3.0.0">
    <bsdf type="roughplastic" id="blue_plastic">
        <string name="distribution" value="ggx"/>
        <float name="alpha" value="0.15"/>
        <rgb name="diffuse_reflectance" value="0.1, 0.2, 0.6"/>
    </bsdf>
    <bsdf type="diffuse" id="orange_paint">
        <rgb name="reflectance" value="0.7, 0.3, 0.05"/>
    </bsdf>
    <bsdf type="diffuse" id="grey_stone">
        <rgb name="reflectance" value="0.5, 0.5, 0.48"/>
    </bsdf>

    <shape type="sphere">
        <point name="center" x="-0.5" y="0.0" z="0.0"/>
        <float name="radius" value="0.5"/>
        <ref id="blue_plastic"/>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale value="0.35"/>
            <rotate y="1" angle="30"/>
            <translate x="0.55" y="-0.15" z="0.1"/>
        </transform>
        <ref id="orange_paint"/>
    </shape>
    <shape type="cylinder">
        <point name="p0" x="0.1" y="-0.5" z="-0.6"/>
        <point name="p1" x="0.1" y="0.6" z="-0.6"/>
        <float name="radius" value="0.2"/>
        <ref id="grey_stone"/>
    </shape>

    <emitter type="directional">
        <vector name="direction" x="-0.4" y="-1.0" z="-0.3"/>
        <rgb name="irradiance" value="3.0, 3.0, 3.0"/>
    </emitter>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world">
            <lookat origin="0, 1.5, 4" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <film type="hdrfilm">
            <integer name="width" value="200"/>
            <integer name="height" value="200"/>
            <string name="pixel_format" value="rgba"/>
        </film>
    </sensor>
</scene>
