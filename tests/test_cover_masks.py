"""The direct path's coverage masks (``FastOptions.cover``, :func:`apit_drjit.cover.cover_mask`)
against the float32 brute force of the same watertight test.

A fragment is skipped when its mask shares no sub-cell with the ray's stretch, so a mask
that is too small (no padding, the wrong end of the stretch) drops a triangle the ray hits.
Two cases where that shows:

- a closed fan of triangles whose shared vertex and edges lie on sub-cell borders, and
  rays from the centre through the vertex and along the edges, nudged a few float32
  spacings either side: the watertight test hits one triangle of the fan on every ray, so
  every ray must hit, and equal the brute force;
- segments inside one direct-grid pixel, from near the centre outwards (not radial, so
  their projection crosses sub-cells), among small triangles in that pixel's frustum.
"""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import numpy as np
import pytest

import drjit as dr

import apit_drjit as ad
from apit_drjit.accel import FastOptions
from apit_drjit.cover import COVER_U, COVER_V
from apit_ref import hit_compare, meshes

from test_parallel import watertight_occluded


def watertight_closest(v, f, o, d, tmax):
    """The float32 watertight test of each ray against every triangle in turn (one loop over
    the triangles): the nearest ``t`` in ``(0, tmax)``, inf on a miss."""
    import drjit as dr
    from apit_drjit.triangle import intersect_triangle, ray_setup
    from apit_drjit.variant import types
    T = types()
    rs = ray_setup(T.Array3f(*[T.Float(o[:, k]) for k in range(3)]),
                   T.Array3f(*[T.Float(d[:, k]) for k in range(3)]))
    tri = v[f].reshape(-1, 3)
    px, py, pz = (T.Float(np.ascontiguousarray(tri[:, k])) for k in range(3))
    nt = len(f)

    def body(k, best):
        p = [T.Array3f(dr.gather(T.Float, px, 3 * k + c), dr.gather(T.Float, py, 3 * k + c),
                       dr.gather(T.Float, pz, 3 * k + c)) for c in range(3)]
        h, t, _, _ = intersect_triangle(rs, p[0], p[1], p[2], best, T.Bool(True))
        return k + 1, dr.select(h, t, best)

    _, best = dr.while_loop((dr.zeros(T.UInt32, len(o)), T.Float(tmax)), lambda k, b: k < nt,
                            body)
    best = np.asarray(best, np.float64)
    return np.where(best < tmax, best, np.inf)


def check_closest(acc, V, F, o, d, tm):
    """Closest hits (the masks and sub-lists serve closest-hit rays) against the float32
    watertight brute force: the same hit / miss and the same t on every ray."""
    t32 = watertight_closest(V, F, o, d, tm)
    h = acc.intersect(o, d, tm)
    t = np.asarray(h.t, np.float64)
    bad = np.nonzero(np.isfinite(t) != np.isfinite(t32))[0]
    assert not len(bad), f"{len(bad)} of {len(o)} closest hits differ in hit / miss, e.g. ray {bad[0]}"
    both = np.isfinite(t)
    assert np.array_equal(t[both], t32[both]), "closest hits at a different t"

CENTRE = np.zeros(3, np.float32)
N, FACTOR = 4, 2          # direct grid: 8 pixels per face side
ND = N * FACTOR


def _face_point(u, v, depth):
    """World point at face coordinates (u, v) of the +z face, at ``depth`` (z)."""
    return np.array([u * depth, v * depth, depth], np.float64)


