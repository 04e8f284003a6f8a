"""Lane refill of the ``fast`` walk where it runs, against the float64 brute force.

``Accel.intersect / occluded(..., refill=True)`` trace through :func:`apit_drjit.walk_fast._refill`
only from :data:`apit_drjit.walk_fast.REFILL_MIN_RAYS` rays on (below, one ray per lane), so
every test here traces more rays than that: closest hit and any hit, on several scenes, each
answer judged by the brute force (``apit_ref.brute``, the suite's criteria of
``_accel_harness``) and equal bit for bit to the one-ray-per-lane walk's (the same state
machine from the same initial state). The ``lanes < rays`` form (what ``refill_lanes`` gives on
CUDA: fewer lanes than rays, each lane tracing many) is called directly through
:func:`apit_drjit.walk_fast.query_fast`, with lane counts that leave a ragged last round.
"""
from __future__ import annotations

import numpy as np
import pytest

import apit_drjit
from apit_drjit import walk_fast
from apit_drjit.variant import types
from apit_ref import brute, hit_compare, meshes, raysets

from _accel_harness import check_intersect, shadow_tmax

T = types()
RAYS = 4000
assert RAYS > 2 * walk_fast.REFILL_MIN_RAYS


def _scene(name):
    """(vertices, faces, info): a sphere around the centre, a soup of triangles in a closed
    box (degenerate ones among them), and a sphere seen from outside (most rays escape)."""
    if name == "sphere_inside":
        v, f = meshes.icosphere(3)
        return v, f, meshes.open_scene_info(v, f, (0.2, -0.1, 0.3), name=name)
    if name == "soup_in_box":
        v, f = meshes.combine([meshes.triangle_soup(300, seed=5),
                               meshes.box_walls((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))])
        info = {"name": name, "box_lo": np.full(3, -1.5), "box_hi": np.full(3, 1.5),
                "closed": True, "center": np.float32([0.05, -0.02, 0.03]),
                "mesh_faces": (0, len(f) - 12), "wall_faces": (len(f) - 12, len(f)),
                "light": np.float32([1.0, 1.2, 0.9]), "diagonal": float(np.sqrt(27.0))}
        return v, f, info
    v, f = meshes.icosphere(2)
    return v, f, meshes.open_scene_info(v, f, (2.5, 0.3, -0.4), name=name)


SCENES = ["sphere_inside", "soup_in_box", "sphere_outside"]
_BUILT = {}


def _built(name):
    if name not in _BUILT:
        v, f, info = _scene(name)
        _BUILT.clear()
        _BUILT[name] = ((v, f, info),
                        apit_drjit.build(v, f, info["center"], resolution=32, method="fast"))
    return _BUILT[name]


