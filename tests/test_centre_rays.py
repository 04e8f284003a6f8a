"""Rays through a centre (issue 15): the ``fast`` walk's direct path, the light-centred
structures and the mirror-image structures, each against an independent reference.

- The direct path (:class:`apit_drjit.accel.FastOptions` ``direct``): rays from the centre
  (camera rays) and rays aimed at it (shadow rays of a light-centred structure, closest and
  any hit) against the float64 brute force, at two resolutions and direct-grid factors; the
  path must really run (no tree node visited on most of those rays) and answer as the walk
  does without it.
- ``apit_fast``'s structure around each point / spot light: shadow rays from
  ``spawn_ray_to`` the light, as the integrator traces them, answered through
  ``occluded(..., light=emitter)``, against Mitsuba's own ``scene.ray_test``: every
  differing ray a classified tie or graze, none unexplained.
- ``apit_fast``'s structure around the observer's image in a planar mirror: the mirror's
  reflections of camera rays, routed to it, against ``scene.ray_intersect_preliminary``;
  one per plane of a mirror mesh that Mitsuba merged from two walls, none for a curved one.
"""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

import apit_drjit
from apit_drjit.accel import FastOptions
from apit_drjit.node_lists import SUB_SLOTS
from apit_mitsuba import scenes
from apit_mitsuba.comparison import agreement
from apit_mitsuba.intersection import backends
from apit_ref import brute, meshes

from _accel_harness import check_intersect

CENTRE = np.array([0.31, 0.17, -0.23], np.float32)


@pytest.fixture(scope="module")
def box_scene():
    v, f = meshes.icosphere(3)
    v = (0.5 * v + np.array([-0.4, 0.2, 0.3])).astype(np.float32)
    wv, wf = meshes.box_walls((-2, -2, -2), (2, 2, 2))
    V = np.concatenate([v, wv]).astype(np.float32)
    F = np.concatenate([f, wf + len(v)])
    return V, F, meshes.open_scene_info(V, F, CENTRE, name="sphere_in_box")


def _rays_from_centre(n, seed):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    return np.repeat(CENTRE[None], n, 0), d


def _rays_to_centre(V, F, n, seed):
    """From the surfaces seen from the centre (a receiver), aimed at the centre, ending just
    short of it: the shadow rays of a light at the centre."""
    o, d = _rays_from_centre(n, seed)
    t = brute.intersect(V, F, o, d).t
    p = (o + d * t[:, None]).astype(np.float32)
    to = (CENTRE - p).astype(np.float32)
    so = (p + 1e-4 * to).astype(np.float32)
    return so, (CENTRE - so).astype(np.float32), np.full(n, 1 - 1e-4, np.float32)


@pytest.mark.parametrize("resolution,factor", [(8, 1), (8, 4), (32, 4)])
def test_direct_path_closest_hits_equal_the_brute_force(box_scene, resolution, factor):
    """Camera rays (from the centre) and rays aimed at the centre, closest hit: the direct
    path's hits are the float64 brute force's, and it is the path that ran (no tree node
    visited on most rays)."""
    V, F, info = box_scene
    acc = apit_drjit.build(V, F, CENTRE, resolution, "fast", fast=FastOptions(direct_factor=factor))
    assert acc.pixel_lists.resolution == min(resolution * factor, 1024)
    o, d = _rays_from_centre(3000, 1)
    ref = brute.intersect(V, F, o, d)
    check_intersect(f"camera N={resolution} x{factor}", acc, box_scene, o, d, None, ref)
    nodes = np.asarray(acc.intersect(o, d, counters=True).counters["nodes"])
    assert (nodes == 0).mean() > 0.9, "the direct path did not run on camera rays"
    so, sd, tm = _rays_to_centre(V, F, 3000, 2)
    ref = brute.intersect(V, F, so, sd, tm)
    check_intersect(f"to centre N={resolution} x{factor}", acc, box_scene, so, sd, tm, ref)


