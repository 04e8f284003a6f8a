"""Scenes as Mitsuba users have them: the gallery (Mitsuba's Cornell box, environment maps,
rough / plastic / thin-dielectric materials, instances), each checked against references
no one here wrote: Mitsuba's own ``path`` integrator and the ``mitsuba`` (Embree) backend.

Measured on this machine (2 cores, llvm_ad_rgb) when these tests were written (2026-12-16):
- gallery, 64x64, 16 spp, max_depth 8: apit vs mitsuba 0 differing pixels on every scene;
- relMSE against an 8192-spp ``path`` reference (24x24, max_depth 2, mean of 2 seeds, pixels
  that see an emitter left out), apit backend: Cornell box 2.29e-3 / 6.93e-4 / 1.78e-4 at
  16 / 64 / 256 spp, slope -0.92 (``path`` itself 2.84e-3 / 6.57e-4 / 1.38e-4); env_diffuse
  2.39e-2 / 6.44e-3 / 1.65e-3, slope -0.97 (``path`` 2.63e-2 / 6.03e-3 / 1.69e-3);
- delta-only scene, 256 spp: relMSE 2.99e-4 (``path`` 5.84e-4), means 0.2763 / 0.2771;
- instances, 32x32, max_depth 2: image mean 0.38500 with both backends, ``path`` 0.38459.
"""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from apit_mitsuba.comparison import agreement
from apit_mitsuba.intersection import backends
from apit_mitsuba.scenes import stock as gallery
from apit_mitsuba import scenes
from apit_mitsuba.integrator import whitted
from apit_mitsuba.cli import main as cli_main
from apit_mitsuba.integrator.render import make_integrator, render_progressive
from apit_mitsuba.intersection.tessellate import segments, tessellate_scene


def relmse(a, ref):
    """Relative MSE with eps 0.01 (as :mod:`apit_mitsuba.comparison.image_metrics`)."""
    return float(np.mean((a - ref) ** 2 / (ref ** 2 + 1e-2)))


def path_render(scene, spp, seed, max_depth=2):
    return np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": "path", "max_depth": max_depth}), spp=spp, seed=seed))


# --------------------------------------------------------------------------------------
# Every gallery scene: custom backends equal Embree except where a hit differs
# --------------------------------------------------------------------------------------

#: The abuffer's render is checked on one scene (each render compiles its own kernel, about
#: 7 s on this machine); its hits are replayed on every scene where a pixel differs.
ABUFFER_RENDERED = ("cornell",)


@pytest.mark.parametrize("name", sorted(gallery.GALLERY))
def test_gallery_scene_renders_alike_with_every_backend(name):
    """apit (and abuffer) against mitsuba, same seed, hit signatures on: pixels whose every
    hit agreed are equal to float rounding; pixels where a hit differed are few (<= 1 %),
    and where there are any, every ray of the frame replayed through both backends that
    answers differently is classified by geometry (a tie on an edge, a graze), none
    unexplained. No image is black, none has a NaN."""
    scene = scenes.load_scene(name, 20)
    names = ("mitsuba", "apit", "apit_fast") + (("abuffer",) if name in ABUFFER_RENDERED else ())
    res = {b: render_progressive(scene, make_integrator(b, resolution=32, max_depth=6,
                                                        fresnel="exact", hit_signature=True),
                                 2, 2, seed=3)
           for b in names}
    ref = res["mitsuba"]
    assert ref.image.mean() > 0.02
    differ = False
    for b in names[1:]:
        img = res[b].image
        assert np.isfinite(img).all()
        assert img.mean() > 0.02
        same = res[b].signature == ref.signature
        close = np.abs(img - ref.image) <= 1e-4 + 1e-3 * np.abs(ref.image)
        assert close[same].all(), (b, int((~close[same]).sum()))
        assert (~same).mean() <= 0.01, (b, int((~same).sum()))
        differ |= bool((~same).any())
    if differ or name in ABUFFER_RENDERED:
        rays = agreement.record_rays(scene, "mitsuba", max_depth=6)
        for b in ("apit", "abuffer", "apit_fast"):
            rep = agreement.hit_agreement(scene, rays, backends.MitsubaBackend(),
                                          backends.make_backend(b, resolution=32))
            assert rep["rays"] > 400
            assert rep["classes"]["unexplained"] == 0 and rep["classes"]["t_only"] == 0, rep


