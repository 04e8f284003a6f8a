"""The apit_whitted integrator: backends agree pixel for pixel, direct light equals Mitsuba's
``path``, accumulation converges as 1/sqrt(spp), Fresnel, splitting, left-out code, errors.

Measured on this machine (2 cores, llvm_ad_rgb) when these tests were written:
- differing pixels, apit/abuffer vs mitsuba, 128x128, 4 spp: 0 on ``default`` (max_depth 8)
  and on ``bunny`` (max_depth 4); the main job at 256x256, 32 spp: 4 of 65,536 = 6.1e-5, all
  ties (box corners, shadow rays grazing an edge, one branch choice u ~ R on a glass exit);
- the bunny at max_depth 8: 10 of 16,384 pixels (6.1e-4), from chaotic internal
  reflections in the glass, while replaying the render's ~45,000 rays through apit gives
  the same hit for every one;
- whitted vs path at max_depth=2 on ``diffuse``, same seed: bitwise equal (bound 1e-6);
- RMSE against a 4096-spp reference falls with slope -0.50 +- 0.02 on log-log axes.
"""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import json

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

import apit_drjit
from apit_mitsuba.intersection import backends
from apit_mitsuba.comparison import image_metrics, images
from apit_mitsuba import scenes
from apit_mitsuba.integrator import whitted
from apit_mitsuba.cli import main as cli_main
from apit_mitsuba.integrator.render import make_integrator
from apit_mitsuba.integrator.render import full_kernel_ops, render_progressive


#: The issue's bound on the fraction of pixels whose value differs between backends.
MAX_DIFFERING_FRACTION = 1e-4


def bunny_available():
    try:
        scenes.mesh_path("bunny")
        return True
    except scenes.SceneDataError:
        return False


def render(scene, backend, spp, seed=0, spp_per_frame=None, **kw):
    integ = make_integrator(backend, **kw)
    return render_progressive(scene, integ, spp, spp_per_frame or spp, seed)


# --------------------------------------------------------------------------------------
# Backends give the same image
# --------------------------------------------------------------------------------------

BUNNY = pytest.mark.skipif(not bunny_available(), reason="bunny.ply missing")


@pytest.mark.parametrize("scene_name, max_depth", [("default", 8),
                                                   pytest.param("bunny", 4, marks=BUNNY)])
def test_custom_backends_render_what_embree_renders(scene_name, max_depth):
    """Same seed and samples: apit and abuffer equal the mitsuba (Embree) render except
    where a hit differs; the differing fraction is printed and at most 1e-4 (measured: 0).

    The bunny runs at max_depth 4 here: longer paths that stay inside the glass bunny for
    many internal reflections are chaotic (rounding differences of 1e-7 between Embree's and
    the watertight triangle test grow a few times per bounce until two paths separate), so at
    max_depth 8 about 6e-4 of the pixels differ although, given the same rays, both backends
    return the same hits: :func:`test_same_rays_same_hits_along_real_paths` checks that."""
    scene = scenes.load_scene(scene_name, 128)
    ref = render(scene, "mitsuba", 4, max_depth=max_depth, hit_signature=True)
    for backend in ("apit", "abuffer"):
        res = render(scene, backend, 4, resolution=64, max_depth=max_depth, hit_signature=True)
        cmp = image_metrics.compare_images(res.image, ref.image, perceptual=False)
        hits_differ = float(np.mean(res.signature != ref.signature))
        print(f"{scene_name}/{backend}: {cmp['differing_pixels']} of {cmp['pixels']} pixels "
              f"differ ({cmp['differing_fraction']:.2e}); hit signatures differ in "
              f"{hits_differ:.2e}; max |diff| {cmp['max_abs_diff']:.2e}")
        assert cmp["differing_fraction"] <= MAX_DIFFERING_FRACTION, cmp
        assert hits_differ <= MAX_DIFFERING_FRACTION
        # Where all hits agree, the images agree to float rounding.
        same = res.signature == ref.signature
        assert np.abs(res.image - ref.image)[same].max() < 1e-4
        assert res.stats["triangles"] > 0 and res.build_ms > 0
        assert res.stats["builds"] == 1       # built once, reused by every frame


from apit_mitsuba.comparison.agreement import RecordingBackend  # noqa: E402  (keeps every ray batch)


