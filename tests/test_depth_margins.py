"""The depth margins of the fragment filter, each shown to decide an answer (issue 17).

The fragments' depth intervals ``[wmin, wmax]`` (:func:`apit_drjit.fragments.build_candidates`)
and the ray's depth interval in a pixel (:func:`apit_drjit.walk.depth_interval`) are both
padded (``pad_w_rel`` relative plus ``pad_w_abs_rel`` of the extent) before ``pit``'s depth
filter, ``fast``'s pixel bounds, tiles and sorted lists compare them. Where a triangle's depth
varies a lot over a pixel, the pixel padding ``pad_uv`` already widens the clipped polygon's
depth range far beyond float32 rounding; where it barely varies (a plate nearly parallel to
the cube face), the clipped polygon's depth extremes (the corner rays' ``ng.v0 / ng.d``) come
out up to about 2 float32 spacings inside the exact ones, and only the depth padding keeps the
fragment.

Neighbouring pixels usually rescue such a hit: the corner depths are monotone functions of the
corner coordinates, and adjacent padded pixels overlap, so along any row the union of a plate's
fragment intervals has no gap. The rays here get no rescue: they travel at constant depth (so
the ray's interval in every pixel is one value ``z0``), start inside the pixel in the sliver
between the plate's crossing and the pixel's edge where the plate is deepest (or shallowest),
and head away from that edge, into pixels whose plate depths all lie on the other side of
``z0``. The crossing lies within about 2 float32 spacings of the pixel's depth extreme, so a
zero margin drops the only fragment that could give it.

The reference is independent of the structure: the float64 brute force
(:func:`apit_ref.brute.intersect`, classified by :func:`apit_ref.hit_compare.compare_hits`),
and the float32 brute force of the walk's own watertight test over every triangle (what the
walk must find once it tests the right triangle). The rays are built from the exact plane of
the float32 plate, not from the structure's arrays.
"""
import apit_drjit as ad  # noqa: F401  (first: libLLVM)

import numpy as np
import pytest

import drjit as dr

from apit_drjit.triangle import intersect_triangle, ray_setup
from apit_drjit.variant import types
from apit_ref import brute, hit_compare, meshes

T = types()
#: x and y off the origin; z = 0 so that the face depth of a point is its world z exactly.
CENTRE = np.float32([0.125, 0.1875, 0.0])
METHODS = ["pit", "fast"]