@pytest.mark.parametrize("resolution", [8, 32])
def test_direct_path_alone_is_final_or_an_upper_bound(box_scene, resolution):
    """``FastAccel.intersect_direct`` (the direct path without the walk, for a mirror
    image's rays): on rays from the centre, from off it and from random points, every ray
    it calls final has the float64 brute force's hit; every other ray's hit so far, if
    any, is a real hit no nearer than the brute force's; rays from the centre are nearly
    all final, and random rays leave some unfinished."""
    V, F, info = box_scene
    acc = apit_drjit.build(V, F, CENTRE, resolution, "fast")
    rng = np.random.default_rng(9)
    n = 2000
    o = np.concatenate([np.repeat(CENTRE[None], n, 0),
                        CENTRE + rng.normal(scale=0.02, size=(n, 3)),
                        rng.uniform(-1.9, 1.9, size=(n, 3))]).astype(np.float32)
    d = rng.normal(size=(3 * n, 3)).astype(np.float32)
    ref = brute.intersect(V, F, o, d)
    h, left = acc.intersect_direct(o, d)
    left = np.asarray(left)
    t, prim = np.asarray(h.t), np.asarray(h.prim)
    assert left[:n].mean() < 0.05 and left[2 * n:].mean() > 0.2
    fin = ~left
    hit_ref = np.isfinite(ref.t)
    np.testing.assert_array_equal(prim[fin] >= 0, hit_ref[fin])
    both = fin & hit_ref
    np.testing.assert_allclose(t[both], ref.t[both], rtol=1e-5, atol=1e-6)
    some = left & (prim >= 0)
    assert np.all(hit_ref[some]) and np.all(t[some] >= ref.t[some] * (1 - 1e-5) - 1e-6)


@pytest.mark.parametrize("resolution", [8, 32])
def test_direct_path_any_hit_equals_the_brute_force_and_the_tree(box_scene, resolution):
    """Rays aimed at the centre from random points of the box (some blocked by the sphere,
    some free), any hit: the same answers as the brute force and as the walk without the
    direct path."""
    V, F, info = box_scene
    rng = np.random.default_rng(5)
    o = rng.uniform(-1.9, 1.9, size=(4000, 3)).astype(np.float32)
    d = (CENTRE - o).astype(np.float32)
    tm = np.full(len(o), 1 - 1e-4, np.float32)
    ref = brute.occluded(V, F, o, d, tm)
    assert 0.05 < ref.mean() < 0.95
    on = apit_drjit.build(V, F, CENTRE, resolution, "fast")
    off = apit_drjit.build(V, F, CENTRE, resolution, "fast", fast=FastOptions(direct=False))
    got_on = np.asarray(on.occluded(o, d, tm))
    got_off = np.asarray(off.occluded(o, d, tm))
    np.testing.assert_array_equal(got_on, ref)
    np.testing.assert_array_equal(got_on, got_off)
    _, cnt = on.occluded_counted(o, d, tm)
    assert (np.asarray(cnt["nodes"]) == 0).mean() > 0.9, "the direct path did not run"


def _lit_scene():
    """The default scene's box, a coarse glass ball, a point light and a spot light."""
    d = scenes.scene_dict("default", 16)
    d["glass_ball"] = scenes.glass_ball((-0.35, -0.64, -0.3), 0.36, subdivisions=1)
    d["spot"] = {"type": "spot", "cutoff_angle": 50.0, "intensity": {"type": "rgb", "value": 3.0},
                 "to_world": mi.ScalarTransform4f().look_at(origin=[0.6, 0.8, 0.5],
                                                            target=[0, -1, 0], up=[0, 0, 1])}
    # A panel hanging under the lights, so that many shadow rays are blocked.
    d["panel"] = {"type": "rectangle", "bsdf": {"type": "diffuse"},
                  "to_world": mi.ScalarTransform4f().translate([0.1, 0.35, 0.0])
                  @ mi.ScalarTransform4f().rotate([1, 0, 0], 90) @ mi.ScalarTransform4f().scale(0.45)}
    return mi.load_dict(d)


def _surface_points(scene, n, seed):
    rng = np.random.default_rng(seed)
    c = backends.sensor_position(scene)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(*np.repeat(c[None], n, 0).T.astype(np.float32)),
                   mi.Vector3f(*d.T))
    return scene.ray_intersect(ray)