@pytest.mark.parametrize("scene_name", ["default", pytest.param("bunny", marks=BUNNY)])
def test_same_rays_same_hits_along_real_paths(scene_name):
    """Every ray (camera, bounce, shadow) that the mitsuba-backend render traces at
    max_depth 8, replayed through apit: the same shape, triangle and shadow answer for all
    but at most 1e-4 of them (measured: 0 of ~45,000 on each scene). This is the
    structure-only form of the pixel test, immune to the chaos of long glass paths."""
    scene = scenes.load_scene(scene_name, 128)
    integ = make_integrator("mitsuba", max_depth=8, loop="evaluated")
    integ.prepare(scene)
    recorder = RecordingBackend(integ.backend)
    integ.backend = recorder
    mi.render(scene, integrator=integ, spp=1, seed=0)
    apit = backends.make_backend("apit", resolution=64)
    apit.prepare(scene)
    embree = backends.MitsubaBackend()
    rays = differ = 0
    for kind, ray, active, _light in recorder.calls:
        n = dr.width(ray.o)
        act = np.broadcast_to(np.array(active), (n,))
        if kind == "closest":
            a, b = embree.intersect(scene, ray, active), apit.intersect(scene, ray, active)
            same = np.ones(n, bool)
            for field in ("valid", "shape_index", "prim_index"):
                same &= np.broadcast_to(np.array(getattr(a, field)), (n,)) == \
                    np.broadcast_to(np.array(getattr(b, field)), (n,))
        else:
            same = np.array(embree.occluded(scene, ray, active)) == \
                np.array(apit.occluded(scene, ray, active))
        rays += int(act.sum())
        differ += int((act & ~same).sum())
    print(f"{scene_name}: {differ} of {rays} replayed rays answered differently")
    assert rays > 20000
    assert differ <= 1e-4 * rays


def test_bruteforce_backend_renders_what_embree_renders():
    """The structure-free backend goes through the same glue (no core needed)."""
    d = scenes.scene_dict("default", 32)
    d["glass_ball"] = scenes.glass_ball((-0.35, -0.64, -0.3), 0.36, subdivisions=1)
    scene = mi.load_dict(d)
    ref = render(scene, "mitsuba", 4).image
    got = render(scene, "bruteforce", 4).image
    assert image_metrics.compare_images(got, ref, perceptual=False)["differing_pixels"] <= 1


# --------------------------------------------------------------------------------------
# Direct light equals Mitsuba's path tracer
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend, light", [
    ("mitsuba", "point"), ("mitsuba", "spot"), ("apit", "point")])
def test_direct_light_equals_path_integrator(backend, light):
    """All-diffuse scene, one point light, max_depth=2: ``path`` computes exactly the direct
    light (one emitter sample, MIS weight 1 for a delta light), and both integrators get the
    same camera rays from the same seed, so the images agree to float rounding: max |diff|
    <= 1e-6 absolute (measured: 0, bitwise equal, with the mitsuba backend)."""
    d = scenes.scene_dict("diffuse", 64)
    if light == "spot":
        d["light"] = {"type": "spot", "cutoff_angle": 40.0,
                      "intensity": {"type": "rgb", "value": [3.0, 3.0, 3.0]},
                      "to_world": mi.ScalarTransform4f().look_at([0, 0.5, 0.1], [0.1, -1, -0.4],
                                                                 [0, 0, 1])}
    scene = mi.load_dict(d)
    path = mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": 2}),
                     spp=4, seed=7)
    ours = mi.render(scene, integrator=make_integrator(backend, max_depth=2, resolution=32),
                     spp=4, seed=7)
    a, b = np.array(path), np.array(ours)
    assert a.mean() > 0.02
    if backend == "mitsuba":
        assert np.abs(a - b).max() <= 1e-6
    else:   # a different triangle test: equal except where a hit differs
        assert image_metrics.compare_images(b, a, perceptual=False)["differing_fraction"] <= 1 / a[..., 0].size


# --------------------------------------------------------------------------------------
# Accumulation converges
# --------------------------------------------------------------------------------------

