"""The plugin's intersection backends against Mitsuba's own (Embree) ray queries.

Every custom backend must hand the integrator the same PreliminaryIntersection3f that
``scene.ray_intersect_preliminary`` gives (shape, triangle, t, barycentrics), and the same
shadow-ray answers. No slack: in the closed box no ray may leak (every ray hits), and every
ray answered differently must be a classified tie or graze (:mod:`apit_mitsuba.comparison.agreement`:
a ray through an edge shared by two triangles, a hit on an edge that one test counts and
the other not), counted and printed; none unexplained.
"""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from apit_mitsuba.comparison import agreement
from apit_mitsuba.intersection import backends
from apit_mitsuba import scenes


def small_scene():
    """The default scene's layout with a coarse glass ball (80 triangles) for brute force."""
    d = scenes.scene_dict("default", 16)
    d["glass_ball"] = scenes.glass_ball((-0.35, -0.64, -0.3), 0.36, subdivisions=1)
    return mi.load_dict(d)


def camera_rays(scene, n=4096, seed=1):
    """Rays from the camera position in random directions (primary-ray-like: they start at
    the A-PIT centre) and from random points inside the box (secondary-ray-like)."""
    rng = np.random.default_rng(seed)
    c = backends.sensor_position(scene)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.repeat(c[None], n, axis=0)
    o[n // 2:] = rng.uniform(-0.95, 0.95, size=(n - n // 2, 3))
    return mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)), mi.Vector3f(*d.T.astype(np.float32)))


def pi_numpy(pi):
    return {"valid": np.array(pi.valid), "t": np.array(pi.t), "prim": np.array(pi.prim_index),
            "shape": np.array(pi.shape_index), "uv": np.array(pi.prim_uv)}


def compare_to_mitsuba(scene, backend, ray):
    backend.prepare(scene)
    active = mi.Bool(True)
    ref = pi_numpy(scene.ray_intersect_preliminary(ray, active=active))
    got = pi_numpy(backend.intersect(scene, ray, active))
    same = (ref["valid"] == got["valid"]) & (ref["shape"] == got["shape"]) & \
        (ref["prim"] == got["prim"])
    return ref, got, same


def ray_batch(kind, ray):
    """``ray`` (a ``mi.Ray3f``) as an :class:`agreement.RayBatch` for the classifier."""
    o = np.array(ray.o, np.float32).reshape(3, -1).T
    d = np.array(ray.d, np.float32).reshape(3, -1).T
    t = np.broadcast_to(np.array(ray.maxt, np.float32), (len(o),)).copy()
    return agreement.RayBatch(kind, o, d, t, np.arange(len(o)))


def classified_differences(scene, backend, batch):
    """Every ray that ``backend`` and Embree answer differently, classified; the counts are
    printed (pytest -s) so that the tie / graze figures of a run can be read."""
    r = agreement.hit_agreement(scene, [batch], backend, backends.make_backend("mitsuba"))
    found = {c: n for c, n in r["classes"].items() if n}
    print(f"{backend.name} {batch.kind}: {r['differ']} of {r['rays']} rays differ: {found}")
    return r


def assert_all_explained(r, name):
    bad = {c: r["classes"][c] for c in CLASSES_NOT_EXPLAINED if r["classes"][c]}
    assert not bad, (f"{name}: differences with Embree that no tie explains: {bad}; "
                     f"examples {[r['examples'].get(c) for c in bad]}")


#: Ray classes that are bugs, not ties (see :mod:`apit_mitsuba.comparison.agreement`).
CLASSES_NOT_EXPLAINED = ("t_only", "unexplained")


class LosesThreeHits(backends.MitsubaBackend):
    """Embree with 3 of 4,096 closest hits lost (lanes 100, 2000, 4000): the slack the old
    99.9 % bound allowed, which the strict check must catch."""
    name = "loses_three_hits"

    def intersect(self, scene, ray, active, coherent=False):
        pi = super().intersect(scene, ray, active, coherent)
        drop = mi.Bool(np.isin(np.arange(dr.width(pi.t)), [100, 2000, 4000]))
        pi.valid &= ~drop
        pi.t = dr.select(drop, dr.inf, pi.t)
        return pi


