"""The core (``apit_drjit.build``) against the float64 brute-force reference on small meshes.

Every case x method x resolution x ray family; the criteria are in ``_accel_harness``. The
cases are chosen for what they do to the cube around the centre: a triangle seen edge-on
(its plane through the centre), the centre inside a closed mesh, on a triangle, on an edge,
on a vertex, a hair's breadth from a triangle, huge triangles spanning several cube faces,
a soup of intersecting triangles with degenerate ones among them.
"""
from __future__ import annotations

import numpy as np
import pytest

import apit_drjit
from apit_drjit.accel import FastOptions
from apit_ref import brute, meshes, raysets

from _accel_harness import N_RAYS, SEED, LastBuild, check_intersect, check_occluded

METHODS = ["pit", "abuffer", "fast", "fast_noskip", "fast_nolists", "fast_nopackets",
           "fast_nomarch", "fast_refill"]
#: build() arguments of each tested method ("fast_noskip" / "fast_nolists" /
#: "fast_nopackets" / "fast_nomarch": the fast method with one of its ideas off, each of which
#: must be exact alone; without packed records its hits are mapped back from its spatial order by a gather
#: of its own; "fast_refill": the fast method queried with lane refill,
#: ``Accel.intersect(..., refill=True)``).
BUILD_ARGS = {"pit": {"method": "pit"}, "abuffer": {"method": "abuffer"},
              "fast": {"method": "fast"},
              "fast_noskip": {"method": "fast", "fast": FastOptions(skip=False)},
              "fast_nolists": {"method": "fast", "fast": FastOptions(sorted_lists=False)},
              "fast_nopackets": {"method": "fast", "fast": FastOptions(packets=False)},
              "fast_nomarch": {"method": "fast", "fast": FastOptions(march=False)},
              "fast_refill": {"method": "fast"}}


class Refilled:
    """An accelerator whose queries run with lane refill (everything else forwarded)."""

    def __init__(self, accel):
        self._accel = accel

    def __getattr__(self, name):
        return getattr(self._accel, name)

    def intersect(self, o, d, tmax=float("inf"), **kw):
        return self._accel.intersect(o, d, tmax, refill=True, **kw)

    def occluded(self, o, d, tmax=float("inf"), **kw):
        return self._accel.occluded(o, d, tmax, refill=True, **kw)


def build_for(method, v, f, center, resolution):
    accel = apit_drjit.build(v, f, center, resolution=resolution, **BUILD_ARGS[method])
    return Refilled(accel) if method == "fast_refill" else accel
RESOLUTIONS = [1, 7, 64]


def _with_tetra(v, f, shift):
    tv, tf = meshes.tetrahedron()
    return meshes.combine([(v, f), (tv * 0.5 + np.asarray(shift, np.float32), tf)])


def _case(name):
    """(vertices, faces, centre) of a small case."""
    if name == "triangle":
        v, f = meshes.single_triangle()
        return v, f, (0.3, 0.2, 0.6)
    if name == "triangle_edge_on":
        v, f = meshes.single_triangle()
        return v, f, (1.5, 1.25, 0.0)          # the triangle's plane contains the centre
    if name == "tetrahedron_inside":
        v, f = meshes.tetrahedron()
        return v, f, (0.05, 0.02, -0.01)
    if name == "tetrahedron_outside":
        v, f = meshes.tetrahedron()
        return v, f, (1.7, -1.3, 2.1)
    if name == "sphere_inside":
        v, f = meshes.icosphere(2)
        return v, f, (0.2, -0.1, 0.3)
    if name == "sphere_outside":
        v, f = meshes.icosphere(2)
        return v, f, (2.5, 0.3, -0.4)
    if name == "soup":
        v, f = meshes.triangle_soup(200, seed=1)   # ends with two zero-area triangles
        return v, f, (0.05, -0.02, 0.03)
    if name == "big_triangles":
        v = np.array([[-10, -10, 1], [10, -10, 1.5], [0, 12, 0.5],
                      [3, -20, -20], [3, 20, -20], [3, 0, 20],
                      [-8, 3, -9], [9, -2, -8], [1, 9, -4]], np.float32)
        return v, np.arange(9, dtype=np.int32).reshape(3, 3), (0.1, 0.2, -0.3)
    if name == "center_on_triangle":
        v = np.array([[-1, -1, 0], [1, -1, 0], [0, 1, 0]], np.float32)
        v, f = _with_tetra(v, np.array([[0, 1, 2]]), (0.2, 0.1, 1.5))
        return v, f, (0.0, 0.0, 0.0)
    if name == "center_on_edge":
        v = np.array([[-1, 0, 0], [1, 0, 0], [0, 1, 0.5], [0, -1, 0.3]], np.float32)
        v, f = _with_tetra(v, np.array([[0, 1, 2], [1, 0, 3]]), (0.3, -0.2, -1.5))
        return v, f, (0.0, 0.0, 0.0)
    if name == "center_on_vertex":
        v, f = meshes.tetrahedron()
        return v, f, tuple(v[3].tolist())
    if name == "center_near_triangle":
        v = np.array([[-1, -1, 1e-6], [1, -1, 1e-6], [0, 1, 1e-6]], np.float32)
        v, f = _with_tetra(v, np.array([[0, 1, 2]]), (-0.2, 0.3, -1.5))
        return v, f, (0.0, 0.0, 0.0)
    raise KeyError(name)


