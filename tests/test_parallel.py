"""The parallel light buffer (:mod:`apit_drjit.parallel`, issue 15's directional-light
candidate) against independent references.

- The structure alone: shadow rays to a directional light, made as Mitsuba's
  ``spawn_ray_to`` makes them (origin nudged off the receiver, direction normalised towards
  a point ``2 R`` away along the light's direction, ``tmax`` just short of it), and rays in
  random directions, against the float32 brute force of the same watertight test over every
  triangle (what the buffer must reproduce ray by ray on every ray it answers), for light
  directions along an axis, oblique and within 1e-4 of an axis, on grids of 1, 9 and 64
  cells per side. The shadow rays must be answered by the buffer itself (not handed on).
- ``apit_fast`` in a Mitsuba scene with two directional lights: ``occluded(..., light=)``
  against Embree's ``ray_test``, every difference classified; and a render equal to
  Embree's.
- Bad input: errors that name the input and its limit.
"""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from apit_drjit.parallel import ParallelBudgetError, build_parallel
from apit_drjit.triangle import intersect_triangle, ray_setup
from apit_drjit.variant import types
from apit_mitsuba import scenes
from apit_mitsuba.comparison import agreement
from apit_mitsuba.intersection import backends
from apit_ref import brute, meshes

T = types()


@pytest.fixture(scope="module")
def soup():
    """A sphere, a random triangle soup (slivers and big ones) and a closed box."""
    rng = np.random.default_rng(11)
    v, f = meshes.icosphere(2)
    v = (0.6 * v + np.array([0.3, -0.2, 0.1])).astype(np.float32)
    c = rng.uniform(-1.6, 1.6, (40, 1, 3))
    tri = (c + rng.normal(0, 0.35, (40, 3, 3))).reshape(-1, 3)
    wv, wf = meshes.box_walls((-2, -2, -2), (2, 2, 2))
    V = np.concatenate([v, tri, wv]).astype(np.float32)
    F = np.concatenate([f, len(v) + np.arange(120).reshape(40, 3), wf + len(v) + 120])
    return V, F


def watertight_occluded(v, f, o, d, tmax):
    """The float32 watertight test (:func:`apit_drjit.triangle.intersect_triangle`) of each
    ray against every triangle in turn (one loop over the triangles, no structure): True
    where any triangle is hit with ``0 < t < tmax``."""
    o_ = T.Array3f(*[T.Float(o[:, k]) for k in range(3)])
    rs = ray_setup(o_, T.Array3f(*[T.Float(d[:, k]) for k in range(3)]))
    tri = v[f].reshape(-1, 3)
    px, py, pz = (T.Float(np.ascontiguousarray(tri[:, k])) for k in range(3))
    tm = T.Float(tmax)
    nt = len(f)

    def body(k, hit):
        p = [T.Array3f(dr.gather(T.Float, px, 3 * k + c), dr.gather(T.Float, py, 3 * k + c),
                       dr.gather(T.Float, pz, 3 * k + c)) for c in range(3)]
        h, *_ = intersect_triangle(rs, p[0], p[1], p[2], tm, T.Bool(True))
        return k + 1, hit | h

    _, hit = dr.while_loop((dr.zeros(T.UInt32, len(o)), dr.zeros(T.Bool, len(o))),
                           lambda k, h: k < nt, body)
    return np.asarray(hit)


def shadow_rays(v, f, toward, n, seed):
    """Receivers on the surfaces (hits of random rays from inside the box), each with the
    shadow ray Mitsuba's ``spawn_ray_to`` makes towards a directional light in ``toward``."""
    rng = np.random.default_rng(seed)
    o0 = rng.uniform(-1.8, 1.8, (n, 3)).astype(np.float32)
    d0 = rng.normal(size=(n, 3)).astype(np.float32)
    h = brute.intersect(v, f, o0, d0)
    ok = np.isfinite(h.t)
    p = (o0 + d0 * h.t[:, None]).astype(np.float32)[ok]
    w = np.asarray(toward, np.float64) / np.linalg.norm(toward)
    radius = float(np.linalg.norm(v, axis=1).max())
    target = (p + w * 2.0 * radius).astype(np.float32)
    o = (p + 1e-4 * (target - p)).astype(np.float32)
    d = (target - o).astype(np.float64)
    dist = np.linalg.norm(d, axis=1)
    return o, (d / dist[:, None]).astype(np.float32), (dist * (1 - 1e-4)).astype(np.float32)