@pytest.mark.parametrize("name", ["bruteforce", "apit", "abuffer", "apit_fast"])
def test_closest_hit_matches_embree(name):
    """Closed box: 0 leaks (every ray hits); where shape and triangle agree, t and
    barycentrics equal Embree's; every other ray a classified tie or graze, none
    unexplained."""
    scene = small_scene()
    ray = camera_rays(scene)
    be = backends.make_backend(name, resolution=32)
    ref, got, same = compare_to_mitsuba(scene, be, ray)
    assert ref["valid"].all(), "the box is closed: every ray must hit"
    assert got["valid"].all(), f"{name}: {np.count_nonzero(~got['valid'])} rays leak"
    assert np.allclose(got["t"][same], ref["t"][same], rtol=1e-4, atol=1e-6)
    assert np.allclose(got["uv"][:, same], ref["uv"][:, same], atol=1e-4)
    r = classified_differences(scene, be, ray_batch("closest", ray))
    assert r["differ"] == np.count_nonzero(~same)
    assert_all_explained(r, name)


def test_strict_check_catches_three_lost_hits_of_4096():
    """The check can fail: a backend that loses 3 of 4,096 hits (99.93 % agreement, inside
    the old 99.9 % bound) leaks 3 rays, and the classifier calls all 3 unexplained."""
    scene = small_scene()
    ray = camera_rays(scene)
    be = LosesThreeHits()
    _, got, _ = compare_to_mitsuba(scene, be, ray)
    assert np.count_nonzero(~got["valid"]) == 3
    r = classified_differences(scene, be, ray_batch("closest", ray))
    assert r["differ"] == 3 and r["classes"]["unexplained"] == 3
    with pytest.raises(AssertionError, match="no tie explains"):
        assert_all_explained(r, be.name)


@pytest.mark.parametrize("name", ["bruteforce", "apit", "abuffer", "apit_fast"])
def test_shadow_rays_match_embree(name):
    """Any-hit answers equal ``scene.ray_test`` for segments between random points except
    classified endpoint ties and edge grazes (none unexplained), and the shape pointer of a
    hit is the one ``scene.shapes_dr()`` holds."""
    scene = small_scene()
    rng = np.random.default_rng(3)
    a = rng.uniform(-0.95, 0.95, size=(4096, 3)).astype(np.float32)
    b = rng.uniform(-0.95, 0.95, size=(4096, 3)).astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(*a.T), mi.Vector3f(*(b - a).T))
    ray.maxt = mi.Float(np.full(4096, 1 - 1e-4, np.float32))
    be = backends.make_backend(name, resolution=32)
    be.prepare(scene)
    ref = np.array(scene.ray_test(ray, mi.Bool(True)))
    got = np.array(be.occluded(scene, ray, mi.Bool(True)))
    assert 0.05 < ref.mean() < 0.95, "the test needs both blocked and free segments"
    r = classified_differences(scene, be, ray_batch("shadow", ray))
    assert r["differ"] == np.count_nonzero(ref != got)
    assert_all_explained(r, name)
    # The shape pointer: compute_surface_interaction must see the right mesh.
    pi = be.intersect(scene, camera_rays(scene, 256), mi.Bool(True))
    ids = np.array(dr.reinterpret_array(mi.UInt32, pi.shape))
    table = np.array(dr.reinterpret_array(mi.UInt32, scene.shapes_dr()))
    assert (ids == table[np.array(pi.shape_index)]).all()


def test_inactive_lanes_report_no_hit():
    """Masked-off lanes are invalid (t = inf) whatever their ray would hit."""
    scene = small_scene()
    be = backends.make_backend("bruteforce")
    be.prepare(scene)
    ray = camera_rays(scene, 64)
    active = mi.Bool(np.arange(64) % 2 == 0)
    pi = be.intersect(scene, ray, active)
    valid = np.array(pi.valid)
    assert valid[::2].all() and not valid[1::2].any()
    assert np.isinf(np.array(pi.t)[1::2]).all()
    assert not np.array(be.occluded(scene, ray, active))[1::2].any()