CASES = ["triangle", "triangle_edge_on", "tetrahedron_inside", "tetrahedron_outside",
         "sphere_inside", "sphere_outside", "soup", "big_triangles", "center_on_triangle",
         "center_on_edge", "center_on_vertex", "center_near_triangle"]

#: (case, family) pairs whose rays touch a triangle edge or vertex by design, and the fraction
#: of their rays allowed to disagree at an edge: rays through a centre that lies on an edge /
#: vertex graze the fold there (perturbing such a ray by 1e-4 hits about half the time), so
#: hit or miss are both right there. Measured 2026-12-18: 170 of 2,000 (center_on_edge) and
#: 443 of 2,000 (center_on_vertex) for every method and resolution alike, i.e. the float32
#: triangle test's own share, none the structure's; the bounds leave 20 % above that, so a
#: structure that loses the touching rays wholesale fails (an unlimited allowance, 1.0, let
#: any number through). Everything else (t, prim, leaks, non-marginal disagreements) is
#: checked as for every family.
TOUCHING = {("center_on_edge", "through_center"): 0.10, ("center_on_vertex", "through_center"): 0.27}

_SCENES: dict = {}
_REFS: dict = {}
_BUILDS = LastBuild()


def scene_of(name):
    if name not in _SCENES:
        v, f, c = _case(name)
        _SCENES[name] = (v, f, meshes.open_scene_info(v, f, c, name=name))
    return _SCENES[name]


def rays_and_reference(name, family, resolution):
    """A family's rays for a case and their brute-force hits (cached; only the pixel-boundary
    family depends on the resolution)."""
    key = (name, family, resolution if family == "pixel_boundaries" else None)
    if key not in _REFS:
        scene = scene_of(name)
        o, d, tmax = raysets.FAMILIES[family](scene, N_RAYS, SEED, resolution)
        _REFS[key] = (o, d, tmax, brute.intersect(scene[0], scene[1], o, d, tmax))
    return _REFS[key]


BUILD_KEYS = [pytest.param((c, m, r), id=f"{c}-{m}-N{r}") for c in CASES for m in METHODS
              for r in RESOLUTIONS]


@pytest.fixture(scope="module", params=BUILD_KEYS)
def built(request):
    """(case name, method, resolution, scene, accel); pytest groups the tests by it."""
    name, method, resolution = request.param
    scene = scene_of(name)
    v, f, info = scene
    accel = _BUILDS.get(request.param, lambda: build_for(method, v, f, info["center"],
                                                         resolution))
    return name, method, resolution, scene, accel


@pytest.mark.parametrize("family", list(raysets.FAMILIES))
def test_intersect_matches_brute(built, family):
    """Closest hits agree with brute force ray by ray."""
    name, method, resolution, scene, accel = built
    o, d, tmax, ref = rays_and_reference(name, family, resolution)
    _BUILDS.hits[family] = check_intersect(
        f"{name} {method} N={resolution} {family}", accel, scene, o, d, tmax, ref,
        marginal_fraction=TOUCHING.get((name, family), 1e-3))