def _rays(scene):
    """RAYS rays: half from random points inside, half from the centre's neighbourhood."""
    o1, d1, _ = raysets.random_inside(scene, RAYS // 2, 17, 32)
    o2, d2, _ = raysets.near_center(scene, RAYS - RAYS // 2, 18, 32)
    return np.vstack([o1, o2]), np.vstack([d1, d2])


def _same(a, b, what):
    for k in ("t", "prim", "u", "v"):
        np.testing.assert_array_equal(np.asarray(getattr(a, k)), np.asarray(getattr(b, k)),
                                      err_msg=f"{what}: {k} differs from the plain walk's")


@pytest.mark.parametrize("name", SCENES)
def test_refill_closest_hit_matches_brute_force(name):
    """Closest hits with refill on 4,000 rays: the brute force's by the suite's criteria, and
    the plain walk's bit for bit (t, prim, u, v)."""
    scene, accel = _built(name)
    v, f, _ = scene
    o, d = _rays(scene)
    ref = brute.intersect(v, f, o, d)
    got = check_intersect(f"{name} refill", _Refill(accel), scene, o, d, None, ref)
    assert (got.prim >= 0).sum() > 100, "the test needs hits"
    _same(accel.intersect(o, d, refill=True), accel.intersect(o, d), name)


@pytest.mark.parametrize("name", SCENES)
def test_refill_counters_match_the_plain_walk(name):
    """With counters, the refilled walk counts what the one-ray-per-lane form counts, ray by
    ray: the direct path's own steps (its pixel march included) and then the walk's, from
    where the march handed the ray on. The rays must include marched rays handed to the walk
    (else this would not test the hand-over)."""
    scene, accel = _built(name)
    o, d = _rays(scene)
    plain = accel.intersect(o, d, counters=True)
    refilled = accel.intersect(o, d, counters=True, refill=True)
    _same(refilled, plain, name)
    for k, v in plain.counters.items():
        np.testing.assert_array_equal(np.asarray(refilled.counters[k]), np.asarray(v),
                                      err_msg=f"{name}: counter {k} differs")
    c = plain.counters
    handed = (np.asarray(c["direct_steps"]) > 0) & (np.asarray(c["tree_steps"]) > 0)
    assert handed.sum() > 100, "the test needs rays the march handed to the walk"
    walked = np.asarray(c["iterations"]) > np.asarray(c["direct_steps"])
    assert walked.sum() >= walk_fast.REFILL_MIN_RAYS, (
        "the test needs enough walked rays for the refill loop itself to run")


@pytest.mark.parametrize("name", SCENES)
def test_refill_any_hit_matches_brute_force(name):
    """Any hit with refill on 4,000 rays, each with a tmax well before or after the brute
    force's hit: its answer, ray by ray (none left to rounding: tmax is 4 tolerances away),
    and the plain walk's bit for bit; and closest hits cut at those tmax."""
    scene, accel = _built(name)
    v, f, _ = scene
    o, d = _rays(scene)
    ref = brute.intersect(v, f, o, d)
    tm = shadow_tmax(scene, o, d, ref, np.random.default_rng(4))
    occ = np.asarray(accel.occluded(o, d, tm, refill=True)).astype(bool)
    want = brute.occluded(v, f, o, d, tm)
    c = hit_compare.compare_occluded(scene, o, d, occ, want, tm)
    assert not c.failures(), c.summary()
    assert 0 < want.sum() < len(o), "the test needs blocked and free rays"
    np.testing.assert_array_equal(occ, np.asarray(accel.occluded(o, d, tm)).astype(bool))
    cut = brute.intersect(v, f, o, d, tm)
    check_intersect(f"{name} refill, tmax", _Refill(accel), scene, o, d, tm, cut)


class _Refill:
    """``accel`` whose intersect runs with refill (what ``check_intersect`` calls)."""

    def __init__(self, accel):
        self.accel = accel

    def intersect(self, o, d, tmax=float("inf")):
        return self.accel.intersect(o, d, tmax, refill=True)


def test_refill_runs_from_the_threshold_on():
    """The threshold is where the documentation says: refill_lanes gives lanes from
    REFILL_MIN_RAYS on, None (one ray per lane) below."""
    assert walk_fast.refill_lanes(walk_fast.REFILL_MIN_RAYS - 1) is None
    assert walk_fast.refill_lanes(walk_fast.REFILL_MIN_RAYS) is not None
    assert walk_fast.refill_lanes(RAYS) is not None


def _query_lanes(accel, o, d, tm, any_hit, lanes):
    r = walk_fast.query_fast(accel, T.Array3f(o.T), T.Array3f(d.T), T.Float(tm), any_hit,
                             False, lanes=lanes)
    prim = np.asarray(r["prim"]).astype(np.int64)
    prim = np.where(prim == 0xFFFFFFFF, -1, prim).astype(np.int32)
    return brute.Hits(np.asarray(r["t"], np.float64), prim, np.asarray(r["u"], np.float64),
                      np.asarray(r["v"], np.float64))


@pytest.mark.parametrize("lanes", [1, 61, 1000])
@pytest.mark.parametrize("name", ["soup_in_box", "sphere_outside"])
def test_fewer_lanes_than_rays(name, lanes):
    """``query_fast(..., lanes=K)`` with K < rays (the CUDA form: each lane traces about
    rays / K rays in turn; 61 and 1,000 leave a ragged last round, 1 traces them all in one
    lane): closest hits the brute force's and the plain walk's bit for bit; any hit too."""
    scene, accel = _built(name)
    v, f, _ = scene
    o, d = _rays(scene)
    o, d = o[:3000], d[:3000]
    tm = np.full(len(o), np.inf, np.float32)
    got = _query_lanes(accel, o, d, tm, False, lanes)
    ref = brute.intersect(v, f, o, d)
    c = hit_compare.compare_hits(scene, o, d, got, ref)
    assert not c.failures(), c.report()
    plain = hit_compare.as_hits(accel.intersect(o, d))
    _same(got, plain, f"{name}, {lanes} lanes")
    tm = shadow_tmax(scene, o, d, ref, np.random.default_rng(9))
    occ = _query_lanes(accel, o, d, tm, True, lanes).prim >= 0
    c = hit_compare.compare_occluded(scene, o, d, occ, brute.occluded(v, f, o, d, tm), tm)
    assert not c.failures(), c.summary()
    np.testing.assert_array_equal(occ, np.asarray(accel.occluded(o, d, tm)).astype(bool))