DIRECTIONS = {"+y": (0.0, 1.0, 0.0), "-z": (0.0, 0.0, -1.0), "oblique": (0.3, 0.9, -0.2),
              "near +x": (1.0, 1e-4, -1e-4)}


@pytest.mark.parametrize("grid", [1, 9, 64])
@pytest.mark.parametrize("toward", sorted(DIRECTIONS))
def test_light_buffer_answers_as_the_watertight_brute_force(soup, toward, grid):
    """Guards the buffer's culling (the cells a triangle is listed in, the depth intervals,
    the scan's stop rule, the rays it takes): on every ray it answers, the answer of the
    watertight test over every triangle, ray by ray; and it answers the shadow rays itself."""
    v, f = soup
    w = DIRECTIONS[toward]
    acc = build_parallel(v, f, w, grid)
    o, d, tm = shadow_rays(v, f, w, 3000, seed=grid)
    taken, occ = (np.asarray(a) for a in acc.occluded(o, d, tm))
    ref = watertight_occluded(v, f, o, d, tm)
    assert 0.05 < ref.mean() < 0.95, "the case needs blocked and free shadow rays"
    assert taken.mean() > 0.999, f"the buffer answered only {taken.mean():.4f} of the shadow rays"
    bad = np.nonzero(taken & (occ != ref))[0]
    assert not len(bad), (f"{len(bad)} shadow rays differ from the brute force, e.g. o="
                          f"{o[bad[0]].tolist()} d={d[bad[0]].tolist()} tmax={tm[bad[0]]}")
    # Rays in random directions: the buffer may answer only those staying in one cell.
    rng = np.random.default_rng(5 + grid)
    o2 = rng.uniform(-1.9, 1.9, (2000, 3)).astype(np.float32)
    d2 = rng.normal(size=(2000, 3)).astype(np.float32)
    tm2 = rng.uniform(0.01, 3.0, 2000).astype(np.float32)
    taken2, occ2 = (np.asarray(a) for a in acc.occluded(o2, d2, tm2))
    ref2 = watertight_occluded(v, f, o2, d2, tm2)
    bad2 = np.nonzero(taken2 & (occ2 != ref2))[0]
    assert not len(bad2), f"{len(bad2)} random rays answered wrongly (taken {taken2.sum()})"
    if grid >= 9:
        assert taken2.mean() < 0.5, "rays crossing cells must be handed on"
    assert not (occ2 & ~taken2).any()


def watertight_closest(v, f, o, d, tmax):
    """The float32 watertight test of each ray against every triangle in turn: the nearest
    ``t`` in ``(0, tmax)`` (inf on a miss) and its triangle (the first of equal ``t``; -1)."""
    o_ = T.Array3f(*[T.Float(o[:, k]) for k in range(3)])
    rs = ray_setup(o_, T.Array3f(*[T.Float(d[:, k]) for k in range(3)]))
    tri = v[f].reshape(-1, 3)
    px, py, pz = (T.Float(np.ascontiguousarray(tri[:, k])) for k in range(3))
    nt = len(f)

    def body(k, best, prim):
        p = [T.Array3f(dr.gather(T.Float, px, 3 * k + c), dr.gather(T.Float, py, 3 * k + c),
                       dr.gather(T.Float, pz, 3 * k + c)) for c in range(3)]
        h, t, _, _ = intersect_triangle(rs, p[0], p[1], p[2], best, T.Bool(True))
        return k + 1, dr.select(h, t, best), dr.select(h, T.Int32(k), prim)

    _, best, prim = dr.while_loop(
        (dr.zeros(T.UInt32, len(o)), T.Float(tmax), dr.full(T.Int32, -1, len(o))),
        lambda k, b, p: k < nt, body)
    best, prim = np.asarray(best), np.asarray(prim)
    return np.where(prim >= 0, best, np.inf), prim