def test_occluded_agrees_with_intersect(built):
    """occluded(o, d, tmax) == (t < tmax), intersect with tmax is the cut closest hit, and
    both agree with brute force, for every family (tmax chosen around the reference hit)."""
    name, method, resolution, scene, accel = built
    rays = [(fam, *rays_and_reference(name, fam, resolution)) for fam in raysets.FAMILIES]
    check_occluded(f"{name} {method} N={resolution}", accel, scene, rays,
                   touching={fam: x for (case, fam), x in TOUCHING.items() if case == name},
                   core_hits=_BUILDS.hits)


def test_stats_are_reported(built):
    """stats holds the documented keys with sane values; degenerate triangles are counted."""
    name, method, resolution, scene, accel = built
    s = accel.stats
    for k in ("fragments", "nodes", "bytes", "max_height", "mean_height", "empty_pixels",
              "near_triangles", "degenerate_triangles", "build_ms"):
        assert k in s, f"stats lacks {k!r}: {sorted(s)}"
    assert isinstance(s["build_ms"], dict) and all(v >= 0 for v in s["build_ms"].values())
    assert s["fragments"] >= 1 and s["bytes"] > 0
    assert 0 <= s["empty_pixels"] <= 6 * resolution ** 2
    if method != "abuffer":
        assert s["nodes"] >= 1 and s["max_height"] >= 1
        assert 1 <= s["mean_height"] <= s["max_height"]
    if name == "soup":
        assert s["degenerate_triangles"] == 2
    if name.startswith("center_on") or name == "center_near_triangle":
        assert s["near_triangles"] >= 1, "a triangle through the centre must be on the near list"


@pytest.mark.parametrize("method", METHODS)
def test_drjit_arrays_and_counters(method):
    """Dr.Jit Array3f rays give the same hits as NumPy ones; counters=True and sort=True
    change no hit."""
    scene = scene_of("sphere_outside")
    v, f, info = scene
    accel = build_for(method, v, f, info["center"], 7)
    o, d, _ = raysets.random_inside(scene, 500, SEED, 7)
    Array3f = apit_drjit.types().Array3f
    h_np = accel.intersect(o, d)
    h_dr = accel.intersect(Array3f(*o.T), Array3f(*d.T))
    h_ct = accel.intersect(o, d, counters=True)
    h_so = accel.intersect(o, d, sort=True)   # traced in ray_order, returned in the caller's
    np.testing.assert_array_equal(np.asarray(accel.occluded(o, d, 0.5, sort=True)),
                                  np.asarray(accel.occluded(o, d, 0.5)))
    for h in (h_dr, h_ct, h_so):
        np.testing.assert_array_equal(np.asarray(h.t), np.asarray(h_np.t))
        np.testing.assert_array_equal(np.asarray(h.prim), np.asarray(h_np.prim))
    ref = brute.intersect(v, f, o, d)
    np.testing.assert_array_equal(np.asarray(h_np.prim) >= 0, ref.hit)