# --------------------------------------------------------------------------------------
# Convergence to Mitsuba's own path tracer
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["cornell", "env_diffuse"])
def test_direct_light_converges_to_path_like_path(name):
    """max_depth 2 (direct light, area or environment light with MIS): relMSE of
    apit_whitted (apit backend) against an 8192-spp ``path`` reference falls as 1/spp (fitted
    slope over 16 / 64 / 256 spp in [-1.3, -0.75]) and at each spp is within 1.5x of
    ``path``'s own relMSE (each the mean of two seeds). A bias (a missing emission term, a
    wrong MIS weight, a wrong pdf) would make the error level off.

    Pixels that see an emitter directly (``path`` at max_depth 1 is not black there) are left
    out of the relMSE: at the light's edge a pixel's error is the camera's pixel jitter over
    a light 60x brighter than its surroundings, the same estimator in both integrators, and
    its heavy tail alone decided the measured ratios (one such pixel: relMSE 3.4 at 64 spp)."""
    scene = scenes.load_scene(name, 24)
    ref = path_render(scene, 8192, seed=12345)
    lit = path_render(scene, 256, seed=99, max_depth=1).max(axis=-1) == 0
    assert lit.mean() > 0.5
    integ = make_integrator("apit", resolution=32, max_depth=2)
    spps = [16, 64, 256]
    ours, theirs = [], []
    for spp in spps:
        ours.append(np.mean([relmse(render_progressive(scene, integ, spp, spp,
                                                       seed=10 * spp + k).image[lit], ref[lit])
                             for k in range(2)]))
        theirs.append(np.mean([relmse(path_render(scene, spp, seed=777 + 10 * spp + k)[lit],
                                      ref[lit]) for k in range(2)]))
    slope = np.polyfit(np.log(np.array(spps)), np.log(ours), 1)[0]
    print(name, "whitted", ours, "path", theirs, "slope", slope)
    assert -1.3 <= slope <= -0.75, (ours, slope)
    for a, b in zip(ours, theirs):
        assert a <= 1.5 * b, (ours, theirs)


def delta_scene(width=24):
    """Only delta BSDFs (a glass ball, a gold mirror ball, a thin-dielectric pane) in front
    of the gallery's environment map: every path of ``path`` takes delta bounces only."""
    T = mi.ScalarTransform4f
    d = gallery.env_materials(width, width)
    for k in ("floor", "rough_metal", "plastic"):
        del d[k]
    d["mirror"] = gallery._ball("mirror", (-0.75, 0.35, 0.0), 0.35,
                                {"type": "conductor", "material": "Au"})
    d["pane"]["to_world"] = T().translate([0.0, 0.4, 0.8]).scale([0.5, 0.4, 1.0])
    return mi.load_dict(d)


def test_delta_only_scene_equals_path():
    """With delta materials only (glass with exact Fresnel, a conductor, a thin dielectric)
    Whitted's sampled path is the path ``path`` samples (reflect or refract by Fresnel,
    environment on escape), so the 256-spp images agree within their noise: Whitted's relMSE
    against a 2048-spp ``path`` reference is at most 2x ``path``'s own at 256 spp (measured:
    0.5x), and the image means agree within 2 %. The test can fail: cutting the delta chains
    short (max_depth 3: no path through the glass ball and out again) more than doubles it."""
    scene = delta_scene()
    ref = path_render(scene, 2048, seed=1, max_depth=8)
    ours = render_progressive(scene, make_integrator("mitsuba", max_depth=8, fresnel="exact"),
                              256, 256, seed=2).image
    theirs = path_render(scene, 256, seed=3, max_depth=8)
    a, b = relmse(ours, ref), relmse(theirs, ref)
    print("delta-only relMSE whitted", a, "path", b, "means", ours.mean(), ref.mean())
    assert a <= 2 * b
    assert abs(ours.mean() / ref.mean() - 1) < 0.02
    short = render_progressive(scene, make_integrator("mitsuba", max_depth=3, fresnel="exact"),
                               256, 256, seed=2).image
    assert relmse(short, ref) > 2 * b