def _plate(w0: float, slope: float):
    """A square plate of two triangles in front of the +z face, depth ``w0 + slope * x``."""
    q = np.array([[-0.9, -0.9, 0.0], [0.9, -0.9, 0.0], [0.9, 0.9, 0.0], [-0.9, 0.9, 0.0]]) * w0
    q[:, 2] = w0 + slope * q[:, 0]
    v = (q + CENTRE).astype(np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    return v, f


def extreme_sliver_rays(v, f, n_pix: int, per_edge: int = 5, spacings: int = 3):
    """Constant-depth rays that meet the plate within ``spacings`` float32 spacings of a pixel
    column's deepest edge (``u1``, heading -x) or its shallowest (``u0``, heading +x), from an
    origin inside that pixel between the crossing and the edge. Built from each triangle's
    float64 plane; rays whose crossing falls outside the triangle simply miss in the
    references too."""
    q = v.astype(np.float64) - CENTRE.astype(np.float64)   # exact: CENTRE is dyadic
    O, D = [], []
    for tri in f:
        p = q[tri]
        nrm = np.cross(p[1] - p[0], p[2] - p[0])
        dd = float(nrm @ p[0])
        for i in range(1, n_pix - 1):
            for j in range(1, n_pix - 1):
                for side in (1.0, -1.0):   # +1: the column's deep edge u1; -1: its shallow edge u0
                    ue = -1.0 + 2.0 * (i + (side > 0)) / n_pix
                    for s in (np.arange(per_edge) + 0.5) / per_edge:
                        vc = -1.0 + 2.0 * (j + s) / n_pix
                        ze = dd / (nrm[0] * ue + nrm[1] * vc + nrm[2])   # plate depth at the edge
                        inward = np.float32(-side * np.inf)
                        z = np.float32(ze)
                        if (float(z) - ze) * side >= 0:   # the first float32 inward of ze
                            z = np.nextafter(z, inward)
                        for k in range(spacings):
                            z = z if k == 0 else np.nextafter(z, inward)
                            y = vc * float(z)
                            xh = (dd - nrm[1] * y - nrm[2] * float(z)) / nrm[0]
                            xe = ue * float(z)
                            xo = np.float32(0.5 * (xh + xe) + CENTRE[0])
                            xo64 = float(xo) - float(CENTRE[0])
                            if (xo64 - xh) * side > 0 and (xe - xo64) * side > 0:
                                O.append([xo, np.float32(y + CENTRE[1]), z + CENTRE[2]])
                                D.append([-side, 0.0, 0.0])
    return np.array(O, np.float32), np.array(D, np.float32)


def watertight_brute(v, f, o, d):
    """The walk's own float32 watertight test (:func:`apit_drjit.triangle.intersect_triangle`)
    against every triangle, nearest hit kept: ``(t, prim)``, ``prim = -1`` on a miss."""
    n = len(o)
    oo = T.Array3f(*[T.Float(o[:, k]) for k in range(3)])
    rs = ray_setup(oo, T.Array3f(*[T.Float(d[:, k]) for k in range(3)]))
    best = dr.full(T.Float, np.inf, n)
    prim = dr.full(T.Int32, -1, n)
    for i, tri in enumerate(f):
        p = [T.Array3f(*[T.Float(float(v[tri[c], k])) for k in range(3)]) for c in range(3)]
        hit, t, _, _ = intersect_triangle(rs, p[0], p[1], p[2], best, T.Bool(True))
        best = dr.select(hit, t, best)
        prim = dr.select(hit, T.Int32(i), prim)
    return np.asarray(best, np.float64), np.asarray(prim)


#: (resolution, plate depth, depth slope per unit x): plates where the corner rays' rounding
#: puts some pixels' depth extremes more than one float32 spacing inside the exact ones (a
#: zero depth margin misses 120 / 520 of their rays, both methods, closest and any hit).
PLATES = [(16, 0.312, 1e-4), (32, 0.7, 1e-4)]


@pytest.fixture(scope="module", params=PLATES, ids=lambda p: f"N{p[0]}-slope{p[2]:g}")
def plate_rays(request):
    n_pix, w0, slope = request.param
    v, f = _plate(w0, slope)
    o, d = extreme_sliver_rays(v, f, n_pix)
    ref = brute.intersect(v, f, o, d)
    t32, p32 = watertight_brute(v, f, o, d)
    info = meshes.open_scene_info(v, f, CENTRE, name="depth_plate")
    return n_pix, (v, f, info), o, d, ref, p32


@pytest.mark.parametrize("method", METHODS)
def test_depth_padding_keeps_a_plate_hit_at_the_pixels_depth_extreme(plate_rays, method):
    """Guards the depth padding at build and query (``pad_w_rel``, ``pad_w_abs_rel``, and
    both ends of both intervals): constant-depth rays crossing a nearly face-parallel plate
    within ~2 float32 spacings of a pixel's deepest or shallowest edge, no neighbouring pixel
    to rescue them. Closest and any hit equal the float32 watertight brute force ray by ray
    and agree with the float64 brute force (mismatches only where compare_hits excuses
    them). Fails with zero padding (and with the fragment's upper end and the ray's lower
    end unpadded): the structure then misses hundreds of them."""
    n_pix, scene, o, d, ref, p32 = plate_rays
    v, f, _ = scene
    assert ref.hit.sum() > 100 and np.array_equal(ref.hit, p32 >= 0), \
        "the references must agree on which of these rays hit (the case's premise)"
    acc = ad.build(v, f, CENTRE, n_pix, method)
    h = hit_compare.as_hits(acc.intersect(o, d))
    occ = np.asarray(acc.occluded(o, d))
    lost = (p32 >= 0) & ~np.isfinite(h.t)
    lost_any = (p32 >= 0) & ~occ
    first = int(np.nonzero(lost | lost_any)[0][0]) if (lost | lost_any).any() else None
    assert not lost.any() and not lost_any.any(), (
        f"{int(lost.sum())} closest-hit / {int(lost_any.sum())} any-hit misses of "
        f"{int((p32 >= 0).sum())} hits; first: origin {o[first].tolist()} direction "
        f"{d[first].tolist()}")
    c = hit_compare.compare_hits(scene, o, d, h, ref)
    assert not c.failures(fraction=0.0, marginal_fraction=1.0), c.report()


def _skipped_tiles(pixel, wmin, wmax, n: int, levels):
    """``(level, ray)`` pairs where a ray touching each fragment (at either end alone, ending
    or starting there, or spanning it) finds the tile holding the fragment's pixel empty, by
    the walk's own test (``fast``'s ``tlo > hi | thi < lo | no common bit``)."""
    from apit_drjit import occupancy as om

    occ = om.build_occupancy(T.UInt32(pixel), T.Float(wmin), T.Float(wmax), n)
    lo_t, hi_t, masks = (np.asarray(a) for a in (occ.lo, occ.hi, occ.masks))
    offs = np.asarray(occ.level_offset)
    nf = len(wmin)
    k = np.tile(np.arange(nf), 5)
    kind = np.repeat(np.arange(5), nf)
    lo_r, hi_r = wmin[k].copy(), wmax[k].copy()
    for c, (a, b) in enumerate([(wmax, wmax), (wmin, wmin), (np.float32(0.5) * wmin, wmin),
                                (wmax, np.float32(2.0) * wmax)]):
        lo_r[kind == c], hi_r[kind == c] = a[k][kind == c], b[k][kind == c]
    assert np.all((lo_r <= wmax[k]) & (hi_r >= wmin[k])), "each ray overlaps its fragment"
    p = pixel[k]
    f, r = p // (n * n), p % (n * n)
    j, i = r // n, r % n
    lost = []
    for lvl in levels:
        m = om.tiles_per_side(n, lvl)
        tile = offs[lvl] + (f * m + (j >> lvl)) * m + (i >> lvl)
        tlo, thi = lo_t[tile], hi_t[tile]
        want = np.asarray(om.wanted_bits(T.Float(lo_r), T.Float(hi_r), T.Float(tlo), T.Float(thi)))
        empty = (tlo > hi_r) | (thi < lo_r) | ((masks[tile] & want) == 0)
        lost += [f"level {lvl}: ray [{lo_r[x]!r}, {hi_r[x]!r}] vs fragment [{wmin[k[x]]!r}, "
                 f"{wmax[k[x]]!r}] in a tile of range [{tlo[x]!r}, {thi[x]!r}]"
                 for x in np.nonzero(empty)[0]]
    return lost


def test_occupancy_slices_of_touching_depth_intervals_share_a_bit():
    """Guards the occupancy invariant of ``fast``'s tile skipping (:mod:`apit_drjit.occupancy`):
    a ray's depth range that overlaps a fragment's interval, if only in one value, asks for a
    slice bit the fragment set, in the tile of every level holding the fragment's pixel. The
    reference is the exact interval overlap. This holds with no margin because build and query
    compute the slice by the same monotone float32 function, and fails where they compute it
    differently: a slice one off, or another rounding of the same formula (point fragments
    alone in their pixel, within 8 float32 spacings of a slice boundary)."""
    rng = np.random.default_rng(17)
    n, nr = 8, 400
    # random: depths of a few magnitudes, intervals from a point to wide, many sharing ends
    pixel = rng.integers(0, 6 * n * n, nr).astype(np.uint32)
    base = rng.choice([0.01, 0.3, 1.0, 7.0], nr) * rng.uniform(1, 2, nr)
    width = np.where(rng.uniform(size=nr) < 0.2, 0.0, base * 10 ** rng.uniform(-7, 0, nr))
    wmin = base.astype(np.float32)
    wmax = (base + width).astype(np.float32)
    share = rng.uniform(size=nr) < 0.3            # some fragments start where another ends
    wmin[share] = wmax[rng.integers(0, nr, share.sum())]
    wmax = np.maximum(wmax, wmin)
    lost = _skipped_tiles(pixel, wmin, wmax, n, range(4))
    # probes: each pixel holds [A, A], [B, B] (its level-0 tile spans [A, B], slices 0 and 31
    # set) and one point fragment within 8 spacings of a slice boundary A + b (B - A) / 32;
    # for these ranges, (w - A) / (B - A) * 32 puts some in another slice than the query's
    # (w - A) * (32 / (B - A)) does, one way for each range.
    n = 16
    probes = []
    for A, B in ((0.25, 1.1), (0.3, 1.7)):
        A, B = np.float32(A), np.float32(B)
        for b in range(1, 32):
            w = np.float32(A + b * (float(B) - float(A)) / 32)
            probes += [(A, B, w + np.float32(s) * np.spacing(w)) for s in range(-8, 9)]
    probes = np.array(probes, np.float32)
    assert len(probes) <= 6 * n * n
    pixel = np.repeat(np.arange(len(probes), dtype=np.uint32), 3)
    w = probes.reshape(-1)
    lost += _skipped_tiles(pixel, w, w, n, [0])
    assert not lost, f"{len(lost)} tiles skipped where the depth ranges meet; first: {lost[0]}"
