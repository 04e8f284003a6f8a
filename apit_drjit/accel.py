"""The object users hold: :func:`build` makes an :class:`Accel`; it answers
:meth:`Accel.intersect` (closest hit) and :meth:`Accel.occluded` (any hit).

One builder per method: :func:`build` validates its input and runs the phases every method
shares (triage, upload, pairs and near list, the pixel-sorted fragments and their scan:
:func:`_fragment_phases`), then hands them to the method's builder (:data:`BUILDERS`:
:func:`_build_abuffer`, :func:`_build_pit`, :func:`_build_fast`), which returns the method's
own structure class (:class:`ABufferAccel`, :class:`PitAccel`, :class:`FastAccel`, each an
:class:`Accel` with its own groups and its own walk, :meth:`Accel._walk`).

Units and conventions: positions and ``t`` are in world units, ``t`` measured in
multiples of the direction vector (directions need not be normalised); a hit counts for
``0 < t < tmax``; ``prim`` is the row of ``faces`` that was hit (-1 on a miss);
``u, v`` are Mitsuba's barycentrics, ``p = (1-u-v) p0 + u p1 + v p2``.

Memory layout (apart from the algorithms that build and query it, as in Embree), the typed
groups below: ``tris`` (:class:`TriangleArrays`: ``px, py, pz``, world-space vertices per
triangle corner, 9 floats per triangle); ``frags`` (:class:`FragmentArrays`: ``tri, wmin,
wmax``, pixel-sorted for ``abuffer``, node-sorted for ``pit`` and ``fast``); ``pixels``
(:class:`PixelArrays`: ``count, offset`` per pixel, and ``wlo, whi`` for ``pit`` / ``fast``);
``trees`` (:class:`.trees.PitTrees`: ``entry`` and the node arrays; ``pit``, ``fast``);
``near`` (:class:`NearList`). ``fast`` adds ``lists`` (:class:`.node_lists.NodeLists`),
``occupancy``, ``pixel_lists`` (the direct grid) and ``packets`` (:mod:`.packets`, copies of
the triangle, fragment and node records packed for packet loads).
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import drjit as dr
import numpy as np

from . import fragments as _frag
from .cover import ALL_COVER, COVER_PAD
from .node_lists import (SUB_SLOTS, NodeLists, PixelLists, build_node_lists, build_sub_lists,
                         pixel_sorted, running_reach)
from .occupancy import Occupancy, build_occupancy
from .packets import Packets, build_packets
from .trees import PitTrees, build_pit
from .variant import backend, types
from .walk import BALL_FRACTION, NONE, query
from .walk_fast import query_direct, query_fast, refill_lanes

T = types()
#: ``abuffer`` and ``pit``: the paper's two structures; ``fast``: this project's A-PIT
#: beyond the paper (depth-slice tile skipping and sorted node lists, :mod:`.walk_fast`).
METHODS = ("pit", "abuffer", "fast")
COUNTERS = ("frusta", "nodes", "fragments", "tests", "iterations", "advances", "tree_steps",
            "direct_steps")


@dataclass(frozen=True)
class FastOptions:
    """Which of the ``fast`` method's ideas are on (each can be switched off to measure
    what it buys): ``skip``, empty-space skipping over depth-slice tiles (:mod:`.occupancy`);
    ``sorted_lists``, node lists sorted by interval start / end with early exit
    (:mod:`.node_lists`)."""
    skip: bool = True
    sorted_lists: bool = True
    #: ``direct``, the direct path (:func:`.walk_fast.direct_first`): a ray whose whole
    #: remaining stretch lies in one pixel of the direct grid (a ray from or towards the
    #: centre) scans that pixel's fragments sorted by depth (:class:`.node_lists.PixelLists`)
    #: instead of walking, and stops as soon as no remaining fragment can be nearer.
    direct: bool = True
    #: ``march`` (with ``direct``), the direct path's pixel march
    #: (:func:`.walk_fast.direct_first`): a ray inside its first direct-grid pixel whose
    #: stretch leaves it scans the lists of the pixels it crosses next, one after the other,
    #: up to :data:`.walk_fast.MARCH_PIXELS` pixels on the face, and is handed to the walk
    #: from where the march ends if its answer is not final by then.
    march: bool = True
    #: Pixels per face side of the direct path's lists: ``direct_factor`` times N, at most
    #: ``DIRECT_MAX_RESOLUTION`` (finer pixels hold fewer triangles, so a camera ray tests
    #: fewer of them; a ray whose stretch does not stay inside one fine pixel walks the tree).
    #: 2: on 2026-12-18 (AMD EPYC, N = 128, camera rays of the three paper meshes in their
    #: boxes, interleaved runs) factors 4 and 2 ran at the same speed within 2 %, factor 1 up
    #: to 11 % slower (Buddha); factor 2's lists build in about half of factor 4's time.
    direct_factor: int = 2
    #: ``packets``, packed records (:mod:`.packets`): a triangle's corners, a fragment and a
    #: tree node each read with packet loads instead of one gather per value.
    packets: bool = True
    #: ``cover``, coverage masks on the direct path (:func:`.cover.cover_mask`): each
    #: direct-grid fragment carries the 4 x 8 sub-cells of its pixel its clipped polygon may
    #: touch, each closest-hit ray in a crowded pixel those its stretch may; a fragment
    #: sharing none is not tested (any-hit rays do not use them: measured slower there).
    cover: bool = True
    #: ``sub_lists`` (with ``cover``): a direct-grid pixel with more than
    #: :data:`.node_lists.SUB_LIST_MIN` fragments also keeps one list per sub-cell
    #: (:func:`.node_lists.build_sub_lists`); a ray whose stretch's mask is one sub-cell scans
    #: that list, not the pixel's.
    sub_lists: bool = True
    #: ``spatial_order`` (with ``packets``): the packed triangle records in Morton order of
    #: the triangles' centroids (:func:`spatial_order`), so that the triangles of one
    #: pixel's list lie near each other in memory; the packed fragments name a triangle by
    #: its record, the record its row of ``faces``. Trees, lists and every other array keep
    #: the caller's order (the trees' insertion order: a sorted one deepens them).
    spatial_order: bool = True


MAX_RESOLUTION = 16384
DIRECT_MAX_RESOLUTION = 1024


class BudgetError(MemoryError):
    """The build would need more memory than ``max_bytes`` allows; nothing was allocated
    for the stage that would not fit."""


def default_max_bytes() -> int:
    """Half of physical memory, at most 16 GiB (override with ``APIT_MAX_BYTES``)."""
    env = os.environ.get("APIT_MAX_BYTES")
    if env:
        return int(float(env))
    try:
        phys = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError):
        phys = 8 << 30
    return int(min(phys // 2, 16 << 30))


def _gib(b: float) -> str:
    return f"{b / 2**30:.2f} GiB"


@dataclass
class Hits:
    """Per-ray closest-hit results (Dr.Jit arrays; ``numpy.asarray`` converts them)."""
    t: object
    prim: object
    u: object
    v: object
    capped: object
    counters: dict = field(default_factory=dict)

    def numpy(self) -> dict:
        out = {k: np.asarray(getattr(self, k)) for k in ("t", "prim", "u", "v", "capped")}
        out.update({k: np.asarray(v) for k, v in self.counters.items()})
        return out


@dataclass
class TriangleArrays:
    """World-space vertices per triangle corner: ``p[3 k + c]`` is corner c of triangle k."""
    px: object
    py: object
    pz: object


@dataclass
class NearList:
    """Triangles reaching within ``radius`` (world units) of the centre, tested by every ray;
    the walk jumps the smaller ball of ``ball_radius``. ``count`` is a Python int (kernels
    branch on zero), ``count_o`` / ``radius`` / ``ball_radius`` opaque Dr.Jit scalars."""
    tris: object
    count: int
    count_o: object
    radius: object
    ball_radius: object


@dataclass
class FragmentArrays:
    """Fragments: triangle, depth interval ``[wmin, wmax]`` (padded). Pixel-sorted
    (``abuffer``), node-sorted (``pit``), or the two sorted node lists (``fast``,
    :mod:`.node_lists`)."""
    tri: object
    wmin: object
    wmax: object


@dataclass
class PixelArrays:
    """Per pixel (``(f N + j) N + i``): fragment ``count`` and ``offset`` into the
    pixel-contiguous fragment arrays; ``wlo`` / ``whi``, the union of its fragments' depth
    intervals (``pit`` and ``fast``; None for ``abuffer``)."""
    count: object
    offset: object
    wlo: object = None
    whi: object = None


@dataclass(eq=False, repr=False, kw_only=True)
class Accel:
    """A built structure (made by :func:`build`, one class per method: :class:`ABufferAccel`,
    :class:`PitAccel`, :class:`FastAccel`): its layout is the typed array groups below, read by
    its own walk (:mod:`.walk` / :mod:`.walk_fast`); the queries (:meth:`intersect`,
    :meth:`occluded`) are shared, the walk they run is the subclass's :meth:`_walk`.

    ``method`` (the class's), ``resolution`` (N), ``center`` (tuple) and ``center_o`` (opaque
    Array3f); ``pad_w_rel`` / ``pad_w_abs``: depth padding of ray intervals (as the
    fragments'); ``tris`` (:class:`TriangleArrays`), ``near`` (:class:`NearList`), ``frags``
    (:class:`FragmentArrays`), ``pixels`` (:class:`PixelArrays`); ``pit`` and ``fast``:
    ``trees`` (:class:`.trees.PitTrees`); ``fast``: ``fast`` (its :class:`FastOptions`),
    ``lists`` (:class:`.node_lists.NodeLists`), ``occupancy``
    (:class:`.occupancy.Occupancy`, None without skipping), ``pixel_lists``
    (:class:`.node_lists.PixelLists`, the direct path's finer grid); a structure without one
    of these groups reads None there. ``stats`` holds fragments, nodes, bytes, tree heights,
    empty pixels, near/degenerate/non-finite triangle counts and per-phase build times.

    Not frozen: callers may wrap a query (tests replace ``intersect`` on an instance).
    """

    #: The method name of the structure's class (``build(..., method=...)``).
    method = ""
    #: Whether the walk can refill its lanes (``refill=True``).
    refills = False
    # The groups a method's structure may lack read None (class attributes, not fields).
    trees = None
    lists = None
    occupancy = None
    fast = None
    pixel_lists = None

    resolution: int
    center: tuple
    center_o: object
    pad_w_rel: float
    pad_w_abs: object
    tris: TriangleArrays
    near: NearList
    frags: FragmentArrays
    pixels: PixelArrays
    stats: dict = field(default_factory=dict)

    # --- queries -------------------------------------------------------------
    def _rays(self, origins, directions, tmax):
        return as_rays(origins, directions, tmax)

    def intersect(self, origins, directions, tmax=float("inf"), counters: bool = False,
                  sort: bool = False, refill: bool = False) -> Hits:
        """Closest hit of each ray ``origins + t * directions`` with ``0 < t < tmax``.

        ``origins``/``directions``: NumPy (R, 3) or Dr.Jit Array3f. With ``counters``,
        ``Hits.counters`` holds per-ray ``frusta``, ``nodes``, ``fragments`` (examined)
        and ``tests`` (triangle tests); without, the kernel does not compute them.
        ``sort``: trace the rays in the order of :meth:`ray_order` (results come back in
        the caller's order; the same hits): fewer idle SIMD lanes on incoherent rays, at
        the price of a sort; not inside a symbolic loop.
        ``refill`` (method ``fast``): lanes take rays from a shared queue and start the next
        ray as soon as theirs is done (:func:`.walk_fast._refill`): the same hits, SIMD
        packets kept full; not inside a symbolic loop. Below
        :data:`.walk_fast.REFILL_MIN_RAYS` (1,024) rays the one-ray-per-lane walk runs
        instead (the refill loop's own cost exceeded what it saved there): the same answers.
        """
        o, d, tm = self._rays(origins, directions, tmax)
        r = self._query(o, d, tm, any_hit=False, counters=counters, sort=sort, refill=refill)
        prim = dr.select(r["prim"] == NONE, T.Int32(-1), T.Int32(r["prim"]))
        cnt = {k: r[k] for k in COUNTERS if k in r}
        return Hits(r["t"], prim, r["u"], r["v"], r["capped"], cnt)

    def occluded(self, origins, directions, tmax=float("inf"), sort: bool = False,
                 refill: bool = False):
        """True where the ray hits anything with ``0 < t < tmax`` (stops at the first hit).
        ``sort``, ``refill``: as in :meth:`intersect`."""
        o, d, tm = self._rays(origins, directions, tmax)
        r = self._query(o, d, tm, any_hit=True, counters=False, sort=sort, refill=refill)
        return r["prim"] != NONE

    def occluded_counted(self, origins, directions, tmax=float("inf"), refill: bool = False):
        """:meth:`occluded` plus its per-ray counters: ``(Bool, {frusta, nodes, fragments,
        tests})``, the counters as in :meth:`intersect` (counted up to the first hit).
        ``refill``: as in :meth:`intersect`."""
        o, d, tm = self._rays(origins, directions, tmax)
        r = self._query(o, d, tm, any_hit=True, counters=True, refill=refill)
        cnt = {k: r[k] for k in COUNTERS if k in r}
        return r["prim"] != NONE, cnt

    def _walk(self, o, d, tm, any_hit: bool, counters: bool, refill: bool) -> dict:
        """The structure's own walk over rays ``o + t d``: a dict of Dr.Jit arrays, ``t``,
        ``prim`` (NONE on a miss), ``u``, ``v``, ``capped`` and, with ``counters``, the
        counters (:func:`.walk.results`)."""
        raise NotImplementedError(f"{type(self).__name__} has no walk")

    def _query(self, o, d, tm, any_hit: bool, counters: bool, sort: bool = False,
               refill: bool = False) -> dict:
        if refill and not self.refills:
            raise ValueError(f"refill: only method 'fast' refills its lanes; this structure "
                             f"is {self.method!r}")

        def walk(o, d, tm):
            return self._walk(o, d, tm, any_hit, counters, refill)
        if not sort or dr.width(o) < 2:
            return walk(o, d, tm)
        perm = self.ray_order(o, d)
        r = walk(dr.gather(T.Array3f, o, perm), dr.gather(T.Array3f, d, perm),
                 dr.gather(T.Float, tm, perm))
        out = {}
        for k, v in r.items():
            back = dr.empty(type(v), dr.width(o))
            dr.scatter(back, v, perm)
            out[k] = back
        return out

    def ray_order(self, o, d):
        """A permutation of the rays (evaluated UInt32) that sorts them by direction octant,
        then by the cube pixel of the origin seen from the centre (at most 1024 per face
        side): rays that walk the same frusta in the same direction share SIMD packets.
        Used by ``sort=True``; it cannot run inside a symbolic loop (it evaluates)."""
        from .cube import dominant_face, pixel_of_face
        n = min(self.resolution, 1024)
        q = o - self.center_o
        f = dominant_face(q)
        i, j = pixel_of_face(q, f, n)
        octant = (dr.select(d[0] < 0, 4, 0) + dr.select(d[1] < 0, 2, 0)
                  + dr.select(d[2] < 0, 1, 0))
        key = T.UInt32(octant) * (6 * n * n) + (f * n + j) * n + i
        perm = dr.argsort(key)
        dr.eval(perm)
        return perm

    def __repr__(self):
        s = self.stats
        return (f"Accel(method={self.method!r}, resolution={self.resolution}, "
                f"triangles={s.get('triangles')}, fragments={s.get('fragments')}, "
                f"nodes={s.get('nodes')}, bytes={s.get('bytes')})")


@dataclass(eq=False, repr=False, kw_only=True)
class ABufferAccel(Accel):
    """The paper's cube-map A-Buffer (``method="abuffer"``): fragments pixel-sorted, per pixel
    ``count`` / ``offset`` (``pixels.wlo`` / ``whi`` None); its walk scans each pixel's list
    whole (:func:`.walk.query`)."""
    method = "abuffer"

    def _walk(self, o, d, tm, any_hit, counters, refill):
        return query(self, o, d, tm, any_hit=any_hit, counters=counters)


@dataclass(eq=False, repr=False, kw_only=True)
class PitAccel(Accel):
    """The paper's A-PIT (``method="pit"``): one pseudo-interval tree per pixel (``trees``),
    fragments node-sorted, per-pixel depth bounds ``pixels.wlo`` / ``whi``; its walk
    descends each pixel's tree (:func:`.walk.query`)."""
    method = "pit"
    trees: PitTrees = field()

    def _walk(self, o, d, tm, any_hit, counters, refill):
        return query(self, o, d, tm, any_hit=any_hit, counters=counters)


@dataclass(eq=False, repr=False, kw_only=True)
class FastAccel(Accel):
    """This project's A-PIT beyond the paper (``method="fast"``): the PIT's trees with sorted
    node lists (``lists``), tile occupancy (``occupancy``, None without ``skip``) and the
    direct path's finer per-pixel lists (``pixel_lists``; resolution 0 without them), each
    switched by ``fast`` (:class:`FastOptions`); its walk is :func:`.walk_fast.query_fast`,
    with lane refill on request."""
    method = "fast"
    refills = True
    trees: PitTrees = field()
    lists: NodeLists = field()
    occupancy: Occupancy | None = field()
    fast: FastOptions = field()
    pixel_lists: PixelLists = field()
    #: Packed records (:mod:`.packets`; None without ``fast.packets``).
    packets: Packets | None = None

    def _walk(self, o, d, tm, any_hit, counters, refill):
        return query_fast(self, o, d, tm, any_hit, counters,
                          lanes=refill_lanes(dr.width(o)) if refill else None)

    def intersect_direct(self, origins, directions, tmax=float("inf")):
        """The direct path's closest hits alone (:func:`.walk_fast.query_direct`):
        ``(Hits, left)``, ``left`` the rays whose answer is not final (their hit so far, if
        any, bounds the closest one); no walk is traced."""
        o, d, tm = self._rays(origins, directions, tmax)
        r, left = query_direct(self, o, d, tm)
        prim = dr.select(r["prim"] == NONE, T.Int32(-1), T.Int32(r["prim"]))
        return Hits(r["t"], prim, r["u"], r["v"], r["capped"], {}), left


def _direct_grid(qx, qy, qz, ids, n, fast, pad_uv, pad_w_rel, pad_abs_o, near_o, est,
                 max_bytes):
    """The direct path's fragments at ``direct_factor * N`` pixels per side (the same
    exact, padded fragments as the structure's own, at the finer resolution):
    ``(tri, pixel, wmin, wmax, cover, count, offset, resolution)``, pixel-sorted (``cover``:
    each fragment's coverage mask in its pixel, :func:`.cover.cover_mask`)."""
    nd = int(max(n, min(n * max(int(fast.direct_factor), 1), DIRECT_MAX_RESOLUTION)))
    *pairs, _ = _frag.build_pairs(qx, qy, qz, ids, nd, pad_uv, near_o)
    candidates = int(dr.sum(pairs[5])[0]) if dr.width(pairs[5]) else 0
    need = est + candidates * _frag.BYTES_PER_CANDIDATE + 6 * nd * nd * 8
    if need > max_bytes:
        raise BudgetError(
            f"build(resolution={n}, method='fast'): the direct path's lists at {nd} pixels per "
            f"side ({candidates:,} candidate pairs) need about {_gib(need)}, over the budget "
            f"max_bytes={_gib(max_bytes)}; lower direct_factor or raise max_bytes")
    (tri, pixel, wmin, wmax, *cover), _ = _frag.build_candidates(
        qx, qy, qz, pairs, nd, pad_uv, pad_w_rel, pad_abs_o, want_cover=fast.cover)
    cover = cover[0] if cover else None
    count, offset = _frag.pixel_offsets(pixel, 6 * nd * nd)
    return tri, pixel, wmin, wmax, cover, count, offset, nd


def _with_pixel_lists(frags: FragmentArrays, frag_tri, frag_pixel, wmin, wmax, cover, count,
                      offset, nd, est, max_bytes, sub_lists: bool = True):
    """``frags`` (the node lists) followed by the two pixel lists of
    :class:`.node_lists.PixelLists` (built from the direct grid's pixel-sorted fragments),
    and their offsets and coverage masks."""
    n_old, nf = dr.width(frags.tri), dr.width(frag_tri)
    orders = [pixel_sorted(frag_pixel, wmin), pixel_sorted(frag_pixel, -wmax)]  # A, B
    sub = None
    if cover is not None and nf and sub_lists:
        # Each sub-list entry: two copies of a fragment (A and B order), 12 + 4 + 4 + 16
        # bytes each with its reach and packed record, and the build's temporaries: about
        # 104 bytes.
        sub = build_sub_lists(frag_pixel, cover, orders[0], orders[1], count, offset,
                              max_entries=max(max_bytes - est, 0) // 104)
    nsub = dr.width(sub[0]) if sub is not None else 0
    total = n_old + 2 * nf + 2 * nsub
    out = [dr.zeros(T.UInt32, total), dr.zeros(T.Float, total), dr.zeros(T.Float, total)]
    srcs = [frag_tri, wmin, wmax]
    if cover is not None:
        out.append(dr.full(T.UInt32, ALL_COVER, total))
        srcs.append(cover)
    dst = dr.arange(T.UInt32, n_old)
    for arr, src in zip(out, (frags.tri, frags.wmin, frags.wmax)):
        dr.scatter(arr, src, dst)
    # Opaque offsets: literal sizes would compile new kernels for every scene.
    a, b = dr.opaque(T.UInt32, n_old), dr.opaque(T.UInt32, n_old + nf)
    sa, sb = dr.opaque(T.UInt32, n_old + 2 * nf), dr.opaque(T.UInt32, n_old + 2 * nf + nsub)
    # Each list (part): its base, its entries' fragments, where each entry's list starts
    # (from the base) and whether it is a list B, for the reach
    # (:func:`.node_lists.running_reach`; a node-list entry is a list of its own).
    def pixel_first(order):
        return dr.gather(T.UInt32, offset, dr.gather(T.UInt32, frag_pixel, order))

    parts = [(a, orders[0], pixel_first(orders[0]), False),
             (b, orders[1], pixel_first(orders[1]), True)]
    if sub is not None:
        parts += [(sa, sub[0], sub[4], False), (sb, sub[1], sub[5], True)]
    start, is_b = dr.arange(T.UInt32, total), dr.zeros(T.Bool, total)
    for base, p, first, in_b in parts:
        dst = base + dr.arange(T.UInt32, dr.width(p))
        for arr, src in zip(out, srcs):
            dr.scatter(arr, dr.gather(type(src), src, p), dst)
        dr.scatter(start, base + first, dst)
        dr.scatter(is_b, in_b, dst)
    dr.eval(*out)
    extra = {}
    if sub is not None:
        extra = dict(sub_table=sub[2], crowd=sub[3], sub_a=sa, sub_b=sb)
    longest = int(dr.max(count)[0]) if dr.width(count) else 0
    extra["reach"] = running_reach(out[1], out[2], start, is_b, longest)
    return FragmentArrays(*out[:3]), PixelLists(a, b, count, offset, nd,
                                                out[3] if cover is not None else None,
                                                COVER_PAD, **extra)


def as_rays(origins, directions, tmax):
    """``(o, d, tmax)`` as Dr.Jit arrays from NumPy (R, 3) arrays or Dr.Jit ``Array3f`` and
    a number or an (R,) array; a ValueError names the input whose shape or ray count is
    wrong. Every structure's queries take their rays through this."""
    o = _as_array3f(origins, "origins")
    d = _as_array3f(directions, "directions")
    if dr.width(o) != dr.width(d):
        raise ValueError(f"origins has {dr.width(o)} rays but directions has {dr.width(d)}")
    if isinstance(tmax, (int, float)):
        tm = dr.opaque(T.Float, float(tmax), dr.width(o))
    else:
        tm = T.Float(np.asarray(tmax, dtype=np.float32)) if isinstance(tmax, np.ndarray) else T.Float(tmax)
    return o, d, tm


def _as_array3f(x, name):
    if isinstance(x, np.ndarray) or isinstance(x, (list, tuple)):
        a = np.asarray(x, dtype=np.float32)
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"{name}: expected shape (R, 3), got {a.shape}")
        return T.Array3f(np.ascontiguousarray(a.T))
    return T.Array3f(x)


def _validate(vertices, faces, center, resolution, method):
    if method not in METHODS:
        raise ValueError(f"method={method!r}: expected one of {METHODS}")
    if not isinstance(resolution, (int, np.integer)) or not 1 <= resolution <= MAX_RESOLUTION:
        raise ValueError(f"resolution={resolution!r}: expected an integer in [1, {MAX_RESOLUTION}]")
    v, f = validate_mesh(vertices, faces)
    c = np.asarray(center, dtype=np.float32).reshape(-1)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ValueError(f"center: expected 3 finite numbers, got {np.asarray(center).tolist()}")
    return v, f, c


def validate_mesh(vertices, faces):
    """``(float32 (V, 3) vertices, int64 (F, 3) faces)`` of a triangle mesh, or a
    ValueError naming the input and the limit it breaks (shape, dtype, an index outside the
    vertices, more than 2^31 / 3 - 1 triangles)."""
    v = np.asarray(vertices)
    if v.ndim == 1 and v.size % 3 == 0:
        v = v.reshape(-1, 3)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices: expected shape (V, 3), got {v.shape}")
    f = np.asarray(faces)
    if f.ndim == 1 and f.size % 3 == 0:
        f = f.reshape(-1, 3)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces: expected shape (F, 3), got {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces: expected integer indices, got dtype {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        bad = int(np.nonzero((f < 0).any(1) | (f >= len(v)).any(1))[0][0])
        raise ValueError(f"faces: row {bad} = {f[bad].tolist()} indexes outside [0, {len(v)}) vertices")
    if len(f) >= 2**31 // 3:
        raise ValueError(f"faces: {len(f)} triangles exceed the limit of {2**31 // 3 - 1}")
    return v.astype(np.float32), f.astype(np.int64)


def build(vertices, faces, center, resolution: int = 128, method: str = "pit", *,
          max_bytes: int | None = None, nonfinite: str = "error", pad_uv: float = 2e-5,
          pad_w_rel: float = 1e-5, pad_w_abs_rel: float = 1e-6, near_rel: float = 1e-4,
          fast: FastOptions | None = None) -> Accel:
    """Build the A-Buffer (``method="abuffer"``), A-PIT (``method="pit"``) or ``fast``
    structure: an :class:`ABufferAccel`, :class:`PitAccel` or :class:`FastAccel`.

    :param vertices: float32 (V, 3) world positions.
    :param faces: int (F, 3) vertex indices; ``prim`` in query results is a row of it.
    :param center: the cube's centre ``c`` (the observer), world units.
    :param resolution: N, pixels per cube-face side (6 N^2 frusta in all).
    :param fast: ``method="fast"`` only: :class:`FastOptions` (default: every idea on).
    :param near_rel: triangles reaching within ``near_rel * extent`` of the centre
        (extent: largest vertex distance from it) go to the near list.

    Degenerate (zero-area) triangles can never be hit by the watertight test; they are
    left out and counted in ``stats["degenerate_triangles"]``.

    The phases every method shares (validation, triage, upload, pairs, fragments, the
    per-pixel scan: :func:`_fragment_phases`) run here; then the method's own builder
    (:data:`BUILDERS`) makes its structure from them.
    """
    t_all = time.perf_counter()
    v, f, c = _validate(vertices, faces, center, resolution, method)
    if fast is not None and method != "fast":
        raise ValueError(f"fast={fast!r} applies to method 'fast' only, not {method!r}")
    options = {"fast": FastOptions() if fast is None else fast} if method == "fast" else {}
    max_bytes = default_max_bytes() if max_bytes is None else int(max_bytes)
    sh = _fragment_phases(v, f, c, int(resolution), method, max_bytes, nonfinite, pad_uv,
                          pad_w_rel, pad_w_abs_rel, near_rel)
    sh.t_all = t_all
    if method == "fast" and options["fast"].spatial_order and options["fast"].packets:
        sh.record_order = spatial_order(v, f)
    return BUILDERS[method](sh, **options)


def spatial_order(v, f):
    """A permutation of the rows of ``f`` (int64 array): triangles sorted by the 30-bit
    Morton code of their centroid in the bounding box of all finite centroids (float32,
    ties in input order: the same input gives the same order). Triangles with a non-finite
    centroid go last, in input order. About 25 ms for 100 K triangles (NumPy)."""
    n = len(f)
    cen = v[f[:, 0]] + v[f[:, 1]] + v[f[:, 2]]  # three times the centroid, float32
    ok = np.isfinite(cen).all(axis=1)
    if not ok.any():
        return np.arange(n, dtype=np.int64)
    lo, hi = cen[ok].min(axis=0), cen[ok].max(axis=0)
    scale = np.float32(1023.0) / np.maximum(hi - lo, np.float32(1e-30))
    q = np.zeros((n, 3), np.uint32)
    q[ok] = np.clip((cen[ok] - lo) * scale, 0, 1023).astype(np.uint32)

    def spread(x):  # 10 bits -> every third of 30
        x = (x | (x << 16)) & 0x030000FF
        x = (x | (x << 8)) & 0x0300F00F
        x = (x | (x << 4)) & 0x030C30C3
        return (x | (x << 2)) & 0x09249249

    key = (spread(q[:, 0]) | (spread(q[:, 1]) << 1) | (spread(q[:, 2]) << 2)).astype(np.uint64)
    key[~ok] = 1 << 30
    # (the row in the low bits: unique keys, so any sort gives the stable order)
    return np.argsort((key << np.uint64(32)) | np.arange(n, dtype=np.uint64)).astype(np.int64)


@dataclass
class _Shared:
    """What the shared phases of :func:`build` hand to a method's builder: the resolution
    ``n`` (``npix`` pixels), the triangle count ``nt``, the centre ``c``, the budget
    ``max_bytes`` and its estimate so far ``est``, the padding and near-list parameters
    (``pad_abs_o``, ``near_o`` opaque), the triangles (world ``px, py, pz``; centred ``qx, qy,
    qz``, which a builder drops when done with them; ``ids``, the usable ones), the near list,
    the pixel-sorted fragments ``frag_*`` / ``wmin`` / ``wmax`` with the per-pixel ``count`` /
    ``offset``, the statistics and phase times so far."""
    n: int
    npix: int
    nt: int
    c: object
    max_bytes: int
    est: int
    pad_uv: float
    pad_w_rel: float
    pad_abs_o: object
    near_o: object
    near_radius: float
    px: object
    py: object
    pz: object
    qx: object
    qy: object
    qz: object
    ids: object
    near_tris: object
    near_count: int
    frag_tri: object
    frag_pixel: object
    wmin: object
    wmax: object
    count: object
    offset: object
    nfrag: int
    stats: dict
    phases: dict
    t_all: float = 0.0
    #: ``fast`` with ``spatial_order``: the order of the packed triangle records (int64
    #: NumPy: slot k holds triangle ``record_order[k]``).
    record_order: object = None

    def drop_centred(self):
        """The centred triangle coordinates are no longer needed."""
        self.qx = self.qy = self.qz = None

    def timed(self, name, fn, *args):
        """``fn(*args)``, its time (to the end of its kernels) recorded as phase ``name``."""
        t0 = time.perf_counter()
        out = fn(*args)
        dr.sync_thread()
        self.phases[name] = (time.perf_counter() - t0) * 1e3
        return out

    def finish(self, cls, frags: FragmentArrays, pixels: PixelArrays, nbytes: int, **groups):
        """The structure ``cls`` from the method's ``frags``, ``pixels`` and further
        ``groups``, with the shared groups, its byte count (``nbytes`` plus the triangles and
        the near list) and the total build time."""
        # Dr.Jit refuses a gather from an empty array even in masked-off lanes: an empty
        # scene (or one with no fragments) gets one entry that no pixel or near list refers to.
        def nonempty(a, fill):
            return dr.full(type(a), fill, 1) if dr.width(a) == 0 else a

        c = self.c
        stats = self.stats
        stats["bytes"] = int(nbytes + self.nt * 36 + self.near_count * 4)
        self.phases["total"] = (time.perf_counter() - self.t_all) * 1e3
        stats["build_ms"] = self.phases
        return cls(
            resolution=self.n, center=tuple(float(x) for x in c),
            center_o=T.Array3f(*(dr.opaque(T.Float, float(x)) for x in c)),
            pad_w_rel=self.pad_w_rel, pad_w_abs=self.pad_abs_o,
            tris=TriangleArrays(nonempty(self.px, 0.0), nonempty(self.py, 0.0),
                                nonempty(self.pz, 0.0)),
            near=NearList(self.near_tris, self.near_count, dr.opaque(T.UInt32, self.near_count),
                          self.near_o, dr.opaque(T.Float, self.near_radius * BALL_FRACTION)),
            frags=FragmentArrays(nonempty(frags.tri, 0), nonempty(frags.wmin, float("inf")),
                                 nonempty(frags.wmax, -float("inf"))),
            pixels=pixels, stats=stats, **groups)


def _fragment_phases(v, f, c, n, method, max_bytes, nonfinite, pad_uv, pad_w_rel,
                     pad_w_abs_rel, near_rel) -> _Shared:
    """The phases every method shares: input triage (explicit, counted), upload, the
    (triangle, face) pairs and near list, the exact clipped fragments sorted by pixel, and
    the per-pixel scan."""
    phases = {}
    nt = len(f)
    npix = 6 * n * n

    # --- input triage (explicit, counted) ---
    t0 = time.perf_counter()
    tri = v[f] if nt else np.zeros((0, 3, 3), np.float32)  # (F, 3 corners, 3)
    finite = np.isfinite(tri).all(axis=(1, 2))
    n_nonfinite = int((~finite).sum())
    if n_nonfinite and nonfinite == "error":
        first = int(np.nonzero(~finite)[0][0])
        raise ValueError(
            f"vertices: {n_nonfinite} triangle(s) have a NaN or infinite vertex (first: face "
            f"{first} = {f[first].tolist()}); fix the mesh or pass nonfinite='exclude' to leave "
            f"them out (they are then counted in stats['nonfinite_triangles'])")
    if nonfinite not in ("error", "exclude"):
        raise ValueError(f"nonfinite={nonfinite!r}: expected 'error' or 'exclude'")
    tri = np.where(finite[:, None, None], tri, 0.0).astype(np.float32)
    e1 = tri[:, 1].astype(np.float64) - tri[:, 0]
    e2 = tri[:, 2].astype(np.float64) - tri[:, 0]
    degenerate = finite & ~np.any(np.cross(e1, e2) != 0, axis=1)
    usable = finite & ~degenerate
    q = (tri - c).astype(np.float32)  # float32, as the walk computes o - c
    extent = float(np.abs(q[usable]).max() * np.sqrt(3.0)) if usable.any() else 1.0
    extent = extent if extent > 0 else 1.0
    near_radius = float(near_rel * extent)
    pad_w_abs = float(pad_w_abs_rel * extent)

    est0 = nt * (6 * _frag.BYTES_PER_PAIR + 80) + npix * 16
    if est0 > max_bytes:
        raise BudgetError(
            f"build(resolution={n}, {nt} triangles): the per-pixel arrays and triangle pairs "
            f"alone need about {_gib(est0)}, over the budget max_bytes={_gib(max_bytes)}")

    flat = tri.reshape(-1, 3)
    px, py, pz = (T.Float(np.ascontiguousarray(flat[:, k])) for k in range(3))
    qf = q.reshape(-1, 3)
    qx, qy, qz = (T.Float(np.ascontiguousarray(qf[:, k])) for k in range(3))
    ids = T.UInt32(np.nonzero(usable)[0].astype(np.uint32))
    dr.eval(px, py, pz, qx, qy, qz, ids)
    dr.sync_thread()
    phases["upload"] = (time.perf_counter() - t0) * 1e3

    # --- 1. pairs: (triangle, face) -> candidate pixel rectangles, near list ---
    t0 = time.perf_counter()
    # Scene-dependent scalars enter kernels as opaque values, not literals, so the
    # compiled kernels are reused by the next build (a new scene compiles nothing).
    near_o = dr.opaque(T.Float, near_radius)
    pad_abs_o = dr.opaque(T.Float, pad_w_abs)
    *pairs, near_mask = _frag.build_pairs(qx, qy, qz, ids, n, pad_uv, near_o)
    near = dr.compress(near_mask)
    near_tris = dr.gather(T.UInt32, ids, near) if dr.width(near) else dr.zeros(T.UInt32, 1)
    near_count = int(dr.width(near))
    candidates = int(dr.sum(pairs[5])[0]) if dr.width(pairs[5]) else 0
    dr.sync_thread()
    phases["pairs"] = (time.perf_counter() - t0) * 1e3

    est = est0 + candidates * _frag.BYTES_PER_CANDIDATE
    if est > max_bytes:
        raise BudgetError(
            f"build(resolution={n}, {nt} triangles): {candidates:,} candidate (triangle, pixel) "
            f"pairs need about {_gib(est)}, over the budget max_bytes={_gib(max_bytes)}; lower "
            f"the resolution or raise max_bytes")
    if candidates >= 2**32 - 1:
        raise BudgetError(f"build(resolution={n}): {candidates:,} candidate pairs exceed 2^32-1")

    # --- 2+3. candidates -> exact clipped fragments, sorted by pixel ---
    t0 = time.perf_counter()
    (frag_tri, frag_pixel, wmin, wmax), _ = _frag.build_candidates(
        qx, qy, qz, pairs, n, pad_uv, pad_w_rel, pad_abs_o)
    dr.sync_thread()
    phases["fragments"] = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    count, offset = _frag.pixel_offsets(frag_pixel, npix)
    dr.sync_thread()
    phases["scan"] = (time.perf_counter() - t0) * 1e3
    nfrag = int(dr.width(frag_tri))
    stats = dict(method=method, resolution=n, triangles=nt, candidates=candidates,
                 fragments=nfrag, near_triangles=near_count,
                 degenerate_triangles=int(degenerate.sum()), nonfinite_triangles=n_nonfinite,
                 empty_pixels=int(dr.count(count == 0)[0]) if npix else 0, pixels=npix,
                 max_fragments_per_pixel=int(dr.max(count)[0]) if npix else 0,
                 near_radius=near_radius, ball_radius=near_radius * BALL_FRACTION,
                 backend=backend())
    return _Shared(n=n, npix=npix, nt=nt, c=c, max_bytes=max_bytes, est=est, pad_uv=pad_uv,
                   pad_w_rel=pad_w_rel, pad_abs_o=pad_abs_o, near_o=near_o,
                   near_radius=near_radius, px=px, py=py, pz=pz, qx=qx, qy=qy, qz=qz, ids=ids,
                   near_tris=near_tris, near_count=near_count, frag_tri=frag_tri,
                   frag_pixel=frag_pixel, wmin=wmin, wmax=wmax, count=count, offset=offset,
                   nfrag=nfrag, stats=stats, phases=phases)


def _build_abuffer(sh: _Shared) -> ABufferAccel:
    """The A-Buffer: the shared pixel-sorted fragments as they are."""
    sh.drop_centred()
    sh.stats.update(nodes=0, max_height=0, mean_height=0.0)
    return sh.finish(ABufferAccel, FragmentArrays(sh.frag_tri, sh.wmin, sh.wmax),
                     PixelArrays(sh.count, sh.offset), sh.nfrag * 12 + sh.npix * 8)


def _trees(sh: _Shared, sorted_lists: bool):
    """``pit`` and ``fast``: every pixel's PIT over the shared fragments, the fragments in
    node order (``sorted_lists``: as the two sorted node lists, :mod:`.node_lists`) and the
    per-pixel arrays with depth bounds: ``(trees, frags, pixels, lists or None)``."""
    tr = build_pit(sh.frag_pixel, sh.wmin, sh.wmax, sh.count, sh.offset, sh.npix)
    o = tr.order
    lists = None
    if sorted_lists:
        lists = build_node_lists(sh.frag_tri, sh.wmin, sh.wmax, o, tr.node_of, tr.frag_begin)
        frags = FragmentArrays(lists.frag_tri, lists.frag_wmin, lists.frag_wmax)
    else:
        frags = FragmentArrays(dr.gather(T.UInt32, sh.frag_tri, o), dr.gather(T.Float, sh.wmin, o),
                               dr.gather(T.Float, sh.wmax, o))
    # The node-sorted arrays are pixel-contiguous too (trees.py), so the A-Buffer's
    # per-pixel ranges also index them: the walk scans small pixels as lists.
    # Per-pixel depth bounds (an addition to the paper): the walk skips a pixel's
    # tree when the ray's depth interval there misses [wlo, whi].
    wlo = dr.full(T.Float, float("inf"), sh.npix)
    whi = dr.full(T.Float, -float("inf"), sh.npix)
    if sh.nfrag:
        dr.scatter_reduce(dr.ReduceOp.Min, wlo, sh.wmin, sh.frag_pixel)
        dr.scatter_reduce(dr.ReduceOp.Max, whi, sh.wmax, sh.frag_pixel)
    dr.eval(wlo, whi, frags.tri, frags.wmin, frags.wmax)
    return tr, frags, PixelArrays(sh.count, sh.offset, wlo, whi), lists


def _tree_stats(sh: _Shared, tr) -> int:
    """The trees' statistics (nodes, tree heights) into ``sh.stats``; returns the node count."""
    nnodes = int(dr.count(tr.frag_count > 0)[0]) if sh.nfrag else 0
    # Per-pixel tree height = 1 + deepest node of the pixel.
    heights = dr.zeros(T.UInt32, sh.npix)
    if nnodes:
        node_pixel = dr.gather(T.UInt32, sh.frag_pixel, dr.gather(T.UInt32, tr.order, tr.frag_begin))
        dr.scatter_reduce(dr.ReduceOp.Max, heights, tr.depth + 1, node_pixel, tr.frag_count > 0)
    nonempty = sh.npix - sh.stats["empty_pixels"]
    sh.stats.update(nodes=nnodes, max_height=int(dr.max(heights)[0]) if nnodes else 0,
                    mean_height=float(dr.sum(T.Float(heights))[0]) / nonempty if nonempty else 0.0,
                    insertion_order="increasing triangle index within each pixel")
    return nnodes


def _build_pit(sh: _Shared) -> PitAccel:
    """The A-PIT: the trees, fragments in node order."""
    sh.drop_centred()
    tr, frags, pixels, _ = sh.timed("trees", _trees, sh, False)
    nnodes = _tree_stats(sh, tr)
    nbytes = sh.nfrag * 12 + sh.npix * 12 + nnodes * 24
    return sh.finish(PitAccel, frags, pixels, nbytes, trees=tr)


def _build_fast(sh: _Shared, fast: FastOptions) -> FastAccel:
    """``fast``: the direct path's finer lists (``fast.direct``), the trees with sorted node
    lists (``fast.sorted_lists``; else node order, lists without a second half) and the tile
    occupancy (``fast.skip``)."""
    direct_grid = None
    if fast.direct and sh.nfrag:
        direct_grid = sh.timed("direct_lists", _direct_grid, sh.qx, sh.qy, sh.qz, sh.ids, sh.n,
                               fast, sh.pad_uv, sh.pad_w_rel, sh.pad_abs_o, sh.near_o, sh.est,
                               sh.max_bytes)
    sh.drop_centred()
    tr, frags, pixels, lists = sh.timed("trees", _trees, sh, fast.sorted_lists)
    if lists is None:
        lists = NodeLists(frags.tri, frags.wmin, frags.wmax, dr.opaque(T.UInt32, 0))
    if direct_grid is not None:
        frags, pixel_lists = _with_pixel_lists(frags, *direct_grid, sh.est, sh.max_bytes,
                                               fast.sub_lists)
    else:
        z = dr.opaque(T.UInt32, 0)
        pixel_lists = PixelLists(z, z, dr.zeros(T.UInt32, 1), dr.zeros(T.UInt32, 1), 0)
    lists.frag_tri, lists.frag_wmin, lists.frag_wmax = frags.tri, frags.wmin, frags.wmax
    occupancy, occ_bytes = None, 0
    if fast.skip:
        occupancy = sh.timed("occupancy", build_occupancy, sh.frag_pixel, sh.wmin, sh.wmax, sh.n)
        occ_bytes = occupancy.nbytes
    nnodes = _tree_stats(sh, tr)
    nbytes = sh.nfrag * 12 + sh.npix * 12 + nnodes * 24 + occ_bytes
    nbytes += sh.nfrag * 12 if fast.sorted_lists else 0
    if direct_grid is not None:
        nd = pixel_lists.resolution
        nbytes += dr.width(direct_grid[0]) * 24 + 6 * nd * nd * 8
        nbytes += dr.width(pixel_lists.cover) * 4 if pixel_lists.cover is not None else 0
        nbytes += dr.width(pixel_lists.reach) * 4 if pixel_lists.reach is not None else 0
        if pixel_lists.sub_table is not None:
            nbytes += dr.width(pixel_lists.sub_table) * 4 + dr.width(pixel_lists.crowd) * 4
            sh.stats["crowded_pixels"] = dr.width(pixel_lists.sub_table) // (2 * SUB_SLOTS)
        sh.stats["direct_resolution"] = nd
        sh.stats["direct_fragments"] = int(dr.width(direct_grid[0]))
    sh.stats.update(fast=dict(skip=fast.skip, sorted_lists=fast.sorted_lists,
                              direct=fast.direct,
                              levels=occupancy.top + 1 if fast.skip else 1))
    acc = sh.finish(FastAccel, frags, pixels, nbytes, trees=tr, lists=lists,
                    occupancy=occupancy, fast=fast, pixel_lists=pixel_lists)
    acc.stats["fast"]["packets"] = fast.packets
    if fast.packets:
        # From the final arrays (after the empty-scene padding): copies, never written after.
        t0 = time.perf_counter()
        acc.packets = build_packets(acc.tris, acc.frags, acc.trees, pixel_lists,
                                    sh.record_order, acc.near)
        dr.sync_thread()
        ms = (time.perf_counter() - t0) * 1e3
        acc.stats["build_ms"]["packets"] = ms
        acc.stats["build_ms"]["total"] += ms
        acc.stats["bytes"] += acc.packets.nbytes
    return acc


#: One builder per method: ``builder(shared phases' output, **options) -> its structure``.
BUILDERS = {"abuffer": _build_abuffer, "pit": _build_pit, "fast": _build_fast}