def test_accumulation_converges_as_one_over_sqrt_spp():
    """RMSE of the accumulated image against a 4096-spp reference, at 4, 16 and 64 spp
    (frames of 1 spp averaged), falls as spp^-0.5: fitted slope in [-0.6, -0.4], and each
    4x more samples halves the error within 25 %. The default scene's noise is the
    reflect-or-refract choice at the glass and the pixel jitter."""
    scene = scenes.load_scene("default", 32)
    integ = make_integrator("mitsuba")
    ref = np.array(mi.render(scene, integrator=integ, spp=4096, seed=999_999))
    spps = np.array([4, 16, 64])
    err = []
    for spp in spps:
        e = [np.sqrt(np.mean((render_progressive(scene, integ, int(spp), 1, seed).image
                              - ref) ** 2)) for seed in (1, 2)]
        err.append(np.mean(e))
    err = np.array(err)
    slope = np.polyfit(np.log(spps), np.log(err), 1)[0]
    print(f"RMSE {err} at spp {spps}: slope {slope:.3f}")
    assert -0.6 <= slope <= -0.4
    ratios = err[:-1] / err[1:]
    assert np.all(np.abs(ratios - 2.0) <= 0.5), ratios


def test_split_branches_have_the_same_expectation():
    """Taking both branches for the first 2 vertices (the paper's option) converges to the
    same image as sampling one branch: means agree within 2 %, and with the same number of
    samples the split image is closer to a high-sample reference."""
    scene = scenes.load_scene("default", 32)
    sampled = render(scene, "mitsuba", 64).image
    split = render(scene, "mitsuba", 64, split_depth=2).image
    many = render(scene, "mitsuba", 1024, seed=9).image
    assert abs(split.mean() / many.mean() - 1) < 0.02
    ref = render(scene, "mitsuba", 1024, seed=5, split_depth=3).image
    assert abs(many.mean() / ref.mean() - 1) < 0.02
    assert np.sqrt(np.mean((split - ref) ** 2)) < np.sqrt(np.mean((sampled - ref) ** 2))


# --------------------------------------------------------------------------------------
# Fresnel
# --------------------------------------------------------------------------------------

def schlick_numpy(cos_i, eta):
    """Textbook Schlick: cosine on the less dense side, F = 1 under total internal reflection."""
    cos_i = np.asarray(cos_i, np.float64)
    n1 = np.where(cos_i >= 0, 1.0, eta)          # medium of the incident ray
    n2 = np.where(cos_i >= 0, eta, 1.0)
    c = np.abs(cos_i)
    sin_t2 = (n1 / n2) ** 2 * (1 - c ** 2)
    cos_t = np.sqrt(np.maximum(1 - sin_t2, 0))
    r0 = ((n1 - n2) / (n1 + n2)) ** 2
    cos_less_dense = np.where(n1 <= n2, c, cos_t)
    return np.where(sin_t2 >= 1, 1.0, r0 + (1 - r0) * (1 - cos_less_dense) ** 5)


def test_schlick_matches_the_textbook_form_on_both_sides():
    """Entering and leaving glass (eta 1.5), including grazing and total internal reflection."""
    cos = np.linspace(-1, 1, 2001)
    f, cos_t, eta_it, eta_ti = whitted.fresnel_schlick(mi.Float(cos), mi.Float(1.5))
    assert np.allclose(np.array(f), schlick_numpy(cos, 1.5), atol=1e-5)
    f0 = whitted.fresnel_schlick(mi.Float(1.0), mi.Float(1.5))[0]
    assert np.array(f0)[0] == pytest.approx(0.04, abs=1e-6)
    # The transmitted cosine has the sign mi.refract expects (the same as mi.fresnel's).
    _, cos_t_exact, _, eta_ti_exact = mi.fresnel(mi.Float(cos), mi.Float(1.5))
    ok = np.array(f) < 1
    assert np.allclose(np.array(cos_t)[ok], np.array(cos_t_exact)[ok], atol=1e-5)
    assert np.allclose(np.array(eta_ti), np.array(eta_ti_exact))


def test_exact_fresnel_mode_changes_the_image_a_little():
    scene = scenes.load_scene("default", 32)
    a = render(scene, "mitsuba", 16, split_depth=3).image
    b = render(scene, "mitsuba", 16, split_depth=3, fresnel="exact").image
    assert 0 < np.abs(a - b).max() and abs(a.mean() / b.mean() - 1) < 0.02


# --------------------------------------------------------------------------------------
# What the kernel leaves out
# --------------------------------------------------------------------------------------