def test_shadow_rays_to_each_delta_light_match_embree():
    """Shadow rays as the integrator makes them (``spawn_ray_to`` each delta light from
    surface points), answered from that light's own structure: Embree's answers, every
    difference classified, none unexplained; one structure per point / spot light."""
    scene = _lit_scene()
    be = backends.make_backend("apit_fast", resolution=16)
    be.prepare(scene)
    lights = [e for e in scene.emitters()
              if mi.has_flag(e.flags(), mi.EmitterFlags.DeltaPosition)]
    assert len(lights) == 2 and len(be.stats["lights"]) == 2
    _check_shadow_rays(scene, be, lights, mixed=True)


def _mirror_scene():
    d = scenes.scene_dict("default", 16)
    return mi.load_dict(d)


def test_mirror_image_structure_answers_reflections_like_embree():
    """The default scene's mirror: a structure around the observer's image in it; the
    reflections of camera rays that hit the mirror are routed to it and answered as Embree
    answers them (every difference classified)."""
    scene = _mirror_scene()
    be = backends.make_backend("apit_fast", resolution=16)
    be.prepare(scene)
    assert len(be.stats.get("mirror_images", [])) >= 1
    _check_reflections(scene, be, 16384, 11)


def _merged_mirrors_scene():
    """Two facing mirror walls sharing one BSDF (which Mitsuba's loader merges into one
    mesh), a diffuse floor and back wall, the camera between the mirrors."""
    T = mi.ScalarTransform4f
    wall = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.6, 0.6, 0.6]}}
    return mi.load_dict({
        "type": "scene",
        "mirror": {"type": "conductor", "id": "mirror"},
        "left": {"type": "rectangle", "bsdf": {"type": "ref", "id": "mirror"},
                 "to_world": T().translate([-1, 0, -1]).rotate([0, 1, 0], 90)},
        "right": {"type": "rectangle", "bsdf": {"type": "ref", "id": "mirror"},
                  "to_world": T().translate([1, 0, -1]).rotate([0, 1, 0], -90)},
        "floor": {"type": "rectangle", "bsdf": wall,
                  "to_world": T().translate([0, -1, -1]).rotate([1, 0, 0], -90).scale(2)},
        "back": {"type": "rectangle", "bsdf": wall,
                 "to_world": T().translate([0, 0, -2]).scale(2)},
        "sensor": {"type": "perspective", "fov": 60,
                   "to_world": T().look_at(origin=[0.3, 0.1, 0.5], target=[0.3, 0.1, -1],
                                           up=[0, 1, 0])},
    })


def test_each_plane_of_a_merged_mirror_mesh_gets_its_image_structure():
    """Mirrors that share a BSDF reach the backend as one mesh (Mitsuba's loader merges
    them): each of its planes still gets the structure around the observer's image in it
    (checked against the images computed here from the walls' placement), the reflections
    off each wall are routed to that wall's image and answered as Embree answers them."""
    scene = _merged_mirrors_scene()
    mirror_meshes = [s for s in scene.shapes()
                     if mi.has_flag(s.bsdf().flags(), mi.BSDFFlags.DeltaReflection)]
    assert len(mirror_meshes) == 1 and mirror_meshes[0].face_count() == 4, \
        "the test needs Mitsuba to merge the two mirror walls into one mesh"
    be = backends.make_backend("apit_fast", resolution=16)
    be.prepare(scene)
    c = np.asarray(backends.sensor_position(scene), np.float64)
    want = sorted([(-2.0 - c[0], c[1], c[2]), (2.0 - c[0], c[1], c[2])])
    got = sorted(tuple(m["position"]) for m in be.stats["mirror_images"])
    assert np.allclose(got, want, atol=1e-5), (got, want)
    _check_reflections(scene, be, 16384, 5, per_image=True)