def camera_rays(v, toward, n, seed):
    """An orthographic camera's rays for a buffer built ``toward`` the camera: all along
    ``-toward`` (as float32 rounds it), from a plane beyond the scene, over and past the
    scene's projection, half of them with ``tmax`` infinite, a quarter starting inside the
    scene and a quarter with a short ``tmax``."""
    rng = np.random.default_rng(seed)
    from apit_drjit.parallel import basis
    U, V, W = basis(toward)
    radius = float(np.linalg.norm(v, axis=1).max())
    a, b = rng.uniform(-1.2 * radius, 1.2 * radius, (2, n))
    depth = np.where(rng.uniform(size=n) < 0.25, rng.uniform(-radius, radius, n), 2.0 * radius)
    o = (a[:, None] * U + b[:, None] * V + depth[:, None] * W).astype(np.float32)
    d = np.broadcast_to((-W).astype(np.float32), (n, 3)).copy()
    tm = np.full(n, np.inf, np.float32)
    short = rng.uniform(size=n)
    tm[short < 0.5] = 1e4
    tm[short < 0.25] = rng.uniform(0.1, 3.0 * radius, int((short < 0.25).sum()))
    return o, d, tm


@pytest.mark.parametrize("grid", [1, 9, 64])
@pytest.mark.parametrize("toward", sorted(DIRECTIONS))
def test_camera_buffer_closest_hits_are_the_watertight_brute_force(soup, toward, grid):
    """Guards the closest-hit scan (its lists' order, the lower depth that rises with each
    hit, the infinite ``tmax`` cut where the ray passes below every triangle): on every ray
    it answers, the nearest ``t`` of the watertight test over every triangle, bit for bit,
    and a triangle hit at that ``t`` (ties between triangles at the same ``t`` may differ);
    it answers the camera rays itself, and hands on rays that run towards ``toward`` or
    cross cells."""
    v, f = soup
    w = DIRECTIONS[toward]
    acc = build_parallel(v, f, w, grid)
    o, d, tm = camera_rays(v, w, 3000, seed=grid)
    taken, t, prim, _, _, _ = (np.asarray(a) if a is not None else None
                               for a in acc.intersect(o, d, tm))
    t_ref, prim_ref = watertight_closest(v, f, o, d, tm)
    assert 0.1 < np.isfinite(t_ref).mean() < 0.95, "the case needs hits and misses"
    assert taken.mean() > 0.999, f"the buffer answered only {taken.mean():.4f} of them"
    bad = np.nonzero(taken & ~((t == t_ref) | (np.isinf(t) & np.isinf(t_ref))))[0]
    assert not len(bad), (f"{len(bad)} rays' t differs from the brute force, e.g. o="
                          f"{o[bad[0]].tolist()} tmax={tm[bad[0]]}: {t[bad[0]]} vs {t_ref[bad[0]]}")
    other = np.nonzero(taken & (prim != prim_ref))[0]
    for k in other:   # a tie: the buffer's own triangle is hit at the same t
        tk, _ = watertight_closest(v, f[prim[k]][None], o[k:k + 1], d[k:k + 1], tm[k:k + 1])
        assert tk[0] == t[k], f"ray {k}: triangle {prim[k]} is not hit at t = {t[k]}"
    # Rays towards the camera, and rays in random directions: handed on, or answered right.
    rng = np.random.default_rng(7 + grid)
    o2 = rng.uniform(-1.9, 1.9, (2000, 3)).astype(np.float32)
    d2 = rng.normal(size=(2000, 3)).astype(np.float32)
    d2[:500] = np.asarray(w, np.float32) / np.float32(np.linalg.norm(w))
    tm2 = rng.uniform(0.01, 3.0, 2000).astype(np.float32)
    taken2, t2, *_ = (np.asarray(a) if a is not None else None
                      for a in acc.intersect(o2, d2, tm2))
    assert not taken2[:500].any(), "rays running towards the camera must be handed on"
    t2_ref, _ = watertight_closest(v, f, o2, d2, tm2)
    bad2 = np.nonzero(taken2 & ~((t2 == t2_ref) | (np.isinf(t2) & np.isinf(t2_ref))))[0]
    assert not len(bad2), f"{len(bad2)} random rays answered wrongly (taken {taken2.sum()})"
    if grid >= 9:
        assert taken2.mean() < 0.5, "rays crossing cells must be handed on"