def test_scene_triangles_concatenates_world_space_meshes():
    """Vertices are world-space, faces offset into the concatenation, and the per-triangle
    table points back at (the part, i.e. the mesh, and its local triangle)."""
    scene = small_scene()
    tris = backends.scene_triangles(scene)
    shapes = scene.shapes()
    assert len(tris["faces"]) == sum(s.face_count() for s in shapes)
    for k in (0, len(tris["faces"]) // 2, len(tris["faces"]) - 1):
        s = tris["parts"][tris["prim_part"][k]].mesh
        local = tris["prim_local"][k]
        f = np.array(s.faces_buffer()).reshape(-1, 3)[local]
        v = np.array(s.vertex_positions_buffer()).reshape(-1, 3)[f]
        assert np.array_equal(tris["vertices"][tris["faces"][k]], v)


def test_non_mesh_shape_is_a_clear_error():
    """An analytic sphere cannot go into a triangle structure: the error names the shape."""
    scene = mi.load_dict({"type": "scene", "ball": {"type": "sphere"},
                          "sensor": scenes.camera(8, 8)})
    with pytest.raises(backends.BackendError, match="'ball'.*not a triangle mesh"):
        backends.make_backend("bruteforce").prepare(scene)


def test_centre_defaults_to_the_sensor_position():
    scene = small_scene()
    assert np.allclose(backends.sensor_position(scene), [0.0, 0.0, 0.9], atol=1e-6)
    be = backends.make_backend("bruteforce")
    be.prepare(scene)
    assert np.allclose(be.stats["center"], [0.0, 0.0, 0.9], atol=1e-6)
    be2 = backends.make_backend("bruteforce", center=[0.1, 0.2, 0.3])
    be2.prepare(scene)
    assert np.allclose(be2.stats["center"], [0.1, 0.2, 0.3])


def test_structure_is_rebuilt_around_a_camera_that_moved():
    """The default centre follows the sensor: moving the camera rebuilds the structure
    around the new position (a moving camera pays a build per frame, bench_dynamic.py)."""
    scene = small_scene()
    be = backends.make_backend("bruteforce")
    be.prepare(scene)
    sp = mi.traverse(scene.sensors()[0])
    sp["to_world"] = mi.ScalarTransform4f().look_at(origin=[0.1, 0.0, 0.8], target=[0, 0, -1],
                                                    up=[0, 1, 0])
    sp.update()
    be.prepare(scene)
    assert be.builds == 2
    assert np.allclose(be.stats["center"], [0.1, 0.0, 0.8], atol=1e-6)
    be.prepare(scene)
    assert be.builds == 2


def test_structure_is_reused_and_rebuilt_when_geometry_changes():
    """Built once per scene across frames; moving a mesh through mi.traverse rebuilds it,
    and the rebuilt structure sees the new geometry."""
    scene = small_scene()
    be = backends.make_backend("bruteforce")
    be.prepare(scene)
    be.prepare(scene)
    assert be.builds == 1
    ray = mi.Ray3f(mi.Point3f(0.0, 0.0, 0.9), mi.Vector3f(0.0, 0.0, -1.0))
    t_before = float(np.array(be.intersect(scene, ray, mi.Bool(True)).t)[0])
    params = mi.traverse(scene)
    key = "wall_back.to_world"
    params[key] = mi.ScalarTransform4f().translate([0, 0, -0.5])
    params.update()
    be.prepare(scene)
    assert be.builds == 2
    t_after = float(np.array(be.intersect(scene, ray, mi.Bool(True)).t)[0])
    ref = float(np.array(scene.ray_intersect_preliminary(ray, active=mi.Bool(True)).t)[0])
    assert t_before == pytest.approx(1.9, abs=1e-5)
    assert t_after == pytest.approx(ref, abs=1e-5) and t_after == pytest.approx(1.4, abs=1e-5)


def test_unknown_backend_name():
    with pytest.raises(ValueError, match="unknown backend"):
        backends.make_backend("kdtree")


def test_integrator_parameters_from_xml():
    """Parameters parse from XML as documented (``center`` is a point)."""
    integ = mi.load_string(
        '<integrator version="3.0.0" type="apit_whitted"><string name="backend" value="abuffer"/>'
        '<integer name="resolution" value="32"/><point name="center" value="0.1, 0.2, 0.3"/>'
        '<integer name="max_depth" value="5"/><string name="fresnel" value="exact"/>'
        '<integer name="split_depth" value="1"/></integrator>')
    assert integ.backend_name == "abuffer" and integ.resolution == 32
    assert np.allclose(integ.center, [0.1, 0.2, 0.3])
    assert integ.max_depth == 5 and integ.fresnel == "exact" and integ.split_depth == 1
    assert integ.backend.name == "abuffer" and np.allclose(integ.backend.center, [0.1, 0.2, 0.3])


def test_fast_backend_is_the_fast_method_and_renders_like_embree():
    """``apit_fast`` builds method ``fast`` and renders the default scene as Embree does."""
    from apit_mitsuba.comparison import image_metrics
    from apit_mitsuba import scenes
    from apit_mitsuba.intersection.backends import make_backend
    from apit_mitsuba.integrator.render import make_integrator
    from apit_mitsuba.integrator.render import render_progressive

    scene = scenes.load_scene("default", 48)
    b = make_backend("apit_fast", resolution=32)
    b.prepare(scene)
    assert b.stats["method"] == "fast" and b.stats["fast"]["skip"]
    ref = render_progressive(scene, make_integrator("mitsuba", max_depth=4), 2, 1, seed=2)
    got = render_progressive(scene, make_integrator("apit_fast", resolution=32, max_depth=4),
                             2, 1, seed=2)
    differing = image_metrics.compare_images(got.image, ref.image, perceptual=False)
    assert differing["differing_fraction"] <= 2 / 48 ** 2