def _check_reflections(scene, be, n_rays, seed, per_image=False, routed_share=0.9):
    """Camera rays' reflections off the scene's mirrors: routed to the mirror images'
    structures (each image's own reflections to it with ``per_image``) and answered as
    Embree's ``ray_intersect_preliminary`` answers them, every difference classified."""
    si = _surface_points(scene, n_rays, seed)
    bsdf = si.bsdf()
    mirror = si.is_valid() & mi.has_flag(bsdf.flags(), mi.BSDFFlags.DeltaReflection) & \
        ~mi.has_flag(bsdf.flags(), mi.BSDFFlags.DeltaTransmission)
    wo = mi.reflect(si.wi)
    ray = si.spawn_ray(si.to_world(wo))
    n = int(np.count_nonzero(np.array(mirror)))
    assert n > 200, "the test needs reflections"
    routed = be._routed(ray.o, ray.d, dr.select(mirror, ray.maxt, 0.0), lambda a, tm: tm)
    to_image = np.zeros(dr.width(ray.o), bool)
    for mine, _ in routed[:-1]:
        to_image |= np.array(mine)
    assert int(np.count_nonzero(to_image & np.array(mirror))) >= routed_share * n
    if per_image:
        p = np.array(si.p, np.float64).reshape(3, -1).T
        c = np.asarray(backends.sensor_position(scene), np.float64)
        for (mine, _), (image, *_rest) in zip(routed[:-1], be._mirrors):
            # The reflections off the wall on the image's side of the observer.
            wall = np.array(mirror) & (np.sign(p[:, 0] - c[0]) == np.sign(image[0] - c[0]))
            assert wall.sum() > 100
            assert np.count_nonzero(np.array(mine) & wall) > 0.9 * wall.sum()
    ref = scene.ray_intersect_preliminary(ray, active=mirror)
    got = be.intersect(scene, ray, mirror)
    act = np.array(mirror, bool)
    valid = np.array(ref.valid)
    # (a miss's primitive and shape are whatever the backend left there)
    same = (valid == np.array(got.valid)) & (~valid | (
        (np.array(ref.prim_index) == np.array(got.prim_index)) &
        (np.array(ref.shape_index) == np.array(got.shape_index))))
    o = np.array(ray.o, np.float32).reshape(3, -1).T
    dd = np.array(ray.d, np.float32).reshape(3, -1).T
    batch = agreement.RayBatch("closest", o[act], dd[act],
                               np.full(int(act.sum()), np.inf, np.float32),
                               np.arange(int(act.sum())))
    r = agreement.hit_agreement(scene, [batch], be, backends.make_backend("mitsuba"))
    assert r["differ"] == np.count_nonzero(~same[act])
    bad = {c: r["classes"][c] for c in ("t_only", "unexplained") if r["classes"][c]}
    assert not bad, f"unexplained differences {bad}"


def test_mirror_planes_of_a_curved_mirror_are_none():
    """A tessellated mirror sphere has no plane worth a structure (each facet holds far less
    than :data:`backends.MIRROR_MIN_SHARE` of its area), and its search is bounded."""
    from apit_mitsuba.intersection.tessellate import tessellate_scene
    scene = tessellate_scene(mi.load_dict({
        "type": "scene", "ball": {"type": "sphere", "bsdf": {"type": "conductor"}},
        "sensor": {"type": "perspective",
                   "to_world": mi.ScalarTransform4f().translate([0, 0, 4])}}), 1e-3)
    be = backends.make_backend("apit_fast", resolution=8)
    be.prepare(scene)
    tris = backends.scene_triangles(scene, None)
    assert len(tris["faces"]) > 100
    assert all(backends.mirror_planes(p, tris, k) == [] for k, p in enumerate(tris["parts"]))
    assert "mirror_images" not in be.stats


def _check_shadow_rays(scene, be, lights, n_rays=4096, seed=7, mixed=False):
    """Shadow rays as the integrator makes them (``spawn_ray_to`` each light from surface
    points), through ``be.occluded(..., light)``: Embree's ``ray_test`` answers, every
    difference classified, none unexplained (``mixed``: each light's rays must be both
    blocked and free)."""
    si = _surface_points(scene, n_rays, seed)
    for light in lights:
        ds, _ = light.sample_direction(si, mi.Point2f(0.5, 0.5), si.is_valid())
        ray = si.spawn_ray_to(ds.p)
        active = si.is_valid()
        ref = np.array(scene.ray_test(ray, active))
        got = np.array(be.occluded(scene, ray, active, light))
        if mixed:
            assert 0.02 < ref.mean() < 0.98, "the test needs both blocked and free rays"
        o = np.array(ray.o, np.float32).reshape(3, -1).T
        dd = np.array(ray.d, np.float32).reshape(3, -1).T
        t = np.array(ray.maxt, np.float32)
        act = np.array(active, bool)
        batch = agreement.RayBatch("shadow", o[act], dd[act], t[act].copy(),
                                   np.arange(int(act.sum())), light)
        r = agreement.hit_agreement(scene, [batch], be, backends.make_backend("mitsuba"))
        assert r["differ"] == np.count_nonzero((ref != got)[act])
        bad = {c: r["classes"][c] for c in ("t_only", "unexplained") if r["classes"][c]}
        assert not bad, f"{light.class_name()}: unexplained differences {bad}"