def _fan_on_borders():
    """Triangles around a vertex on a sub-cell corner of pixel (5, 5) of the +z face, the
    fan's spokes along sub-cell borders, at depth about 2 (a slightly tilted plane), closed
    by box walls far behind."""
    step = 2.0 / ND
    u0 = -1.0 + 5 * step
    uc = u0 + 3 * step / COVER_U
    vc = u0 + 1 * step / COVER_V
    depth = lambda u, v: 2.0 + 0.3 * u - 0.2 * v  # noqa: E731
    ring = [(uc + 2 * step / COVER_U * np.cos(a), vc + 2 * step / COVER_V * np.sin(a))
            for a in np.linspace(0, 2 * np.pi, 9)[:-1]]
    # spokes exactly along the sub-cell borders through the centre vertex
    ring = [(uc + dx, vc + dy) for dx, dy in
            ((2 * step / COVER_U, 0), (0, step / COVER_V), (-2 * step / COVER_U, 0),
             (0, -step / COVER_V))] + ring
    ring = sorted(ring, key=lambda p: np.arctan2(p[1] - vc, p[0] - uc))
    verts = [_face_point(uc, vc, depth(uc, vc))] + [_face_point(u, v, depth(u, v)) for u, v in ring]
    faces = [[0, 1 + k, 1 + (k + 1) % len(ring)] for k in range(len(ring))]
    wv, wf = meshes.box_walls((-8, -8, -8), (8, 8, 8))
    V = np.concatenate([np.array(verts, np.float32), wv]).astype(np.float32)
    F = np.concatenate([np.array(faces), wf + len(verts)])
    return V, F, len(faces), (uc, vc)


def test_rays_along_sub_cell_borders_hit_the_fan():
    V, F, nfan, (uc, vc) = _fan_on_borders()
    acc = ad.build(V, F, CENTRE, N, "fast", fast=FastOptions(direct_factor=FACTOR))
    assert acc.stats["direct_resolution"] == ND
    from apit_drjit.node_lists import SUB_LIST_MIN
    assert int(dr.max(acc.pixel_lists.count)[0]) > SUB_LIST_MIN, \
        "the fan's pixel must be crowded, or the masks are never worked out"
    # Directions through the centre vertex and along the spokes, nudged by k spacings.
    base = []
    for t in np.linspace(0.0, 0.9, 40):
        step = 2.0 / ND
        base += [(uc, vc), (uc + t * 2 * step / COVER_U, vc), (uc, vc + t * step / COVER_V),
                 (uc - t * 2 * step / COVER_U, vc), (uc, vc - t * step / COVER_V)]
    d = []
    for u, v in base:
        for ku in range(-3, 4):
            for kv in range(-3, 4):
                uu = np.nextafter(np.float32(u), np.float32(np.inf * np.sign(ku))) if ku else np.float32(u)
                vv = np.nextafter(np.float32(v), np.float32(np.inf * np.sign(kv))) if kv else np.float32(v)
                for _ in range(abs(ku) - 1):
                    uu = np.nextafter(uu, np.float32(np.inf * np.sign(ku)))
                for _ in range(abs(kv) - 1):
                    vv = np.nextafter(vv, np.float32(np.inf * np.sign(kv)))
                d.append((uu, vv, 1.0))
    d = np.array(d, np.float32)
    o = np.repeat(CENTRE[None], len(d), 0)
    tm = np.full(len(d), 3.0, np.float32)   # beyond the fan, short of the walls
    ref = watertight_occluded(V, F, o, d, tm)
    assert ref.all(), "the case's premise: the fan is closed, the watertight test hits it"
    occ = np.asarray(acc.occluded(o, d, tm))
    h = acc.intersect(o, d, tm)
    prim = np.asarray(h.prim)
    assert occ.all(), f"{int((~occ).sum())} of {len(d)} any-hit rays leaked through the fan"
    assert ((prim >= 0) & (prim < nfan)).all(), \
        f"{int(((prim < 0) | (prim >= nfan)).sum())} closest-hit rays leaked through the fan"


@pytest.fixture(scope="module")
def pixel_soup():
    """Small triangles inside the frustum of pixel (2, 5) of the +z face (depth 0.5-3), in
    a closed box."""
    rng = np.random.default_rng(3)
    step = 2.0 / ND
    lo_u, lo_v = -1.0 + 2 * step, -1.0 + 5 * step
    tris = []
    for _ in range(300):
        z = rng.uniform(0.5, 3.0)
        u = rng.uniform(lo_u, lo_u + step)
        v = rng.uniform(lo_v, lo_v + step)
        c = _face_point(u, v, z)
        tris.append(c + rng.normal(0, 0.012 * z, (3, 3)))
    wv, wf = meshes.box_walls((-8, -8, -8), (8, 8, 8))
    V = np.concatenate([np.array(tris).reshape(-1, 3), wv]).astype(np.float32)
    F = np.concatenate([np.arange(900).reshape(300, 3), wf + 900])
    return V, F, (lo_u, lo_v, step)