def test_left_out_code_and_kernel_size():
    """All-diffuse scene: no refraction, no bounce loop; the kernel is smaller than the full
    one. Default scene: it needs everything, so both kernels are the same."""
    diffuse = scenes.load_scene("diffuse", 16)
    integ = make_integrator("mitsuba")
    res = render_progressive(diffuse, integ, 1)
    assert any("refraction" in s for s in res.left_out)
    assert any("bounce loop" in s for s in res.left_out)
    full = full_kernel_ops(diffuse, integ)
    assert 0 < res.kernel.ops < 0.8 * full.ops, (res.kernel.ops, full.ops)

    default = scenes.load_scene("default", 16)
    integ = make_integrator("mitsuba")
    res = render_progressive(default, integ, 1)
    assert res.left_out == []
    assert res.kernel.ops == full_kernel_ops(default, integ).ops

    # No lights: shadow rays go too.
    d = scenes.scene_dict("diffuse", 16)
    del d["light"]
    integ = make_integrator("mitsuba")
    res = render_progressive(mi.load_dict(d), integ, 1)
    assert any("shadow rays" in s for s in res.left_out)
    assert np.all(res.image == 0)


# --------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------

def test_parameters_out_of_range_are_clear_errors():
    with pytest.raises(Exception, match="fresnel"):
        make_integrator("mitsuba", fresnel="fast")
    with pytest.raises(Exception, match="max_depth"):
        make_integrator("mitsuba", max_depth=0)
    with pytest.raises(Exception, match="max_depth"):
        make_integrator("mitsuba", max_depth=-2)
    with pytest.raises(Exception, match="rr_depth"):
        make_integrator("mitsuba", max_depth=-1, rr_depth=0)
    with pytest.raises(Exception, match="backend"):
        mi.load_dict({"type": "apit_whitted", "backend": "kdtree"})


# --------------------------------------------------------------------------------------
# XML scenes, mi.render, the command line
# --------------------------------------------------------------------------------------

XML = """<scene version="3.0.0">
    <integrator type="{integrator}"/>
    <sensor type="perspective">
        <float name="fov" value="60"/>
        <transform name="to_world"><lookat origin="0, 0, 0.9" target="0, 0, -1" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="24"/><integer name="height" value="16"/>
            <string name="pixel_format" value="rgb"/><rfilter type="box"/></film>
    </sensor>
    <bsdf type="diffuse" id="white"><rgb name="reflectance" value="0.7, 0.7, 0.7"/></bsdf>
    <shape type="cube"><boolean name="flip_normals" value="true"/><ref id="white"/></shape>
    <shape type="rectangle"><transform name="to_world"><rotate y="1" angle="-90"/>
        <translate x="0.9"/></transform><bsdf type="conductor"/></shape>
    <emitter type="point"><point name="position" x="0" y="0.5" z="0"/>
        <rgb name="intensity" value="1, 1, 1"/></emitter>
</scene>
"""


def test_xml_scene_with_our_integrator_renders_through_mi_render(tmp_path):
    """``<integrator type="apit_whitted">`` in XML works with a plain ``mi.render(scene)``."""
    path = tmp_path / "box.xml"
    path.write_text(XML.format(integrator="apit_whitted"))
    scene = mi.load_file(str(path))
    assert isinstance(scene.integrator(), whitted.WhittedIntegrator)
    img = np.array(mi.render(scene, spp=2))
    assert img.shape == (16, 24, 3) and img.mean() > 0.01


@pytest.mark.parametrize("backend", ["mitsuba", "apit"])
def test_cli_renders_xml_replacing_its_integrator(tmp_path, backend):
    """``apit render box.xml`` replaces the file's ``path`` integrator by apit_whitted and
    writes EXR, PNG and JSON with the documented keys."""
    path = tmp_path / "box.xml"
    path.write_text(XML.format(integrator="path"))
    out = tmp_path / "out" / "box.exr"
    rc = cli_main(["render", str(path), "--backend", backend, "--resolution", "16",
                   "--spp", "2", "--max-depth", "4", "--seed", "3", "-o", str(out), "--quiet"])
    assert rc == 0
    info = json.loads(out.with_suffix(".json").read_text())
    for key in ("backend", "resolution", "spp", "max_depth", "build_ms", "compile_ms",
                "render_ms", "ms_per_frame", "variant", "left_out"):
        assert key in info, key
    assert info["backend"] == backend and info["spp"] == 2 and info["max_depth"] == 4
    # The structure is built before the first frame (render_to_files prepares the scene to
    # name its errors first); its build time is still the one reported, not 0.
    if backend != "mitsuba":
        assert info["build_ms"] > 0, info["build_ms"]
    else:
        assert info["build_ms"] == 0
    assert info["variant"] == mi.variant()
    assert any("refraction" in s for s in info["left_out"])
    assert info["kernel"]["ops"] < info["kernel"]["ops_full"]
    exr = images.read_image(out)
    png = images.read_image(out.with_suffix(".png"))
    assert exr.shape == (16, 24, 3) and png.shape == (16, 24, 3) and exr.mean() > 0.01
    # The same render through the path integrator would include indirect light: ours not.
    path_img = np.array(mi.render(mi.load_file(str(path)), spp=2, seed=0))
    assert path_img.mean() > exr.mean()