def _many_lights_scene(n_lights):
    """The built-in diffuse room lit by ``n_lights`` point lights instead of one."""
    d = scenes.scene_dict("diffuse", 16)
    d.pop("light")
    rng = np.random.default_rng(3)
    for k in range(n_lights):
        d[f"light_{k}"] = {"type": "point", "position": [float(x) for x in rng.uniform(-0.7, 0.7, 3)],
                           "intensity": {"type": "rgb", "value": [0.3, 0.3, 0.3]}}
    return mi.load_dict(d)


def test_lights_beyond_the_cap_get_no_structure_and_the_same_answers():
    """More point lights than :data:`backends.MAX_LIGHT_STRUCTURES`: that many get a
    structure (the first by position), the others are listed as left out, and the shadow
    rays to every light (those through the observer's structure too) answer as Embree's."""
    cap = backends.MAX_LIGHT_STRUCTURES
    scene = _many_lights_scene(cap + 2)
    be = backends.make_backend("apit_fast", resolution=16)
    be.prepare(scene)
    lights = [e for e in scene.emitters() if e.class_name() == "PointLight"]
    assert len(lights) == cap + 2
    built = sorted(tuple(x["position"]) for x in be.stats["lights"])
    every = sorted(tuple(float(x) for x in backends.light_position(e)) for e in lights)
    assert len(built) == cap and np.allclose(built, every[:cap])
    skipped = be.stats["skipped_structures"]
    assert [s["kind"] for s in skipped] == ["light", "light"]
    assert all("MAX_LIGHT_STRUCTURES" in s["reason"] for s in skipped)
    assert sum(be._for_light(e) is be._accel for e in lights) == 2
    _check_shadow_rays(scene, be, lights, n_rays=2048)


def test_extra_structures_that_would_pass_the_memory_budget_are_left_out():
    """With ``max_bytes`` a little above what the observer's structure needs, the light and
    mirror-image structures that would pass it are left out, each with the budget named;
    all that is built stays within it; shadow rays and mirror reflections answer as
    Embree's."""
    scene = _lit_scene()
    full = backends.make_backend("apit_fast", resolution=16)
    full.prepare(scene)
    extras = len(full.stats["lights"]) + len(full.stats["mirror_images"])
    assert extras >= 3
    for factor in (1.2, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0):
        be = backends.make_backend("apit_fast", resolution=16)
        be.max_bytes = int(full.stats["bytes"] * factor)
        try:
            be.prepare(scene)
            break
        except apit_drjit.accel.BudgetError:
            continue      # the observer's own build needs more than that (its peak)
    st = be.stats
    skipped = st.get("skipped_structures", [])
    assert skipped and all("max_bytes" in s["reason"] for s in skipped)
    built = st.get("lights", []) + st.get("mirror_images", [])
    assert len(built) + len(skipped) == extras
    assert st["bytes"] + sum(x["bytes"] for x in built) <= be.max_bytes
    lights = [e for e in scene.emitters()
              if mi.has_flag(e.flags(), mi.EmitterFlags.DeltaPosition)]
    _check_shadow_rays(scene, be, lights, n_rays=2048)
    _check_reflections(scene, be, 16384, 11, routed_share=0.0)


@pytest.fixture(scope="module")
def stack_scene():
    """A stack of 80 small tilted squares one behind the other along +z from the centre
    (long direct-grid lists: every square lies in the same few fine pixels), inside a box."""
    rng = np.random.default_rng(21)
    verts, faces = [], []
    for k in range(80):
        z = 0.3 + 0.02 * k
        tilt = rng.uniform(-0.3, 0.3, 2)
        q = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * 0.06
        p = np.c_[q, z + q @ tilt]
        b = len(verts)
        faces += [[b, b + 1, b + 2], [b, b + 2, b + 3]]
        verts += list(p)
    wv, wf = meshes.box_walls((-2, -2, -2), (2, 2, 3))
    V = np.concatenate([np.array(verts, np.float32) + CENTRE, wv]).astype(np.float32)
    F = np.concatenate([np.array(faces), wf + len(verts)])
    return V, F, meshes.open_scene_info(V, F, CENTRE, name="stack_in_box")