@pytest.mark.parametrize("grid", [1, 4])
def test_camera_buffer_finds_a_nearer_triangle_listed_after_the_first_hit(grid):
    """A steep triangle (depth -1 to 1) is listed before a small flat one just in front of
    it (depth 0.01, below the steep one's top): the scan hits the steep one first and must
    go on to the flat one, whose top lies above the first hit's depth; the brute force's
    answer, for rays through both and through the steep one alone."""
    v = np.array([[-1, -1, -1], [1, -1, -1], [0, 1, 1],
                  [-0.1, -0.1, 0.01], [0.1, -0.1, 0.01], [0, 0.1, 0.01]], np.float32)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    acc = build_parallel(v, f, (0.0, 0.0, 1.0), grid)
    xy = np.array([[0.0, 0.0], [0.02, -0.03], [-0.03, -0.02], [0.3, 0.0], [0.0, 0.6]])
    o = np.c_[xy, np.full(len(xy), 5.0)].astype(np.float32)
    d = np.tile(np.array([0, 0, -1], np.float32), (len(o), 1))
    tm = np.full(len(o), np.inf, np.float32)
    taken, t, prim, *_ = (np.asarray(a) if a is not None else None
                          for a in acc.intersect(o, d, tm))
    t_ref, prim_ref = watertight_closest(v, f, o, d, tm)
    assert taken.all()
    assert list(prim_ref) == [1, 1, 1, 0, 0], "the case needs both kinds of ray"
    np.testing.assert_array_equal(t, t_ref)
    np.testing.assert_array_equal(prim, prim_ref)


def test_counted_scan_reads_at_least_what_it_tests(soup):
    v, f = soup
    acc = build_parallel(v, f, DIRECTIONS["oblique"], 32)
    o, d, tm = shadow_rays(v, f, DIRECTIONS["oblique"], 1000, seed=3)
    taken, occ, cnt = acc.occluded_counted(o, d, tm)
    t0, o0 = (np.asarray(a) for a in acc.occluded(o, d, tm))
    assert np.array_equal(np.asarray(taken), t0) and np.array_equal(np.asarray(occ), o0)
    read, tests = np.asarray(cnt["fragments"]), np.asarray(cnt["tests"])
    assert (tests <= read).all() and read[np.asarray(taken)].min() >= 0
    assert tests[np.asarray(taken) & np.asarray(occ)].min() >= 1


def test_bad_input_names_the_input_and_the_limit(soup):
    v, f = soup
    with pytest.raises(ValueError, match="toward"):
        build_parallel(v, f, (0, 0, 0), 8)
    with pytest.raises(ValueError, match="toward"):
        build_parallel(v, f, (np.nan, 1, 0), 8)
    with pytest.raises(ValueError, match=r"resolution=0.*\[1, 4096\]"):
        build_parallel(v, f, (0, 1, 0), 0)
    bad = v.copy()
    bad[f[3, 1]] = np.inf
    with pytest.raises(ValueError, match=r"vertices: 6 triangle\(s\) have a NaN or infinite vertex"):
        build_parallel(bad, f, (0, 1, 0), 8)
    with pytest.raises(ParallelBudgetError, match="entries.*max_bytes"):
        build_parallel(v, f, (0, 1, 0), 512, max_bytes=1 << 20)