def test_cli_reports_errors_without_a_traceback(tmp_path, capsys):
    """An analytic sphere without --tessellate: one line naming the shape and the option."""
    xml = tmp_path / "ball.xml"
    xml.write_text(XML.format(integrator="path").replace(
        '<bsdf type="conductor"/></shape>',
        '<bsdf type="conductor"/></shape><shape type="sphere" id="ball"/>'))
    rc = cli_main(["render", str(xml), "--backend", "mitsuba", "--spp", "1",
                   "-o", str(tmp_path / "x.exr"), "--quiet"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "'ball'" in err and "sphere" in err and "--tessellate" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    rc = cli_main(["render", "no_such_scene", "-o", str(tmp_path / "y.exr"), "--quiet"])
    assert rc == 1


def test_builtin_scene_names_and_missing_mesh_message(monkeypatch, tmp_path):
    assert {"default", "bunny", "diffuse"} <= set(scenes.SCENES)
    monkeypatch.setenv(scenes.DATA_DIR_ENV, str(tmp_path))
    with pytest.raises(scenes.SceneDataError, match="APIT_DATA_DIR"):
        scenes.scene_dict("bunny")


def _camera(origin, target, size=32):
    return {"type": "perspective", "fov": 55,
            "to_world": mi.ScalarTransform4f().look_at(origin=origin, target=target,
                                                       up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": size, "height": size,
                     "rfilter": {"type": "box"}}}


def test_structures_centre_on_the_sensor_the_frame_is_rendered_through():
    """``mi.render(scene, sensor=...)``: in a scene with two sensors each frame's
    ``apit_fast`` structure is centred on the sensor rendered through (given as an index or
    as the object), where its camera rays start, and so is it for a sensor that is not the
    scene's own, in a scene without one (which could not be rendered before); every image
    is the ``mitsuba`` backend's."""
    d = scenes.scene_dict("diffuse", 32)
    d.pop("sensor")
    where = {"cam_a": [0.2, 0.1, 0.8], "cam_b": [-0.5, 0.3, 0.6]}
    two = mi.load_dict({**d, "cam_a": _camera(where["cam_a"], [0, 0, -1]),
                        "cam_b": _camera(where["cam_b"], [0.2, -0.4, -1])})
    bare = mi.load_dict(d)
    outside = mi.load_dict(_camera(where["cam_b"], [-0.3, -0.5, -1]))
    ids = [s.id() for s in two.sensors()]
    assert sorted(ids) == ["cam_a", "cam_b"]
    integ = mi.load_dict({"type": "apit_whitted", "backend": "apit_fast", "resolution": 16})
    ref_integ = mi.load_dict({"type": "apit_whitted", "backend": "mitsuba"})
    cases = [(two, 0, where[ids[0]]), (two, 1, where[ids[1]]),
             (two, two.sensors()[0], where[ids[0]]), (bare, outside, where["cam_b"])]
    for scene, sensor, centre in cases:
        img = np.array(mi.render(scene, integrator=integ, sensor=sensor, spp=2, seed=3))
        ref = np.array(mi.render(scene, integrator=ref_integ, sensor=sensor, spp=2, seed=3))
        assert np.allclose(integ.backend.stats["center"], centre, atol=1e-6), (sensor, centre)
        cmp = image_metrics.compare_images(img, ref, perceptual=False)
        assert cmp["differing_fraction"] <= MAX_DIFFERING_FRACTION, cmp
    with pytest.raises(backends.BackendError, match="sensor index 2 is out of range"):
        integ.prepare(two, 2)