def test_long_direct_lists_skip_what_lies_before_the_ray_and_answer_as_the_brute_force(
        stack_scene, monkeypatch):
    """Rays that start inside the stack (between two squares) and run outward or back
    through it, closest and any hit, and camera rays: the float64 brute force's answers;
    the skip over a long list's leading entries (:func:`apit_drjit.walk_fast.skip_ahead`)
    really ran (fewer fragments examined than with it off), with the same hits and tests."""
    import apit_drjit.walk_fast as wf
    V, F, info = stack_scene
    acc = apit_drjit.build(V, F, CENTRE, 8, "fast")
    rng = np.random.default_rng(3)
    n = 3000
    z = rng.uniform(0.31, 1.9, n)
    o = (CENTRE + np.c_[rng.uniform(-0.04, 0.04, (n, 2)), z]).astype(np.float32)
    d = rng.normal(size=(n, 3)) * [0.05, 0.05, 1.0]
    d[n // 2:, 2] *= -1
    d = d.astype(np.float32)
    ref = brute.intersect(V, F, o, d)
    got = check_intersect("inside the stack", acc, stack_scene, o, d, None, ref)
    tm = np.where(np.isfinite(ref.t), ref.t * rng.uniform(0.3, 1.7, n), 5.0).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(acc.occluded(o, d, tm)),
                                  brute.occluded(V, F, o, d, tm))
    co, cd = _rays_from_centre(n, 4)
    cd[:, 2] = np.abs(cd[:, 2]) * 20
    check_intersect("camera rays into the stack", acc, stack_scene, co, cd, None,
                    brute.intersect(V, F, co, cd))
    on = acc.intersect(o, d, counters=True)
    monkeypatch.setattr(wf, "SKIP_MIN", 1 << 30)   # (read when the query is traced)
    off = acc.intersect(o, d, counters=True)
    np.testing.assert_array_equal(np.asarray(on.t), np.asarray(off.t))
    np.testing.assert_array_equal(np.asarray(on.counters["tests"]),
                                  np.asarray(off.counters["tests"]))
    f_on, f_off = (np.asarray(h.counters["fragments"]).mean() for h in (on, off))
    assert f_on < 0.7 * f_off, f"the skip did not run: {f_on:.1f} vs {f_off:.1f} fragments"
    assert np.isfinite(np.asarray(got.t)).mean() > 0.5