def test_empty_and_single_ray_batches():
    """One ray, and a scene whose rays all miss, work (no shape surprises)."""
    v, f = meshes.single_triangle()
    accel = apit_drjit.build(v, f, (0.3, 0.2, 0.6), resolution=7, method="pit")
    h = accel.intersect(np.array([[0.25, 0.25, 1.0]], np.float32),
                        np.array([[0, 0, -1.0]], np.float32))
    assert np.asarray(h.prim).tolist() == [0]
    np.testing.assert_allclose(np.asarray(h.t), [1.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(h.u), [0.25], atol=1e-6)
    np.testing.assert_allclose(np.asarray(h.v), [0.25], atol=1e-6)
    h = accel.intersect(np.array([[5, 5, 5]] * 3, np.float32), np.array([[1, 0, 0]] * 3, np.float32))
    assert np.asarray(h.prim).tolist() == [-1] * 3 and np.isinf(np.asarray(h.t)).all()


def test_refill_traces_the_same_walk():
    """Lane refill (lanes take the next ray of a shared queue) runs each ray through the same
    state machine: hits, u, v and every per-ray counter equal the one-ray-per-lane walk's, on
    more rays than a packet holds (so lanes do refill), closest and any hit."""
    scene = scene_of("sphere_outside")
    v, f, info = scene
    accel = apit_drjit.build(v, f, info["center"], resolution=7, method="fast")
    o, d, _ = raysets.random_inside(scene, 3000, SEED, 7)
    a = accel.intersect(o, d, counters=True)
    b = accel.intersect(o, d, counters=True, refill=True)
    for x, y in ((a.t, b.t), (a.prim, b.prim), (a.u, b.u), (a.v, b.v)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert set(a.counters) == set(b.counters) and "iterations" in b.counters
    for k in a.counters:
        np.testing.assert_array_equal(np.asarray(a.counters[k]), np.asarray(b.counters[k]), k)
    tm = np.full(len(o), 0.5, np.float32)
    np.testing.assert_array_equal(np.asarray(accel.occluded(o, d, tm, refill=True)),
                                  np.asarray(accel.occluded(o, d, tm)))
    ref = brute.intersect(v, f, o, d)
    np.testing.assert_array_equal(np.asarray(b.prim) >= 0, ref.hit)


def _float32_cancelling_edges(k=6, seed=0):
    """Float32 (b, c) pairs near (1, 1) with fl(c.y b.x) == fl(c.x b.y) although the exact
    products differ: a ray through the origin crosses the line of edge (b, -c) on one side,
    but the float32 edge function there is exactly 0."""
    rng = np.random.default_rng(seed)
    f32, out = np.float32, []
    while len(out) < k:
        b1, b2, c1, c2 = (f32(1) + f32(rng.integers(-2 ** 10, 2 ** 10)) * f32(2 ** -23)
                          for _ in range(4))
        if f32(c2 * b1) - f32(c1 * b2) == 0 and float(c2) * float(b1) != float(c1) * float(b2):
            out.append((b1, b2, c1, c2))
    return out


@pytest.mark.parametrize("method", ["pit", "abuffer", "fast"])
def test_watertight_fallback_decides_exact_float32_zeros(method):
    """The watertight test's float64 fallback (Woop et al. 2013, section 4): where a float32
    edge function is exactly 0, it is recomputed in float64, so a ray that passes just outside
    an edge misses, and one just inside hits. Rays along -z through the origin, triangles
    (p0, b, -c) whose edge (b, -c) passes the origin by less than float32 can tell: for each,
    the third vertex on one side and then the other, so that the float64 brute force hits in
    one and misses in the other. Hit / miss must be the brute force's exactly (no marginal
    allowance: the fallback decides these, not rounding); without the fallback every one of
    them hits."""
    rays_o, rays_d, tris = [], [], []
    for b1, b2, c1, c2 in _float32_cancelling_edges():
        pb = np.array([b1, b2, 0], np.float32)
        pc = -np.array([c1, c2, 0], np.float32)
        off = np.array([-(b2 + c2), b1 + c1, 0], np.float32)     # normal to the edge
        for side in (1, -1):
            tris.append([side * off, pb, pc])
            rays_o.append([0, 0, 1])
            rays_d.append([0, 0, -1])
    hits = []
    for tri, o, d in zip(tris, rays_o, rays_d):
        v = np.asarray(tri, np.float32)
        f = np.array([[0, 1, 2]], np.int32)
        o, d = np.float32([o]), np.float32([d])
        ref = brute.intersect(v, f, o, d)
        accel = apit_drjit.build(v, f, (0.3, -0.2, 0.5), resolution=8, method=method)
        got = np.asarray(accel.intersect(o, d).prim)
        hits.append((bool(ref.prim[0] >= 0), bool(got[0] >= 0)))
    ref_hits = [r for r, _ in hits]
    assert sum(ref_hits) == len(hits) // 2, "one side of each edge hits, the other misses"
    assert [g for _, g in hits] == ref_hits, hits