def test_degenerate_triangles_are_left_out_and_counted(soup):
    v, f = soup
    f2 = np.concatenate([f, [[0, 0, 1]]])
    acc = build_parallel(v, f2, (0, 1, 0), 8)
    assert acc.stats["degenerate_triangles"] == 1


# --------------------------------------------------------------------------------------
# In a Mitsuba scene, through apit_fast
# --------------------------------------------------------------------------------------

def _sun_scene():
    """The default scene's box, opened (no ceiling, no left wall, no point light), with a
    glass ball, a hanging panel and two directional lights (one nearly grazing the floor)."""
    d = scenes.scene_dict("default", 16)
    for k in ("wall_ceiling", "wall_left", "light"):
        del d[k]
    d["glass_ball"] = scenes.glass_ball((-0.35, -0.64, -0.3), 0.36, subdivisions=1)
    d["panel"] = {"type": "rectangle", "bsdf": {"type": "diffuse"},
                  "to_world": mi.ScalarTransform4f().translate([0.1, 0.35, 0.0])
                  @ mi.ScalarTransform4f().rotate([1, 0, 0], 90) @ mi.ScalarTransform4f().scale(0.45)}
    d["sun"] = {"type": "directional", "direction": [0.2, -1.0, -0.3],
                "irradiance": {"type": "rgb", "value": 2.0}}
    d["low_sun"] = {"type": "directional", "direction": [1.0, -0.05, 0.4],
                    "irradiance": {"type": "rgb", "value": 1.0}}
    return mi.load_dict(d)


def test_directional_shadow_rays_through_apit_fast_match_embree():
    """Shadow rays from ``spawn_ray_to`` each directional light, through ``apit_fast``'s
    light buffers: Embree's answers, every difference classified, none unexplained; and
    the buffer itself answered them (not the observer's structure)."""
    scene = _sun_scene()
    be = backends.make_backend("apit_fast", resolution=16)
    be.prepare(scene)
    suns = [e for e in scene.emitters() if mi.has_flag(e.flags(), mi.EmitterFlags.DeltaDirection)]
    assert len(suns) == 2 and len(be.stats["directional_lights"]) == 2
    c = backends.sensor_position(scene)
    rng = np.random.default_rng(9)
    dd0 = rng.normal(size=(4096, 3)).astype(np.float32)
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*np.repeat(c[None], 4096, 0).T.astype(np.float32)),
                                      mi.Vector3f(*dd0.T)))
    for light in suns:
        ds, _ = light.sample_direction(si, mi.Point2f(0.5, 0.5), si.is_valid())
        ray = si.spawn_ray_to(ds.p)
        active = si.is_valid()
        ref = np.array(scene.ray_test(ray, active))
        got = np.array(be.occluded(scene, ray, active, light))
        act = np.array(active, bool)
        assert 0.02 < ref[act].mean() < 0.98, "the test needs both blocked and free rays"
        taken, _ = be._parallel_for(light).occluded(ray.o, ray.d, ray.maxt)
        assert np.asarray(taken)[act].mean() > 0.999
        o = np.array(ray.o, np.float32).reshape(3, -1).T
        d = np.array(ray.d, np.float32).reshape(3, -1).T
        t = np.array(ray.maxt, np.float32)
        batch = agreement.RayBatch("shadow", o[act], d[act], t[act].copy(),
                                   np.arange(int(act.sum())), light)
        r = agreement.hit_agreement(scene, [batch], be, backends.make_backend("mitsuba"))
        assert r["differ"] == np.count_nonzero((ref != got)[act])
        bad = {k: r["classes"][k] for k in ("t_only", "unexplained") if r["classes"][k]}
        assert not bad, f"unexplained differences {bad}"