def _soup_in_box(n: int = 3000, seed: int = 4):
    """Small random triangles (about 1/20 of a fine pixel across, at depths 1-3) in a narrow
    cone along +z from the centre, inside a box: crowded fine pixels with partial coverage,
    so the direct grid gets sub-cell lists."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(-0.15, 0.15, (n, 2))
    z = rng.uniform(1.0, 3.0, n)
    base = np.c_[c * z[:, None], z]
    tri = base[:, None, :] + rng.normal(scale=0.01, size=(n, 3, 3))
    # and a few steep ones across the cone, from depth 0.9 to 3.2: early in a list A with
    # a far wmax, so that a list's reach is not the reach of its last few entries
    steep = np.array([[[-0.5, -0.5 + k / 8, 0.9], [0.6, -0.4 + k / 8, 0.95],
                       [0.05, 0.1 + k / 8, 3.2]] for k in range(8)])
    tri = np.concatenate([steep, tri])
    wv, wf = meshes.box_walls((-4, -4, -4), (4, 4, 5))
    m = len(tri)
    V = np.concatenate([tri.reshape(-1, 3).astype(np.float32) + CENTRE, wv]).astype(np.float32)
    F = np.concatenate([np.arange(3 * m).reshape(-1, 3), wf + 3 * m])
    return V, F


@pytest.mark.parametrize("which", ["stack", "soup"])
def test_each_list_entrys_reach_is_its_lists_running_extreme(stack_scene, which):
    """The direct grid's reach (:func:`apit_drjit.node_lists.running_reach`, what the skip
    ahead searches) against NumPy's running maximum / minimum of each list read back from
    the structure: at every entry of every pixel's list A the largest ``wmax`` of the list
    up to it, of list B the smallest ``wmin``, and the same for every sub-cell list (the
    soup has them)."""
    V, F = stack_scene[:2] if which == "stack" else _soup_in_box()
    acc = apit_drjit.build(V, F, CENTRE, 8, "fast")
    pl = acc.pixel_lists
    reach = np.asarray(pl.reach)
    wmin, wmax = np.asarray(acc.frags.wmin), np.asarray(acc.frags.wmax)
    a, b = (int(np.asarray(x)[0]) for x in (pl.a, pl.b))
    pixels = [(o, c) for o, c in zip(np.asarray(pl.offset), np.asarray(pl.count)) if c]
    lists = [(a + o, c) for o, c in pixels]
    lists_b = [(b + o, c) for o, c in pixels]
    if which == "soup":
        assert pl.sub_table is not None, "the soup should have crowded pixels"
        # (SUB_SLOTS pairs per crowded pixel: one per sub-cell, then the pixel's own)
        rows = np.asarray(pl.sub_table).reshape(-1, SUB_SLOTS, 2)[:, :SUB_SLOTS - 1]
        rows = rows.reshape(-1, 2)
        sa, sb = (int(np.asarray(x)[0]) for x in (pl.sub_a, pl.sub_b))
        subs = [(o, c) for o, c in rows if c]
        assert len(subs) > 10
        lists += [(sa + o, c) for o, c in subs]
        lists_b += [(sb + o, c) for o, c in subs]
    assert max(c for _, c in lists) > 8
    for (s_a, c), (s_b, _) in zip(lists, lists_b):
        np.testing.assert_array_equal(reach[s_a:s_a + c], np.maximum.accumulate(wmax[s_a:s_a + c]))
        np.testing.assert_array_equal(reach[s_b:s_b + c], np.minimum.accumulate(wmin[s_b:s_b + c]))


def test_rays_an_images_direct_path_leaves_join_the_observers_walk(monkeypatch):
    """Closest hits routed to a mirror image are answered by its direct path alone; the
    rays it leaves unfinished are walked by the observer's structure below their hit so
    far (``StructureBackend._imaged``). Here each image's direct path is made to leave a
    random half of its rays unfinished, and half of those forget their hit so far: the
    observer's walk finishes them, and every answer is still Embree's (every difference
    classified), with the observer's walk given each such ray and its bound."""
    scene = _mirror_scene()
    be = backends.make_backend("apit_fast", resolution=16)
    be.prepare(scene)
    assert be._mirrors and be._images_share_walk({})
    rng = np.random.default_rng(5)
    made = []
    for _, accel, _, _ in be._mirrors:
        real = accel.intersect_direct

        def leaving(o, d, tmax, real=real):
            h, left = real(o, d, tmax)
            r = type(h.t)(rng.uniform(size=dr.width(left)).astype(np.float32))
            forget = r < 0.25
            h.t = dr.select(forget, type(h.t)(np.inf), h.t)
            h.prim = dr.select(forget, type(h.prim)(-1), h.prim)
            made.append((r, tmax))
            return h, left | (r < 0.5)
        monkeypatch.setattr(accel, "intersect_direct", leaving)
    walked = []
    real_obs = be._accel.intersect

    def observer(o, d, tmax, **kw):
        # (paired with the image's direct path of the same query, called just before)
        walked.append((made[-1] if made else None, tmax))
        return real_obs(o, d, tmax, **kw)
    monkeypatch.setattr(be._accel, "intersect", observer)
    _check_reflections(scene, be, 16384, 12)
    paired = [(m, tm) for m, tm in walked if m is not None]
    assert paired
    (r, tm_img), tm_obs = (tuple(np.asarray(x) for x in paired[-1][0]),
                           np.asarray(paired[-1][1]))
    handed = (tm_img > 0) & (r < 0.25)
    assert handed.sum() > 50, "the test needs rays the image's direct path leaves"
    assert np.all(tm_obs[handed] == tm_img[handed]), \
        "a ray that forgot its hit must be walked over its whole range"