def test_segments_crossing_sub_cells_inside_one_pixel(pixel_soup):
    V, F, (lo_u, lo_v, step) = pixel_soup
    rng = np.random.default_rng(8)
    n = 4000
    # From near the centre (inside the pixel's frustum) to a point in it, farther out.
    z0 = rng.uniform(0.02, 0.4, n)
    z1 = rng.uniform(0.6, 3.2, n)
    pu = lambda: rng.uniform(lo_u + 0.02 * step, lo_u + 0.98 * step, n)  # noqa: E731
    pv = lambda: rng.uniform(lo_v + 0.02 * step, lo_v + 0.98 * step, n)  # noqa: E731
    a = np.stack([pu() * z0, pv() * z0, z0], 1)
    b = np.stack([pu() * z1, pv() * z1, z1], 1)
    o = a.astype(np.float32)
    d = (b - a).astype(np.float32)
    tm = np.full(n, 1.0, np.float32)
    acc = ad.build(V, F, CENTRE, N, "fast", fast=FastOptions(direct_factor=FACTOR))
    cnt = acc.occluded_counted(o, d, tm)[1]
    assert (np.asarray(cnt["nodes"]) == 0).mean() > 0.9, "the direct path must answer them"
    ref = watertight_occluded(V, F, o, d, tm)
    assert 0.2 < ref.mean() < 0.9
    occ = np.asarray(acc.occluded(o, d, tm))
    bad = np.nonzero(occ != ref)[0]
    assert not len(bad), f"{len(bad)} any-hit answers differ from the brute force"
    check_closest(acc, V, F, o, d, tm)
    no = ad.build(V, F, CENTRE, N, "fast", fast=FastOptions(direct_factor=FACTOR, cover=False))
    got = hit_compare.as_hits(acc.intersect(o, d, tm))
    ref_h = hit_compare.as_hits(no.intersect(o, d, tm))
    assert np.array_equal(np.isfinite(got.t), np.isfinite(ref_h.t))
    assert np.array_equal(got.t, ref_h.t), "closest hits must not depend on the masks"


def test_cover_mask_is_the_padded_box_on_the_sub_grid():
    """The mask's contract (what the direct path's exactness argument relies on): the bits
    of the sub-cells that the box widened by ``pad`` touches, clamped to the pixel, against
    a float64 computation of the same box; with boxes reaching just past sub-cell borders
    by less than ``pad``."""
    import drjit as dr
    from apit_drjit.cover import cover_mask
    from apit_drjit.variant import types
    T = types()
    rng = np.random.default_rng(2)
    n = 5000
    u0, u1, v0, v1 = -0.25, 0.0, 0.5, 0.75
    pad = 2e-5
    cu, cv = (u1 - u0) / COVER_U, (v1 - v0) / COVER_V
    # Box ends on or near sub-cell borders, off by up to 2 pads either way.
    bu = u0 + rng.integers(0, COVER_U + 1, (n, 2)) * cu + rng.uniform(-2, 2, (n, 2)) * pad
    bv = v0 + rng.integers(0, COVER_V + 1, (n, 2)) * cv + rng.uniform(-2, 2, (n, 2)) * pad
    bu.sort(1)
    bv.sort(1)
    got = np.asarray(cover_mask(*(T.Float(x.astype(np.float32)) for x in
                                  (bu[:, 0], bu[:, 1], bv[:, 0], bv[:, 1])),
                                T.Float(u0), T.Float(u1), T.Float(v0), T.Float(v1), pad))
    want = np.zeros(n, np.uint64)
    for row in range(COVER_V):
        for col in range(COVER_U):
            a, b = u0 + col * cu, u0 + (col + 1) * cu
            c, d = v0 + row * cv, v0 + (row + 1) * cv
            # clamped to the pixel: the first / last sub-cell also takes what lies outside
            a, b = (-np.inf if col == 0 else a), (np.inf if col == COVER_U - 1 else b)
            c, d = (-np.inf if row == 0 else c), (np.inf if row == COVER_V - 1 else d)
            touch = ((bu[:, 0] - pad < b) & (bu[:, 1] + pad >= a)
                     & (bv[:, 0] - pad < d) & (bv[:, 1] + pad >= c))
            want |= touch.astype(np.uint64) << np.uint64(COVER_U * row + col)
    # float32 rounding of the box ends may move a border case by one sub-cell outwards
    # only where the padded end lies within 2e-7 of a border: those are left out.
    ends = np.concatenate([bu - pad, bu + pad], 1)
    near = np.zeros(n, bool)
    for k in range(COVER_U + 1):
        near |= (np.abs(ends - (u0 + k * cu)) < 2e-7).any(1)
    ends = np.concatenate([bv - pad, bv + pad], 1)
    for k in range(COVER_V + 1):
        near |= (np.abs(ends - (v0 + k * cv)) < 2e-7).any(1)
    assert (~near).sum() > 0.8 * n
    bad = np.nonzero((got.astype(np.uint64) != want) & ~near)[0]
    assert not len(bad), f"{len(bad)} masks differ, e.g. box u {bu[bad[0]]} v {bv[bad[0]]}: " \
                         f"{got[bad[0]]:#010x} vs {int(want[bad[0]]):#010x}"