def test_directional_light_render_equals_embree():
    """A frame lit by the two suns: ``apit_fast`` gives Embree's image (same seed, same
    rays)."""
    from apit_mitsuba.integrator.render import render_progressive
    scene = _sun_scene()
    imgs = {}
    for b in ("mitsuba", "apit_fast"):
        integ = mi.load_dict({"type": "apit_whitted", "backend": b, "resolution": 16,
                              "max_depth": 4})
        imgs[b] = render_progressive(scene, integ, 2, seed=3).image
    ref = imgs["mitsuba"]
    assert ref.mean() > 0.05
    differ = np.abs(imgs["apit_fast"] - ref).max(axis=2) > 1e-4 + 1e-3 * ref.max(axis=2)
    assert differ.mean() < 0.002, f"{int(differ.sum())} pixels differ"


def test_suggested_resolution_is_a_power_of_two_in_range():
    from apit_drjit.parallel import suggested_resolution
    got = [suggested_resolution(n) for n in (0, 12, 4968, 69188, 100000, 10**7)]
    assert got == [128, 128, 256, 1024, 1024, 1024]


def _ortho_scene(film=32, d=None):
    """:func:`_sun_scene` (open box, glass ball, panel, two directional lights) seen
    through an orthographic camera whose view extends past the scene on two sides."""
    d = scenes.scene_dict("default", film)
    for k in ("wall_ceiling", "wall_left"):
        del d[k]
    d["glass_ball"] = scenes.glass_ball((-0.35, -0.64, -0.3), 0.36, subdivisions=1)
    T = mi.ScalarTransform4f
    d["sensor"] = {"type": "orthographic", "film": d["sensor"]["film"],
                   "to_world": T().look_at(origin=[-0.6, 0.4, 1.5], target=[0.1, -0.4, -1.0],
                                           up=[0, 1, 0]) @ T().scale([1.3, 1.3, 1.0])}
    return mi.load_dict(d)


def _ortho_camera_rays(scene, n, rng):
    """``n`` rays of the scene's (orthographic) sensor through film points drawn from
    ``rng``, as the backend reads them: ``(o, d, tmax)`` (``d`` and ``tmax`` may be one
    value for all)."""
    ray, _ = scene.sensors()[0].sample_ray(
        mi.Float(0.0), mi.Float(0.5),
        mi.Point2f(*(mi.Float(rng.uniform(size=n)) for _ in range(2))), mi.Point2f(0.5, 0.5))
    o, d, tmax, _ = backends._rays(ray, mi.Bool(True))
    return o, d, tmax


def _check_like_embree(scene, be, ref, got, on, dn, tn):
    """``got`` (the backend's preliminary intersections of the rays ``on + t dn``, ``t <
    tn``, NumPy) against Embree's ``ref``: the rays need hits and misses, and every ray
    whose hit / miss or primitive differs is one ``agreement.hit_agreement`` classifies as
    explained."""
    valid = np.array(ref.valid)
    assert 0.2 < valid.mean() < 0.98, "the test needs hits and misses"
    same = (valid == np.array(got.valid)) & (~valid | (
        (np.array(ref.prim_index) == np.array(got.prim_index)) &
        (np.array(ref.shape_index) == np.array(got.shape_index))))
    batch = agreement.RayBatch("closest", on, dn, tn, np.arange(len(on)))
    r = agreement.hit_agreement(scene, [batch], be, backends.make_backend("mitsuba"))
    assert r["differ"] == np.count_nonzero(~same)
    bad = {c: r["classes"][c] for c in ("t_only", "unexplained") if r["classes"][c]}
    assert not bad, f"unexplained differences {bad}"