# --------------------------------------------------------------------------------------
# Instances
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", ["mitsuba", "apit"])
def test_instances_are_shaded_like_path_does(backend):
    """Regression: an instance of a shape group rendered black with the mitsuba backend
    (materials were looked up from top-level shapes only: image mean 0.0 against ``path``'s
    0.166). At max_depth 2 both integrators compute the direct light (a directional sun and a
    constant sky), so the image means agree within 3 %, and the instanced balls are lit."""
    scene = scenes.load_scene("instances", 32)
    ref = path_render(scene, 256, seed=5)
    img = render_progressive(scene, make_integrator(backend, resolution=32, max_depth=2),
                             64, 64, seed=6).image
    print(backend, "instances mean", img.mean(), "path", ref.mean())
    assert ref.mean() > 0.05
    assert abs(img.mean() / ref.mean() - 1) < 0.03
    # The instanced geometry itself (not just the floor) is lit: the plastic balls are red.
    red = img[..., 0] > 1.5 * img[..., 2] + 0.02
    assert red.mean() > 0.05


def test_instance_hits_map_back_to_the_instanced_mesh():
    """A hit on an instance through the apit backend carries the instance, the mesh's index
    in its group and its triangle, as Embree's does; the surface interaction is the same."""
    scene = scenes.load_scene("instances", 8)
    rng = np.random.default_rng(4)
    n = 4000
    o = np.tile([0.0, 2.2, 3.4], (n, 1)) + rng.normal(0, 0.05, (n, 3))
    target = np.c_[rng.uniform(-1.3, 1.3, n), rng.uniform(0.0, 0.5, n), rng.uniform(-1.3, 1.3, n)]
    d = target - o
    ray = mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))
    be = backends.make_backend("apit", resolution=32)
    be.prepare(scene)
    a = scene.ray_intersect_preliminary(ray, coherent=False, active=True)
    b = be.intersect(scene, ray, mi.Bool(True))
    inst_a = np.array(dr.reinterpret_array(mi.UInt32, a.instance))
    inst_b = np.array(dr.reinterpret_array(mi.UInt32, b.instance))
    va = np.array(a.is_valid())
    assert (inst_a[va] != 0).mean() > 0.3          # many rays hit instances
    same = (np.array(a.prim_index) == np.array(b.prim_index)) & (inst_a == inst_b) & \
        (np.array(a.shape_index) == np.array(b.shape_index))
    assert same[va].mean() > 0.999
    sa, sb = a.compute_surface_interaction(ray), b.compute_surface_interaction(ray)
    pa, pb = np.array(sa.p), np.array(sb.p)
    ok = va & same
    assert np.abs(pa[:, ok] - pb[:, ok]).max() < 1e-4
    assert np.array_equal(np.array(dr.reinterpret_array(mi.UInt32, sa.bsdf()))[ok],
                          np.array(dr.reinterpret_array(mi.UInt32, sb.bsdf()))[ok])


# --------------------------------------------------------------------------------------
# Analytic shapes: tessellate, or a clear error
# --------------------------------------------------------------------------------------