@pytest.mark.parametrize("n_pix, factor", [(4, 2), (64, 4)])
def test_shadow_rays_to_the_centre_past_triangles_near_it(n_pix, factor):
    """Rays aimed at the centre from far receivers, ending 1e-3 of their length short of it
    (as ``spawn_ray_to`` a light ends them), past small triangles close to the centre
    (4e-3 to 1e-1 of the rays' length, beyond the near list), on a coarse and a fine direct
    grid: where a ray's projection is ill-conditioned (near the centre) its mask must still
    hold them. Any hit equals the float32 watertight brute force."""
    rng = np.random.default_rng(21)
    nd = n_pix * factor
    step = 2.0 / nd
    k = nd // 2 + 1
    lo_u, lo_v = -1.0 + k * step, -1.0 + (k - 1) * step
    tris = []
    for _ in range(400):
        z = 10 ** rng.uniform(np.log10(0.004), np.log10(0.1))
        c = _face_point(rng.uniform(lo_u, lo_u + step), rng.uniform(lo_v, lo_v + step), z)
        tris.append(c + rng.normal(0, 0.05 * step * z, (3, 3)))
    # A centre off the origin, as a light's is: o - c then rounds, and so the end of each
    # ray near the centre is known only to ~1e-3 of its length's rounding.
    c = np.array([0.31, 0.17, -0.23], np.float32)
    wv, wf = meshes.box_walls((-2, -2, -2), (2, 2, 2))
    V = np.concatenate([np.array(tris).reshape(-1, 3) + c, wv + c]).astype(np.float32)
    F = np.concatenate([np.arange(1200).reshape(400, 3), wf + 1200])
    acc = ad.build(V, F, c, n_pix, "fast", fast=FastOptions(direct_factor=factor))
    assert acc.stats["direct_resolution"] == nd
    assert acc.stats.get("near_triangles", 0) == 0
    n = 20000
    # receivers on the far wall (z = 2) seen through that pixel
    u = rng.uniform(lo_u, lo_u + step, n)
    v = rng.uniform(lo_v, lo_v + step, n)
    p = (np.stack([u * 2.0, v * 2.0, np.full(n, 2.0)], 1) + c).astype(np.float32)
    o = (p - 1e-4 * (p - c)).astype(np.float32)
    to = c.astype(np.float64) - o
    dist = np.linalg.norm(to, axis=1)
    d = (to / dist[:, None]).astype(np.float32)
    tm = (dist * (1 - 1e-3)).astype(np.float32)
    ref = watertight_occluded(V, F, o, d, tm)
    assert 0.1 < ref.mean() < 0.95
    cnt = acc.occluded_counted(o, d, tm)[1]
    assert (np.asarray(cnt["nodes"]) == 0).mean() > 0.9, "the direct path must answer them"
    occ = np.asarray(acc.occluded(o, d, tm))
    bad = np.nonzero(occ != ref)[0]
    assert not len(bad), f"{len(bad)} of {n} answers differ from the brute force"
    check_closest(acc, V, F, o, d, tm)