def test_orthographic_camera_rays_through_the_camera_buffer_match_embree():
    """An orthographic sensor: ``apit_fast`` builds a parallel buffer towards it and answers
    the camera rays (``coherent=True``) from it, the rays it does not take through the
    observer's structure: Embree's ``ray_intersect_preliminary`` answers, every difference
    classified, none unexplained; the buffer took nearly all of them (misses past the scene
    included); a perspective sensor gets no such buffer; the render equals Embree's."""
    scene = _ortho_scene(48)
    be = backends.make_backend("apit_fast", resolution=16)
    be.prepare(scene)
    assert "camera_buffer" in be.stats
    n = 48 * 48
    o, d, tmax = _ortho_camera_rays(scene, n, np.random.default_rng(4))
    taken = np.asarray(be._camera_par[1].intersect(o, d, tmax)[0])
    assert taken.mean() > 0.99, taken.mean()
    active = mi.Bool(True) | dr.zeros(mi.Bool, n)
    ref = scene.ray_intersect_preliminary(mi.Ray3f(o, d, tmax), coherent=True, active=active)
    got = be.intersect(scene, mi.Ray3f(o, d, tmax), active, coherent=True)
    on = np.array(o, np.float32).reshape(3, -1).T
    dn = np.broadcast_to(np.array(d, np.float32).reshape(3, -1).T, (n, 3)).copy()
    _check_like_embree(scene, be, ref, got, on, dn, np.full(n, np.inf, np.float32))
    persp = backends.make_backend("apit_fast", resolution=16)
    persp.prepare(_sun_scene())
    assert "camera_buffer" not in persp.stats
    integ = mi.load_dict({"type": "apit_whitted", "backend": "apit_fast", "resolution": 16})
    img = np.array(mi.render(scene, integrator=integ, spp=2, seed=5))
    ref_img = np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": "apit_whitted", "backend": "mitsuba"}), spp=2, seed=5))
    assert "camera_buffer" in integ.backend.stats
    assert (np.abs(img - ref_img).max(axis=2) > 1e-4).mean() <= 1e-3


def test_camera_rays_among_other_rays_take_the_camera_buffer(monkeypatch):
    """The bounce loop's first iteration asks for camera rays among others (``coherent`` a
    mask, as Mitsuba's ``path`` passes it): the camera lanes the buffer takes are answered
    from it and never walked, every other lane (rays from inside the box in random
    directions, camera rays the buffer leaves) is traced by the observer's structure; every
    answer is Embree's, every difference classified."""
    scene = _ortho_scene(32)
    be = backends.make_backend("apit_fast", resolution=16)
    be.prepare(scene)
    n = 32 * 32
    rng = np.random.default_rng(8)
    co, cd, ct = _ortho_camera_rays(scene, n, rng)
    co = np.array(co, np.float32).reshape(3, -1).T
    cd = np.broadcast_to(np.array(cd, np.float32).reshape(3, -1).T, (n, 3))
    ct = np.broadcast_to(np.array(ct, np.float32), (n,))
    oo = rng.uniform(-0.8, 0.8, (n, 3)).astype(np.float32)
    od = rng.normal(size=(n, 3)).astype(np.float32)
    order = rng.permutation(2 * n)
    on = np.concatenate([co, oo])[order]
    dn = np.concatenate([cd, od])[order]
    tn = np.concatenate([ct, np.full(n, np.inf, np.float32)])[order]
    camera = order < n
    walked = []
    real = be._accel.intersect

    def spy(o, d, tmax, **kw):
        walked.append(tmax)
        return real(o, d, tmax, **kw)
    monkeypatch.setattr(be._accel, "intersect", spy)
    ray = mi.Ray3f(mi.Point3f(*on.T), mi.Vector3f(*dn.T), mi.Float(tn))
    active = dr.full(mi.Bool, True, 2 * n)
    got = be.intersect(scene, ray, active, coherent=mi.Bool(camera))
    dr.eval(got)
    taken = np.asarray(be._camera_par[1].intersect(ray.o, ray.d, dr.select(
        mi.Bool(camera), ray.maxt, 0.0))[0]) & camera
    assert taken.sum() > 0.9 * n
    assert len(walked) == 1
    tm_walk = np.asarray(walked[0])
    assert np.all(tm_walk[taken] == 0), "camera rays the buffer took were walked"
    tm_all = np.asarray(backends._rays(ray, active)[2])
    assert np.all(tm_walk[~taken] == tm_all[~taken])
    ref = scene.ray_intersect_preliminary(ray, coherent=False, active=active)
    _check_like_embree(scene, be, ref, got, on, dn, tn)