def sphere_scene():
    return mi.load_dict({
        "type": "scene",
        "ball": {"type": "sphere", "center": [0, 0, 3], "radius": 0.7,
                 "bsdf": {"type": "diffuse", "id": "chalk"}},
        "lamp": {"type": "disk", "to_world": mi.ScalarTransform4f().translate([0, 1.5, 3])
                 .rotate([1, 0, 0], 90).scale(0.5),
                 "emitter": {"type": "area", "radiance": {"type": "rgb", "value": [20, 20, 20]}}},
        "sensor": {"type": "perspective", "fov": 40,
                   "film": {"type": "hdrfilm", "width": 24, "height": 24,
                            "rfilter": {"type": "box"}}}})


def test_analytic_shape_without_tessellate_is_a_clear_error():
    with pytest.raises(whitted.UnsupportedSceneError, match=r"'(ball|lamp)'.*analytic.*tessellate"):
        make_integrator("mitsuba").prepare(sphere_scene())


def test_tessellated_sphere_has_the_stated_accuracy_and_renders_like_the_sphere():
    """Every mesh vertex lies on the sphere and every edge's midpoint within 2 eps * r of it
    (the quads' diagonals; the circle segments within eps * r);
    the tessellated scene (area light on a tessellated disk included) renders with apit as
    with mitsuba, and Mitsuba's path on it matches path on the analytic shapes (mean 1 %)."""
    eps = 1e-3
    analytic = sphere_scene()
    scene = tessellate_scene(analytic, eps)
    ball = [s for s in scene.shapes() if s.id() == "ball"][0]
    assert ball.is_mesh() and ball.bsdf().id() == "chalk"
    v = np.array(ball.vertex_positions_buffer()).reshape(-1, 3) - [0, 0, 3]
    f = np.array(ball.faces_buffer()).reshape(-1, 3)
    assert np.abs(np.linalg.norm(v, axis=1) - 0.7).max() < 1e-5
    mid = (v[f] + v[np.roll(f, 1, axis=1)]) / 2
    sag = 0.7 - np.linalg.norm(mid, axis=-1)
    assert sag.max() <= 2 * eps * 0.7
    assert np.median(sag) <= eps * 0.7 * 1.001
    assert len(f) >= 2 * segments(eps) * (segments(eps) // 2 - 1)
    assert [e for e in scene.emitters() if e.get_shape() is not None]
    a = render_progressive(scene, make_integrator("apit", resolution=32, max_depth=3), 16, 16).image
    m = render_progressive(scene, make_integrator("mitsuba", max_depth=3), 16, 16).image
    assert a.mean() > 0.02 and np.mean(np.abs(a - m) > 1e-3) < 0.01
    p_mesh = path_render(scene, 512, 1, max_depth=3)
    p_sphere = path_render(analytic, 512, 1, max_depth=3)
    assert abs(p_mesh.mean() / p_sphere.mean() - 1) < 0.01
    # The integrator's own option traces the same meshes: the same image, from the
    # analytic scene, with every backend.
    for backend, img in (("apit", a), ("mitsuba", m)):
        own = render_progressive(analytic, make_integrator(backend, resolution=32, max_depth=3,
                                                           tessellate=eps), 16, 16).image
        assert np.abs(own - img).max() <= 1e-5, backend


# --------------------------------------------------------------------------------------
# Errors before the render, in plain words
# --------------------------------------------------------------------------------------

class _NoComponents(mi.BSDF):
    """A BSDF with no component at all (empty mi.BSDFFlags)."""

    def sample(self, ctx, si, s1, s2, active=True):
        return dr.zeros(mi.BSDFSample3f), mi.Color3f(0)

    def eval(self, ctx, si, wo, active=True):
        return mi.Color3f(0)

    def pdf(self, ctx, si, wo, active=True):
        return mi.Float(0)

    def eval_pdf(self, ctx, si, wo, active=True):
        return mi.Color3f(0), mi.Float(0)

    def traverse(self, callback):
        pass

    def to_string(self):
        return "NoComponents[]"


mi.register_bsdf("apit_test_no_components", lambda props: _NoComponents(props))


def _box_with(extra: dict):
    d = scenes.scene_dict("diffuse", 8)
    d.update(extra)
    return mi.load_dict(d)


def test_bsdf_with_no_meaning_is_an_error_from_prepare():
    scene = _box_with({"block": {"type": "cube", "bsdf": {"type": "apit_test_no_components",
                                                           "id": "void"}}})
    with pytest.raises(whitted.UnsupportedSceneError, match=r"'block'.*'void'.*no component"):
        make_integrator("mitsuba").prepare(scene)


def test_medium_is_an_error_from_prepare():
    scene = _box_with({"block": {"type": "cube", "bsdf": {"type": "dielectric"},
                                 "interior": {"type": "homogeneous", "id": "fog"}}})
    with pytest.raises(whitted.UnsupportedSceneError, match=r"'block'.*medium 'fog'"):
        make_integrator("apit").prepare(scene)


def test_unsupported_shape_type_is_an_error_from_prepare(tmp_path):
    curve = tmp_path / "hair.txt"
    curve.write_text("0 0 0 0.01\n0 0.5 0 0.01\n")
    scene = _box_with({"hair": {"type": "linearcurve", "filename": str(curve)}})
    with pytest.raises(whitted.UnsupportedSceneError, match=r"'hair'.*LinearCurve"):
        make_integrator("mitsuba").prepare(scene)


@pytest.mark.parametrize("scene_extra, must", [
    ('<shape type="sphere" id="ball"/>', ["'ball'", "--tessellate"]),
    ('<shape type="cube" id="box"><bsdf type="dielectric"/>'
     '<medium type="homogeneous" name="interior" id="fog"/></shape>', ["'box'", "'fog'"])])
def test_cli_prints_one_line_and_exits_non_zero(tmp_path, capsys, scene_extra, must):
    xml = tmp_path / "s.xml"
    xml.write_text('<scene version="3.0.0"><sensor type="perspective"><film type="hdrfilm">'
                   '<integer name="width" value="8"/><integer name="height" value="8"/>'
                   '</film></sensor><emitter type="point"><point name="position" x="0" y="0" '
                   'z="-2"/></emitter>' + scene_extra + '</scene>')
    rc = cli_main(["render", str(xml), "--backend", "mitsuba", "--spp", "1", "--quiet",
                   "-o", str(tmp_path / "x.exr")])
    err = capsys.readouterr().err
    assert rc == 1 and len(err.strip().splitlines()) == 1, err
    assert all(m in err for m in must), err


def test_scalar_variant_is_a_clear_error_and_a_chosen_variant_is_kept():
    """With a scalar variant chosen before the import, apit_mitsuba imports, keeps the
    variant, and loading apit_whitted names the JIT variants it needs (issue 16: the
    variant is the user's, never silently changed); a JIT variant the user chose stays
    chosen."""
    code = ("import apit_drjit, mitsuba as mi; mi.set_variant('scalar_rgb'); import apit_mitsuba;"
            " print(mi.variant()); mi.load_dict({'type': 'apit_whitted'})")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode != 0 and r.stdout.strip() == "scalar_rgb", (r.stdout, r.stderr)
    assert "llvm_ad_rgb" in r.stderr and "scalar_rgb" in r.stderr
    for variant in ("llvm_ad_spectral", "llvm_ad_mono"):
        code = (f"import apit_drjit, mitsuba as mi; mi.set_variant('{variant}'); "
                "import apit_mitsuba; mi.load_dict({'type': 'apit_whitted'}); "
                "print(mi.variant())")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert r.returncode == 0 and r.stdout.strip().endswith(variant), r.stderr
    code = ("import apit_drjit, mitsuba as mi; mi.set_variant('llvm_ad_rgb'); "
            "import apit_mitsuba; print(mi.variant())")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip().endswith("llvm_ad_rgb"), r.stderr


# --------------------------------------------------------------------------------------
# Mitsuba's conventions: unbounded depth, -D, default output
# --------------------------------------------------------------------------------------

def test_unbounded_depth_with_russian_roulette_matches_a_deep_bounded_render():
    """max_depth = -1 in a closed mirror-and-glass scene ends (Russian roulette from rr_depth)
    and its mean equals a max_depth = 32 render within 3 % (roulette is unbiased)."""
    scene = scenes.load_scene("default", 24)
    a = render_progressive(scene, make_integrator("mitsuba", max_depth=-1, rr_depth=3), 64, 64,
                           seed=1).image
    b = render_progressive(scene, make_integrator("mitsuba", max_depth=32), 64, 64,
                           seed=2).image
    assert np.isfinite(a).all() and abs(a.mean() / b.mean() - 1) < 0.03


def test_cli_defines_and_default_output_beside_the_scene(tmp_path):
    xml = tmp_path / "box.xml"
    xml.write_text('<scene version="3.0.0"><default name="w" value="8"/>'
                   '<sensor type="perspective"><film type="hdrfilm">'
                   '<integer name="width" value="$w"/><integer name="height" value="6"/>'
                   '</film></sensor><emitter type="constant"/>'
                   '<shape type="cube"><transform name="to_world"><translate z="4"/>'
                   '</transform></shape></scene>')
    assert cli_main(["render", str(xml), "-D", "w=12", "--spp", "1", "--quiet",
                     "--backend", "apit", "--resolution", "8"]) == 0
    info = json.loads((tmp_path / "box.json").read_text())
    assert info["film"] == [12, 6] and info["defines"] == {"w": "12"}
    assert info["capped_rays"] == 0
    assert cli_main(["render", str(xml), "-D", "nope=1", "--quiet"]) == 1


@pytest.mark.parametrize("args, option", [
    (["--resolution", "0"], "--resolution"), (["--spp", "0"], "--spp"),
    (["--spp-per-frame", "-1"], "--spp-per-frame"), (["--max-depth", "0"], "--max-depth"),
    (["--max-depth", "-3"], "--max-depth"), (["--split-depth", "-1"], "--split-depth"),
    (["--rr-depth", "0"], "--rr-depth"), (["--seed", "-1"], "--seed"),
    (["--film", "0x8"], "--film"), (["--tessellate", "2"], "--tessellate"),
    (["--spp", "3", "--spp-per-frame", "2"], "--spp")])
def test_cli_option_out_of_range_is_one_line(capsys, args, option):
    try:
        rc = cli_main(["render", "default", "--quiet", *args])
    except SystemExit as e:      # argparse's own checks exit
        rc = e.code
    err = capsys.readouterr().err
    assert rc not in (0, None)
    assert len(err.strip().splitlines()) == 1 and option in err and "Traceback" not in err


# --------------------------------------------------------------------------------------
# Capped rays are never silent
# --------------------------------------------------------------------------------------

def test_capped_rays_are_counted_and_warned_about(monkeypatch):
    """The A-PIT walk flags rays that reach its frustum-step cap (``Hits.capped``). A
    structure whose walk reports every ray with a positive direction x as capped (the real
    structure, its flag forced) must give exactly that many capped rays in the render's
    count and a warning; the same render unforced counts 0."""
    scene = scenes.load_scene("diffuse", 8)
    integ = make_integrator("apit", resolution=16, max_depth=2)
    res = render_progressive(scene, integ, 1)
    assert res.capped == 0
    accel = integ.backend._accel
    real = accel.intersect

    def capped_intersect(o, d, tmax=float("inf"), **kw):
        hits = real(o, d, tmax, **kw)
        hits.capped = mi.Bool(hits.capped) | (mi.Vector3f(d).x > 0)
        return hits

    monkeypatch.setattr(accel, "intersect", capped_intersect)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = render_progressive(scene, integ, 1)
    # Camera rays only at max_depth 2: one per pixel, half of them to the right.
    sensor_dirs = res.image.shape[0] * res.image.shape[1]
    assert 0.3 * sensor_dirs < res.capped < 0.7 * sensor_dirs
    assert any("frustum-step cap" in str(w.message) for w in caught)
