"""Ray queries of the ``fast`` method: the A-PIT walk with empty-space skipping over
pixel tiles and early-exit node lists (this project's structure beyond the paper).

The same exact answer as :mod:`.walk` (closest hit in ``(0, tmax)``, or any hit), in fewer
loop steps. One flat symbolic loop; each iteration a lane may:

1. **Move or descend** (when it has nothing left to examine). At tile level ``lvl`` the
   lane looks at the tile of ``2^lvl x 2^lvl`` pixels holding its pixel: the ray's depth
   range over its stretch ``[t_in, t_exit)`` inside the tile (``t_exit`` from the tile's
   four border planes, the same planes as its border pixels') against the tile's depth-
   slice mask (:mod:`.occupancy`). No common slice: the ray leaps to ``t_exit``, into the
   neighbouring pixel across the exit plane, and climbs one level (``lvl + 1``, at most the
   whole face). A common slice at ``lvl > 0``: it descends one level, same place. At level 0
   the pixel is entered: its tree root is loaded, and when the pixel is done the ray leaves
   it across its exit plane and climbs to level 1. (Hierarchical "Hi-Z" traversal, here on
   the cube's frusta.)
2. **One move of the pixel's tree walk** (the PIT's stackless pre-order walk,
   :func:`.tree_walk.tree_move`, the same move as ``pit``'s). On arriving
   at a node it picks that node's list (:mod:`.node_lists`): by ``wmin`` ascending when the
   ray's depth range lies below the node's discriminant, by ``wmax`` descending when above,
   and either when it straddles it.
3. **Examine one fragment**: it is a candidate when its depth interval overlaps the ray's;
   the first fragment past the sorted list's stop rule ends the node's scan.
4. **Test the candidate triangle** (watertight, :mod:`.triangle`).

Why skipping is exact: a skipped tile has no fragment whose (padded) depth interval meets
the ray's depth range there, and every triangle the ray can hit inside the tile's frusta
has a fragment in some pixel of the tile whose interval holds the hit's depth. Where the
ray leaves a tile at a corner, the neighbour is chosen from the exit point; rounding there
puts the ray at most float32 error away from the pixel's border, inside its padding (the
same argument as :mod:`.walk`'s face crossing). The near list and the centre ball are
handled exactly as in :mod:`.walk` (:func:`.walk.start`); so are leaving a tile or pixel
(:func:`.walk.leave`: finish, centre-ball jump, step cap), the face crossing, the candidate
test and the results.

Options (``Accel.fast``, a :class:`~apit_drjit.accel.FastOptions` given as
``build(..., method="fast", fast=FastOptions(...))``) switch each idea off for measurement:
without ``skip`` the walk moves pixel by pixel and uses the pixel's exact depth bounds, as
``pit`` does; without ``sorted_lists`` each node's fragments are scanned whole, as ``pit``
does; without ``direct`` every ray is walked; without ``packets`` every value is read by a
gather of its own (:mod:`.packets`).

The direct path (``direct``, :func:`direct_first`): a ray whose whole remaining stretch lies
inside one pixel of the structure's direct grid (:class:`.node_lists.PixelLists`) at its
start, and reaches its own end there (``tmax``, or the rest lies beyond the centre ball): a
ray from the centre (a camera ray) or one aimed at it (a shadow ray in a light-centred
structure). Before the walk, in a loop of its own, each such ray scans that pixel's
fragments sorted by depth, with the node lists' stop rules: closest hit nearest-first along
the ray (A when depth grows along it, B when it falls), any hit by the list whose stop rule
leaves fewer. No other frustum can hold a hit, and every fragment overlapping the ray's
depth range is examined, so the answer is the walk's. Its pixel march (``march``): every
other ray inside its first pixel scans that pixel's list for its stretch there, then the
lists of the pixels it enters next across the planes it leaves by, up to
:data:`MARCH_PIXELS`, and is walked from where its march ends if its answer is not final by
then (lane refill resumes it there, :func:`_resume`). The other rays are walked. (A scan of
the same kind for the last pixel a walked ray enters was measured and removed: it cost the
walk's every step more than it saved, 2026-12-18, ``reports/bench_fast.md``.)

State: the loop carries a :class:`FastState`, built of named parts that the branches take
and give back whole: a :class:`Place` (where the lane is, :class:`.walk.Position` and the
tile level: what leaving a tile or pixel, the walk's ``move``, changes) inside a
:class:`Cursor` (section 1's state, the walk's ``advance``: the place, the
:class:`.walk.Examined` pixel and its scan), with the :class:`.walk.Candidate` (candidate
and best hit) and the counters beside it; the tile a lane leaves is a :class:`TileExit`. The
parts from :mod:`.walk` are those of its own :class:`.walk.WalkState`.

Lane refill (``query_fast(..., lanes=...)``, :func:`_refill`; ``Accel.intersect(...,
refill=True)``) runs the same loop with lanes that take the next ray of a shared queue when
theirs is done, for evaluated ray batches.

Counters: ``frusta`` (the first frustum, then one per move: tiles leapt and pixels left;
a camera ray that stays in its pixel counts 1, as in :mod:`.walk`), ``nodes``,
``fragments`` (examined), ``tests``, and ``iterations`` (loop iterations the ray was active
in: what the time follows); per phase, ``advances`` (iterations in section 1), ``tree_steps``
(section 2) and ``direct_steps`` (iterations of the direct path's loop, before the walk's):
with the packet width (:func:`.variant.packet_width`) they give the active-lane fraction of
each phase (``experiments/profile_fast.py``).
"""
from __future__ import annotations

from dataclasses import dataclass, fields, is_dataclass
from typing import NamedTuple

import drjit as dr

from .cube import (dominant_face, pixel_bounds, pixel_index_1d, pixel_of_face,
                   pixel_planes, to_face)
from .occupancy import wanted_bits
from .cover import cover_mask
from .node_lists import NONE32, SUB_LIST_MIN, SUB_SLOTS
from .packets import CROWDED, fragment, fragment_cover, pixel_record
from .variant import types
from .triangle import ray_setup
from .tree_walk import FROM_PARENT, tree_move
from .walk import (INF, NONE, Candidate, Counters, Examined, Position, Start, cross_face,
                   depth_interval, examine_candidate, frustum_exit, if_, leave, results, start)

T = types()
#: Node-list scan modes: every fragment through the depth filter; stop at the first
#: ``wmin > hi`` (list A); stop at the first ``wmax < lo`` (list B).
SCAN_ALL, SCAN_BELOW, SCAN_ABOVE = 0, 1, 2


@dataclass
class FastCounters(Counters):
    """:class:`.walk.Counters` and ``iterations``, the loop iterations the ray was active in
    (``FastCounters.zero``: ``frusta`` 1, the others 0); per phase (issue 15's per-phase
    counters), ``advances``: iterations in which the lane took section 1 (move / descend /
    enter), ``tree_steps``: section 2 (a tree move), ``direct_steps``: iterations of the
    direct path's own loop (:func:`direct_first`, before the walk's; part of
    ``iterations``). Fragment reads and triangle tests per phase are ``fragments`` and
    ``tests``."""
    iterations: object
    advances: object
    tree_steps: object
    direct_steps: object


@dataclass
class Place(Position):
    """Where a lane is and how far it has come: what leaving a tile or pixel changes (the
    walk's ``move``): a :class:`.walk.Position` (``t_in``: where the ray entered its current
    tile or pixel) and the tile level ``lvl``."""
    lvl: object


@dataclass
class Cursor(Place, Examined):
    """Section 1's state (the walk's ``advance``: move, descend or enter a pixel): a
    :class:`Place` and the :class:`.walk.Examined` pixel, valid where ``loaded`` (the pixel
    ``(i, j)`` is being examined, over ``[t_in, t_out)``, leaving across plane ``m_out``),
    its fragment scan's stop rule ``mode``."""
    loaded: object
    mode: object


@dataclass
class FastState(Cursor, Candidate):
    """The walk's loop state, one lane per ray: a :class:`Cursor`, a :class:`.walk.Candidate`
    (the triangle waiting for its test ``cand``, the best hit ``best_*``) and the counters."""
    counters: FastCounters | None = None


class TileExit(NamedTuple):
    """The tile ``[a_i, b_i) x [a_j, b_j)`` a lane leaves, at ``t_exit`` across plane ``m``."""
    a_i: object
    b_i: object
    a_j: object
    b_j: object
    t_exit: object
    m: object


def _part(cls, src, **values):
    """A ``cls`` (a state dataclass) of ``src``'s fields of the same names, ``values``
    replacing some."""
    return cls(**{f.name: values[f.name] if f.name in values else getattr(src, f.name)
                  for f in fields(cls)})


def query_fast(data, o, d, tmax, any_hit: bool, counters: bool, lanes: int | None = None):
    """As :func:`.walk.query`, for a :class:`~apit_drjit.accel.FastAccel`;
    with ``counters`` also ``iterations``.

    ``lanes``: None traces one ray per lane (the form that can sit inside a symbolic loop).
    An int runs ``lanes`` lanes that take rays from a shared queue (:func:`_refill`): a lane
    whose ray is done writes its answer and starts the next ray at once, so SIMD packets stay
    full instead of idling behind their slowest ray. The same answers; the rays must be
    evaluated arrays (not inside a symbolic loop).
    """
    n = data.resolution
    opts = data.fast
    skip = opts.skip
    sorted_lists = opts.sorted_lists
    # The direct path needs its grid (a structure without fragments has none).
    direct = opts.direct and data.pixel_lists is not None and data.pixel_lists.resolution > 0
    top = data.occupancy.top if skip else 0
    cap = 12 * n + 16
    half = data.lists.half
    packed = getattr(data, "packets", None)

    def initial(st):
        """The walk's state at the start of each ray of ``st``."""
        width = dr.width(st.best_t)
        f = dominant_face(st.q_start)
        i, j = pixel_of_face(st.q_start, f, n)
        x0, y0, z0 = to_face(st.q0, f)
        xd, yd, zd = to_face(st.d, f)
        return FastState(
            active=st.active, f=f, i=i, j=j, lvl=dr.zeros(T.UInt32, width), t_in=T.Float(st.t_start),
            x0=x0, y0=y0, z0=z0, xd=xd, yd=yd, zd=zd, loaded=dr.zeros(T.Bool, width),
            t_out=dr.zeros(T.Float, width), m_out=dr.zeros(T.UInt32, width),
            node=dr.full(T.Int32, -1, width), from_=dr.zeros(T.UInt32, width),
            fcur=dr.zeros(T.UInt32, width), fend=dr.zeros(T.UInt32, width),
            mode=dr.zeros(T.UInt32, width), cand=dr.full(T.UInt32, NONE, width),
            best_t=st.best_t, best_prim=st.best_prim, best_u=st.best_u, best_v=st.best_v,
            pending_jump=st.pending_jump, steps=dr.zeros(T.UInt32, width),
            capped=dr.zeros(T.Bool, width),
            counters=FastCounters.zero(width) if counters else None)

    def make_body(st):
        """One iteration of the walk's loop for the rays ``st``."""
        rs, tb0, tb1 = st.rs, st.tb0, st.tb1

        def tile_bounds(idx, lvl):
            """Pixel range ``[a, b)`` of the tile of level ``lvl`` holding pixel ``idx``."""
            a = (idx >> lvl) << lvl
            b = dr.minimum(a + (T.UInt32(1) << lvl), n)
            return a, b

        def move(p: Place, c0, ex: TileExit, best_t):
            """Leave the tile ``[a_i, b_i) x [a_j, b_j)`` at ``t_exit`` across plane ``m``
            (``ex``): stop, or enter the neighbouring pixel (or jump the centre ball) and
            climb one level; ``c0``, the frusta counter, counts the move. Returns ``(p, c0)``."""
            a_i, b_i, a_j, b_j, t_exit, m = ex
            f, i, j, lvl, t_in = p.f, p.i, p.j, p.lvl, p.t_in
            x0, y0, z0, xd, yd, zd = p.x0, p.y0, p.z0, p.xd, p.yd, p.zd
            jump, t_next, go, active, capped = leave(st, t_exit, m, p.active, best_t,
                                                     p.pending_jump, p.steps, p.capped, cap)
            # The exit point in face coordinates gives the pixel along the exit border.
            z_e = dr.fma(t_exit, zd, z0)
            inv = dr.rcp(z_e)
            pu = dr.clip(pixel_index_1d(dr.fma(t_exit, xd, x0) * inv, n), a_i, b_i - 1)
            pv = dr.clip(pixel_index_1d(dr.fma(t_exit, yd, y0) * inv, n), a_j, b_j - 1)
            # a_i - 1 wraps to 2^32 - 1 at the face border: ``inner`` tests it before use.
            inner = ~jump & dr.select(m == 0, a_i > 0, dr.select(m == 1, b_i < n,
                                                              dr.select(m == 2, a_j > 0, b_j < n)))
            ni = dr.select(m == 0, a_i - 1, dr.select(m == 1, b_i, pu))
            nj = dr.select(m == 2, a_j - 1, dr.select(m == 3, b_j, pv))
            i = dr.select(go & inner, ni, i)
            j = dr.select(go & inner, nj, j)

            f, i, j, x0, y0, z0, xd, yd, zd = cross_face(st, n, go & ~inner, m, jump, t_exit,
                                                         f, i, j, x0, y0, z0, xd, yd, zd)
            moved = Place(active=active, f=f, i=i, j=j,
                          lvl=dr.select(go, dr.select(jump, 0, dr.minimum(lvl + 1, top)), lvl),
                          t_in=dr.select(go, t_next, t_in), x0=x0, y0=y0, z0=z0, xd=xd, yd=yd,
                          zd=zd, pending_jump=p.pending_jump & ~(go & jump),
                          steps=p.steps + dr.select(go, 1, 0), capped=capped)
            return moved, c0 + dr.select(go, 1, 0)

        def advance(cur: Cursor, c0, best_t):
            """Section 1, for the lanes with nothing left to examine (a real branch: packets
            whose lanes are all busy skip it): ``(cur, c0)`` after it, ``c0`` the frusta
            counter."""
            loaded, t_out, m_out = cur.loaded, cur.t_out, cur.m_out
            node, from_, fcur, fend, mode = cur.node, cur.from_, cur.fcur, cur.fend, cur.mode
            leaving = T.Bool(loaded)
            look = ~loaded
            lvl = dr.select(leaving, 0, cur.lvl)
            f, i, j, t_in = cur.f, cur.i, cur.j, cur.t_in
            x0, y0, z0, xd, yd, zd = cur.x0, cur.y0, cur.z0, cur.xd, cur.yd, cur.zd
            a_i, b_i = tile_bounds(i, lvl)
            a_j, b_j = tile_bounds(j, lvl)
            u0, _ = pixel_bounds(a_i, n)
            _, u1 = pixel_bounds(b_i - 1, n)
            v0, _ = pixel_bounds(a_j, n)
            _, v1 = pixel_bounds(b_j - 1, n)
            t_exit, m = frustum_exit(u0, u1, v0, v1, t_in, x0, y0, z0, xd, yd, zd)
            t_exit = dr.select(leaving, t_out, t_exit)
            m = dr.select(leaving, m_out, m)
            pixel = (f * n + j) * n + i
            lo, hi = depth_interval(data, t_in, t_exit, best_t, z0, zd)
            if skip:
                occ = data.occupancy
                m_l = (T.UInt32(n - 1) >> lvl) + 1
                tile = (dr.gather(T.UInt32, occ.level_offset, lvl, look)
                        + (f * m_l + (j >> lvl)) * m_l + (i >> lvl))
                tlo = dr.gather(T.Float, occ.lo, tile, look)
                thi = dr.gather(T.Float, occ.hi, tile, look)
                bits = dr.gather(T.UInt32, occ.masks, tile, look)
                empty = look & ((tlo > hi) | (thi < lo) | ((bits & wanted_bits(lo, hi, tlo, thi)) == 0))
            else:
                plo = dr.gather(T.Float, data.pixels.wlo, pixel, look)
                phi = dr.gather(T.Float, data.pixels.whi, pixel, look)
                empty = look & ((plo > hi) | (phi < lo))
            descend = look & ~empty & (lvl > 0)
            enter = look & ~empty & (lvl == 0)
            moving = leaving | empty
            ex = TileExit(a_i, b_i, a_j, b_j, t_exit, m)
            p, c0 = if_(moving, lambda p, c0: move(p, c0, ex, best_t), _part(Place, cur, lvl=lvl),
                        c0)
            f, i, j, lvl, t_in = p.f, p.i, p.j, p.lvl, p.t_in
            x0, y0, z0, xd, yd, zd = p.x0, p.y0, p.z0, p.xd, p.yd, p.zd
            pending_jump = p.pending_jump
            lvl = dr.select(descend, lvl - 1, lvl)
            loaded = dr.select(leaving, False, dr.select(enter, True, loaded))
            t_out = dr.select(enter, t_exit, t_out)
            m_out = dr.select(enter, m, m_out)
            node = dr.select(enter, dr.gather(T.Int32, data.trees.entry, pixel, enter), node)
            from_ = dr.select(enter, T.UInt32(FROM_PARENT), from_)
            return _part(Cursor, p, lvl=lvl, loaded=loaded, t_out=t_out, m_out=m_out, node=node,
                         from_=from_, fcur=fcur, fend=fend, mode=mode), c0

        def tree_step(node, from_, fcur, fend, mode, lo, hi, c1):
            """One move of the pixel's tree walk (:func:`.tree_walk.tree_move`); on arrival
            at a node, its list and stop rule."""
            mv = tree_move(data.trees, node, from_, lo, hi, packed)
            b0 = mv.begin
            if sorted_lists:
                above = lo > mv.disc
                below = hi < mv.disc
                b0 = dr.select(above, b0 + half, b0)
                mode = dr.select(mv.arrive, dr.select(below, T.UInt32(SCAN_BELOW),
                                                      dr.select(above, T.UInt32(SCAN_ABOVE),
                                                                T.UInt32(SCAN_ALL))), mode)
            fcur = dr.select(mv.arrive, b0, fcur)
            fend = dr.select(mv.arrive, b0 + mv.count, fend)
            c1 = c1 + dr.select(mv.arrive, 1, 0)
            return mv.node, mv.from_, fcur, fend, mode, lo, hi, c1

        def body(s: FastState):
            if counters:
                s.counters.iterations = s.counters.iterations + dr.select(s.active, 1, 0)
            c0 = s.counters.frusta if counters else T.UInt32(0)
            c1 = s.counters.nodes if counters else T.UInt32(0)

            # --- 1. Move, descend or enter a pixel ---
            idle = s.active & (s.cand == NONE) & (s.fcur >= s.fend) & (s.node < 0)
            best_t = s.best_t
            cur, c0 = if_(idle, lambda c, c0: advance(c, c0, best_t), _part(Cursor, s), c0)
            for fld in fields(Cursor):
                setattr(s, fld.name, getattr(cur, fld.name))
            lo, hi = depth_interval(data, s.t_in, s.t_out, s.best_t, s.z0, s.zd)

            # --- 2. One move of the pixel's tree walk ---
            tstep = s.active & (s.cand == NONE) & (s.fcur >= s.fend) & (s.node >= 0)
            s.node, s.from_, s.fcur, s.fend, s.mode, _, _, c1 = if_(
                tstep, tree_step, s.node, s.from_, s.fcur, s.fend, s.mode, lo, hi, c1)

            # --- 3. Examine one fragment ---
            has = s.active & (s.cand == NONE) & (s.fcur < s.fend)
            wlo, whi, ftri = _fragment(data, s.fcur, has)
            overlap = has & (wlo <= hi) & (whi >= lo)
            if sorted_lists:
                stop = has & (((s.mode == SCAN_BELOW) & (wlo > hi)) | ((s.mode == SCAN_ABOVE) & (whi < lo)))
            else:
                stop = T.Bool(False)
            s.cand = dr.select(overlap, ftri(overlap), s.cand)
            s.fcur = dr.select(stop, s.fend, dr.select(has, s.fcur + 1, s.fcur))
            if counters:
                s.counters.frusta, s.counters.nodes = c0, c1
                s.counters.advances = s.counters.advances + dr.select(idle, 1, 0)
                s.counters.tree_steps = s.counters.tree_steps + dr.select(tstep, 1, 0)
                s.counters.fragments = s.counters.fragments + dr.select(has, 1, 0)
                s.counters.tests = s.counters.tests + dr.select(overlap, 1, 0)

            # --- 4. Watertight triangle test on the candidate ---
            return (examine_candidate(data, rs, s, any_hit),)

        return body

    def walk_state(st):
        """The direct path's rays answered first (:func:`direct_first`), then the initial
        walk state of every ray (the answered ones inactive, with their answer; the ones
        its march handed on from where it ended): ``(s0, st2, handed)``, that state, the
        :class:`.walk.Start` it was made from and the rays the march handed on."""
        if not direct:
            return initial(st), st, dr.zeros(T.Bool, dr.width(st.best_t))
        taken, scan = direct_first(data, st, any_hit, counters)
        st2 = _after_direct(st, taken, scan)
        s0 = initial(st2)
        if counters:
            s0.counters = _select(taken, scan.counters, s0.counters)
        return s0, st2, taken & scan.handed

    if lanes is None:
        st = start(data, o, d, tmax, any_hit)
        (out,) = dr.while_loop((walk_state(st)[0],), lambda s: s.active, make_body(st))
        return results(out, counters)
    if not direct:
        return _refill(data, o, d, tmax, any_hit, counters, int(lanes), initial, make_body)
    # The direct path over every ray (one per lane), then the walk of the others: with lane
    # refill, or one per lane where too few are left (:data:`REFILL_MIN_RAYS`), each from
    # where the direct path's march left it (:func:`_resume`). Every ray gets the answer and
    # the counters of the one-ray-per-lane form.
    dr.eval(o, d, tmax)
    st = start(data, o, d, tmax, any_hit)
    s0, st2, handed = walk_state(st)
    first = results(s0, counters)
    walking = T.Bool(s0.active)
    left = (handed, st2.t_start, st2.best_t, st2.best_prim, st2.best_u, st2.best_v)
    dr.eval(first, walking, left)
    rest = dr.compress(walking)
    if dr.width(rest):
        o_r, d_r = dr.gather(T.Array3f, o, rest), dr.gather(T.Array3f, d, rest)
        tm_r = dr.gather(T.Float, tmax, rest)
        left_r = tuple(dr.gather(type(x), x, rest) for x in left)
        dr.eval(left_r)
        lanes_r = refill_lanes(dr.width(rest))
        if lanes_r is None:
            st_r = _resume(start(data, o_r, d_r, tm_r, any_hit), *left_r)
            (out_r,) = dr.while_loop((initial(st_r),), lambda s: s.active, make_body(st_r))
            sub = results(out_r, counters)
        else:
            sub = _refill(data, o_r, d_r, tm_r, any_hit, counters, min(int(lanes), lanes_r),
                          initial, make_body, left_r)
        for k, v in sub.items():
            if k in _COUNTER_NAMES:
                # (the march's own steps, counted in ``first``, then the walk's; both count
                # the first frustum)
                v = v + dr.gather(type(v), first[k], rest) - (1 if k == "frusta" else 0)
                dr.eval(v)
            dr.scatter(first[k], v, rest)
    dr.eval(first)
    return first


def _fragment(data, idx, active):
    """``(wmin, wmax, tri_of)`` of fragment ``idx`` under ``active``: one packet load where
    the structure has packed records (:mod:`.packets`), else two gathers now and
    ``tri_of(mask)`` a third, under ``mask`` only."""
    p = getattr(data, "packets", None)
    if p is not None:
        wlo, whi, tri = fragment(p, idx, active)
        return wlo, whi, lambda mask: tri
    wlo = dr.gather(T.Float, data.frags.wmin, idx, active)
    whi = dr.gather(T.Float, data.frags.wmax, idx, active)
    return wlo, whi, lambda mask: dr.gather(T.UInt32, data.frags.tri, idx, mask)


def _fragment_cover(data, idx, active):
    """As :func:`_fragment`, with the fragment's coverage mask: ``(wmin, wmax, tri_of,
    cover)``."""
    p = getattr(data, "packets", None)
    if p is not None:
        wlo, whi, tri, cov = fragment_cover(p, idx, active)
        return wlo, whi, lambda mask: tri, cov
    wlo, whi, tri_of = _fragment(data, idx, active)
    return wlo, whi, tri_of, dr.gather(T.UInt32, data.pixel_lists.cover, idx, active)


def direct_pixel(nd: int, f, t_in, x0, y0, z0, xd, yd, zd):
    """The direct grid's pixel (``nd`` per side, global index) holding the ray at ``t_in``
    (face ``f``, the ray in its local coordinates), whether the ray is inside it there by that
    pixel's own planes (and in front of the centre), and the parameter where it leaves it
    (:func:`.walk.frustum_exit`): the stretch ``[t_in, t_leave)`` lies in that pixel. Also
    the ray's face coordinates ``(u, v)`` at ``t_in``, the pixel's bounds ``(u0, u1, v0,
    v1)`` and ``(i, j, m)``: its column and row on the face and the plane the ray leaves it
    by (0..3 as in :func:`.cube.pixel_planes`, 4: never)."""
    xs, ys, zs = dr.fma(t_in, xd, x0), dr.fma(t_in, yd, y0), dr.fma(t_in, zd, z0)
    inv_s = dr.rcp(zs)
    us, vs = xs * inv_s, ys * inv_s
    fi = pixel_index_1d(us, nd)
    fj = pixel_index_1d(vs, nd)
    u0, u1 = pixel_bounds(fi, nd)
    v0, v1 = pixel_bounds(fj, nd)
    inside = zs > 0
    for value in pixel_planes(xs, ys, zs, u0, u1, v0, v1):
        inside = inside & (value >= 0)
    t_leave, m_leave = frustum_exit(u0, u1, v0, v1, t_in, x0, y0, z0, xd, yd, zd)
    return (f * nd + fj) * nd + fi, inside, t_leave, (us, vs), (u0, u1, v0, v1), (fi, fj,
                                                                              m_leave)


#: The coverage masks' allowance for float32 rounding of a ray's projected point, in units
#: of ``2^-24 (|q0|_1 + t |d|_1) / z`` (``q0``: the origin relative to the centre, ``z``: the
#: point's depth on its face, ``|q| <= |q|_1``, ``z <= |q|``): 2 for the point itself, 4 for
#: the watertight test's reach beyond its triangle, 2 for the projection ``x / z`` with
#: ``|u| <= 1``, doubled and rounded up.
COVER_ROUNDING = 32.0 * 2.0 ** -24
#: A ray heading for the centre (a shadow ray to a light-centred structure) ends where its
#: projection is ill-conditioned (its distance to the centre goes to 0); its mask covers only
#: the part of its stretch deeper than this fraction of its start's depth, and fragments
#: starting nearer than that are tested whatever their masks. 0.25: shadow rays of the
#: Armadillo and Buddha frames ran 1.09-1.13x faster than at 0.05 and 1.07-1.09x than at 0.5
#: (2026-12-18, AMD, kernel times, scratch runs, while the masks still served any-hit rays;
#: now they serve closest-hit rays only, and this matters to those aimed at a centre).
COVER_SPLIT = 0.25


def stretch_cover(pl, t_in, t_end, uv_in, bounds, x0, y0, z0, xd, yd, zd):
    """``(mask, w_bypass)``: the coverage mask (:func:`.cover.cover_mask`) of the
    ray's stretch ``[t_in, t_end]`` inside its direct-grid pixel, and the depth below which
    a fragment is tested whatever its mask (-inf: none).

    The mask is the box of the face coordinates of the stretch's two ends (a segment in the
    pixel's cone projects to the segment between its ends' projections; the far end at
    infinity is the direction's own), widened by ``pl.pad_uv`` (:data:`.cover.COVER_PAD`)
    and by the float32 rounding of those projections (:data:`COVER_ROUNDING` times the
    larger of ``(|q0|_1 + t |d|_1) / z`` at the two ends). A ray heading for the centre
    keeps only the part deeper than :data:`COVER_SPLIT` of its start's depth (``w_bypass``
    is that depth). Every bit where an end cannot be projected."""
    q0n = dr.abs(x0) + dr.abs(y0) + dr.abs(z0)
    dn = dr.abs(xd) + dr.abs(yd) + dr.abs(zd)
    z_in = dr.fma(t_in, zd, z0)
    w_s = COVER_SPLIT * z_in
    t_s = (w_s - z0) / dr.select(zd < 0, zd, -1.0)
    cut = (zd < 0) & (t_end > t_s)
    t_b = dr.select(cut, t_s, t_end)
    w_bypass = dr.select(cut, w_s, -INF)
    fin = dr.isfinite(t_b)
    t_e = dr.select(fin, t_b, 0.0)
    xe = dr.select(fin, dr.fma(t_e, xd, x0), xd)
    ye = dr.select(fin, dr.fma(t_e, yd, y0), yd)
    ze = dr.select(fin, dr.fma(t_e, zd, z0), zd)
    inv = dr.rcp(ze)
    ue, ve = xe * inv, ye * inv
    us, vs = uv_in

    # (q0n + t dn) / z(t) is a ratio of linear functions of t, monotone: its largest value
    # on the stretch is at one of its ends (at infinity: dn / zd).
    err = COVER_ROUNDING * dr.maximum((q0n + t_in * dn) / z_in,
                                      dr.select(fin, (q0n + t_e * dn) / ze, dn / zd))
    mask = cover_mask(dr.minimum(us, ue), dr.maximum(us, ue), dr.minimum(vs, ve),
                      dr.maximum(vs, ve), *bounds, pl.pad_uv + err)
    ok = ((ze > 0) & dr.isfinite(ue) & dr.isfinite(ve) & dr.isfinite(us) & dr.isfinite(vs)
          & dr.isfinite(err))
    return dr.select(ok, mask, T.UInt32(0xFFFFFFFF)), w_bypass


@dataclass
class ScanState(Candidate):
    """The direct path's loop state (:func:`direct_first`), one lane per ray: the fine
    pixel's list being scanned ``[fcur, fend)`` (list B where ``use_b``) and a
    :class:`.walk.Candidate` (the candidate ``cand`` and the best hit ``best_*``)."""
    active: object
    fcur: object
    fend: object
    #: the pixel march (:func:`direct_first`): the fine pixel's column and row, the stretch
    #: ``[t_in, t_out)`` of the ray in it and the plane it leaves by, the moves left, the
    #: lanes handed to the walk at ``t_out``, the list read (B where ``use_b``), and the
    #: stretch's coverage mask and bypass depth (:func:`stretch_cover`; all bits and -inf
    #: after a move). (Whether a lane marches is not loop state: it never changes, and an
    #: unchanged loop variable makes Dr.Jit trace the loop's body twice.)
    i: object
    j: object
    t_in: object
    t_out: object
    m: object
    moves: object
    handed: object
    use_b: object
    ray_cover: object
    w_bypass: object
    counters: FastCounters | None = None


#: The direct path's pixel march (:func:`direct_first`): the most direct-grid pixels a ray
#: scans, one after the other, before it is handed to the walk. Measured on 2026-12-19 (Intel
#: Xeon, AVX-512, 16-lane packets, frozen 512^2 frames at N = 128, max depth 8, interleaved
#: against no march in one run each, medians of 5-8 replays, scratch runs): 8 pixels made
#: the default scene's frame 1.04-1.09x faster, the bunny's 1.06x, the Buddha's 1.08x, the
#: Armadillo's 0.99x; 4 pixels 1.02x (bunny), 16 pixels 1.01x (Buddha). Marching only rays
#: within 30 or 18 degrees of the radial direction (cosine 0.87 / 0.95) kept none of the
#: frames' gain (Buddha 0.98x / 1.00x, default 1.00x / 0.97x). What it costs: the boxes'
#: incoherent rays run 0.83 / 0.75 / 0.69x as fast as without it on the bunny, Armadillo and
#: Buddha (``reports/bench_fast_ab.md``, ``fast -march``): a long ray scans up to 8 lists
#: whose fragments in front of it it reads one by one, where the walk leaps empty tiles.
MARCH_PIXELS = 8
#: A direct-path list longer than this starts where its entries can first overlap the ray's
#: depth range (:func:`skip_ahead`), not at its first entry. Measured with the lists' reach
#: (2026-12-24, AMD EPYC Zen 5, AVX-512, 16-lane packets, traced 512^2 frames at N = 128,
#: interleaved in shuffled order, medians of 15, scratch runs): 4 entries made the Buddha's
#: frame 1.09-1.13x and the bunny's 1.10-1.14x faster than the per-pixel extent bound
#: before it at 16 (the same at 16: 1.10x and 1.03x), the default scene's and the
#: Armadillo's within their noise (duplicates 1.00-1.03x); camera and shadow rays 0.97-1.04x.
SKIP_MIN = 4


def skip_ahead(data, b0, cnt, use_b, lo, hi, mask, plo=None, phi=None):
    """``(b0, cnt)`` of a direct-path list scan moved past its leading entries that cannot
    overlap ``[lo, hi]``: in list A (``wmin`` ascending) those before the first entry whose
    reach (:func:`.node_lists.running_reach`: the largest ``wmax`` so far) meets ``lo``, in
    list B (``wmax`` descending) those before the first whose reach (the smallest ``wmin``
    so far) meets ``hi``, so that every entry passed over has ``wmax < lo`` / ``wmin > hi``.
    Found by a binary search over the reach (one gather per step; it never falls along A
    and never rises along B) for the lanes ``mask`` whose list is longer than
    :data:`SKIP_MIN`, whose bound is finite and whose list's first entry (``plo``, list A's
    first wmin, and ``phi``, list B's first wmax, where given) does not already reach the
    range, in a branch that packets without such a lane skip; the list's end stays where it
    was. Exact: it passes over only entries the scan would examine without testing, for the
    widest depth range the scan will use (the range only narrows while the list is scanned:
    ``best_t`` cuts it at the end the scan runs towards, and the padding shrinks with it).
    (The search's threshold is moved by ``1e-6`` of the bound towards the list's start, so
    that it passes over less, never more.)

    It replaced a bound ``E`` of each pixel's depth extents (entries of A with ``wmin < lo -
    E``): the Buddha's specular rays of a 256^2 frame examined 49.1 fragments each instead
    of 67.3 (45.2 with :data:`SKIP_MIN` 4), their direct path's loop 34.8 iterations
    instead of 52.9, with the same hits and tests (2026-12-24, scratch run)."""
    pl = data.pixel_lists
    reach = getattr(pl, "reach", None)
    if reach is None:
        return b0, cnt
    bound = dr.select(use_b, hi, lo)
    long = mask & (cnt > SKIP_MIN) & dr.isfinite(bound)
    if plo is not None and phi is not None:
        # Nothing to pass over where the list's first entry may already overlap: list A's
        # first wmin >= lo, or list B's first wmax <= hi (``plo`` / ``phi``: the first
        # entries of the pixel's own lists, which bound a sub-list's; inf where unknown).
        # Camera rays and most shadow rays start before their pixel's first fragment, and
        # their search was wasted: without it the shadow rays of the four scenes of
        # bench_centre.py ran 1.10-1.20x as fast, the Armadillo's and Buddha's camera rays
        # 1.07x and 1.10x, the others' 1.00-1.02x (2026-12-22, AMD EPYC, interleaved).
        long = long & ~dr.select(use_b, phi <= hi, plo >= lo)

    def search(b0, cnt):
        thr = dr.select(use_b, hi + 1e-6 * dr.abs(hi), lo - 1e-6 * dr.abs(lo))
        k_lo = dr.zeros(T.UInt32, dr.width(b0))
        k_hi = T.UInt32(dr.select(long, cnt, 0))

        def step(k_lo, k_hi):
            mid = (k_lo + k_hi) >> 1
            go = long & (k_lo < k_hi)
            r = dr.gather(T.Float, reach, b0 + mid, go)
            # (true from the first entry that may overlap on: the reach is monotone)
            past = dr.select(use_b, r <= thr, r >= thr)
            return dr.select(go & ~past, mid + 1, k_lo), dr.select(go & past, mid, k_hi)

        k, _ = dr.while_loop((k_lo, k_hi), lambda a, b: long & (a < b), step,
                             label="apit fast direct path, skip ahead")
        return b0 + k, cnt - k

    return if_(long, search, T.UInt32(b0), T.UInt32(cnt))


def _pixel_list(data, pixel, mask, lo, hi, zd, any_hit: bool):
    """Where the direct path's scan of the direct-grid pixel ``pixel`` starts, for the lanes
    ``mask`` whose depth range there is ``[lo, hi]`` (``zd``: the depth's rate along the
    ray): ``(off, cnt, use_b, plo, phi, crowded, rank)``, the list's offset and length,
    whether list B is read (closest hit: where depth falls along the ray, so that the scan
    runs nearest first; any hit: the list whose stop rule leaves fewer fragments, A examining
    wmin <= hi and B wmax >= lo, from the pixel's first entries of A and B), list A's first
    wmin and list B's first wmax (with packed records or for any hit; else None; ``phi`` is
    inf on a crowded pixel, whose record holds its rank there), and, with packed records and
    sub-cell lists, the crowded lanes and their pixel's rank (else None)."""
    pl = data.pixel_lists
    packed = getattr(data, "packets", None)
    plo = phi = crowded = rank = None
    if packed is not None:
        off, cnt, plo, phi = pixel_record(packed, pixel, mask)
        if pl.sub_table is not None:
            # a crowded pixel's record holds its rank where list B's first wmax would be
            crowded = mask & ((cnt & CROWDED) != 0)
            rank, cnt = dr.reinterpret_array(T.UInt32, phi), cnt & ~T.UInt32(CROWDED)
            phi = dr.select(crowded, INF, phi)
    else:
        off = dr.gather(T.UInt32, pl.offset, pixel, mask)
        cnt = dr.gather(T.UInt32, pl.count, pixel, mask)
        if any_hit:
            has = mask & (cnt > 0)
            plo = dr.gather(T.Float, data.frags.wmin, pl.a + off, has)
            phi = dr.gather(T.Float, data.frags.wmax, pl.b + off, has)
    if any_hit:
        use_b = (phi - lo) < (hi - plo)
    else:
        use_b = dr.full(T.Bool, True, dr.width(off)) & (zd < 0)
    return off, cnt, use_b, plo, phi, crowded, rank


def direct_first(data, st: Start, any_hit: bool, counters: bool):
    """The direct path before any walk (issue 15's centre rays): each ray of ``st`` whose
    whole remaining stretch lies inside one pixel of the direct grid (a ray from the centre,
    or aimed at it: checked by that pixel's planes at the stretch's start and its exit, as
    in the walk) scans that pixel's depth-sorted list in a loop of its own, whose every
    iteration reads one fragment and tests it: no tile, tree or pixel steps.

    The pixel march (``FastOptions.march``): every other ray inside its first pixel (one whose line passes
    close to the centre, not through it: a camera ray from its near-clip origin, a shadow ray
    to a light's structure, a ray reflected to a mirror image's; and any ray from a surface)
    scans its first pixel's list for its stretch there, then moves to the neighbour across
    the plane it leaves that pixel by (the same bound, bit for bit:
    :func:`.cube.pixel_bounds`) and scans that one from there, and so on, up to
    :data:`MARCH_PIXELS` pixels. A ray that leaves the face or runs out of moves before its
    answer is final is handed to the walk at the point where its last scanned pixel ends.

    Returns ``(taken, scan)``: the rays the direct path took and the loop's final
    :class:`ScanState`; the taken rays but those ``scan.handed`` are answered (their answer
    is final). The other rays are untouched; the walk traces them, and the handed ones from
    ``scan.t_out`` on (:func:`_after_direct`)."""
    pl = data.pixel_lists
    nd = pl.resolution
    width = dr.width(st.best_t)
    f = dominant_face(st.q_start)
    x0, y0, z0 = to_face(st.q0, f)
    xd, yd, zd = to_face(st.d, f)
    t_in = T.Float(st.t_start)
    fine, inside, t_fine, uv_in, bounds, (fi, fj, m0) = direct_pixel(nd, f, t_in, x0, y0, z0,
                                                                     xd, yd, zd)
    reach = (t_fine >= st.best_t) | (st.pending_jump & (t_fine >= st.tb0) & (st.tb1 >= st.best_t))
    # The march: every other ray inside its first pixel (after a centre-ball crossing the
    # walk's jump handles it).
    march = st.active & inside & ~reach & ~st.pending_jump
    if not data.fast.march:
        march = dr.zeros(T.Bool, width)
    taken = st.active & inside & (reach | march)
    packed = getattr(data, "packets", None)
    lo, hi = depth_interval(data, t_in, t_fine, st.best_t, z0, zd)
    off, cnt, use_b, plo, phi, crowded, rank = _pixel_list(data, fine, taken, lo, hi, zd, any_hit)
    base_a, base_b = T.UInt32(pl.a), T.UInt32(pl.b)
    # Crowded pixels only (elsewhere the scan is short, and the masks' own cost was measured
    # to exceed what they save), in a branch that packets without such a ray skip: the
    # sub-cells of the fine pixel the ray's stretch can touch (up to where it could still
    # hit: its tmax), so that a fragment whose mask shares none is not tested; and where the
    # pixel has sub-cell lists and the stretch's mask is one sub-cell, that sub-cell's list
    # (the pixel's fragments that may cover it, in the same orders) instead of the pixel's.
    # Closest hit only: on any-hit rays (shadow rays to a light's structure) the masks and
    # sub-lists ran 0.78-1.07x as fast as without (2026-12-18, the four scenes of
    # bench_centre.py, interleaved scratch runs): a lit ray must read its pixel's fragments
    # up to the receiver anyway, and an occluded one stops early without them. The first
    # pixel of a march only (after a move, every bit).
    use_cover = pl.cover is not None and not any_hit
    ray_cover = dr.full(T.UInt32, 0xFFFFFFFF, width)
    w_bypass = dr.full(T.Float, -INF, width)
    if use_cover:
        if pl.sub_table is not None and packed is None:
            rank = dr.gather(T.UInt32, pl.crowd, fine, taken)
            crowded = taken & (rank != NONE32)
            plo = dr.gather(T.Float, data.frags.wmin, pl.a + off, taken & (cnt > 0))

        def crowded_pixel(mask, w, off, cnt, base_a, base_b):
            mask, w = stretch_cover(pl, t_in, dr.minimum(t_fine, st.best_t), uv_in, bounds,
                                    x0, y0, z0, xd, yd, zd)
            if pl.sub_table is not None:
                # (a sub-list leaves out fragments the mask rules out: none may start above
                # the depth where the mask stops holding)
                use_sub = crowded & (dr.popcnt(mask) == 1) & (plo >= w)
                at = 2 * (rank * SUB_SLOTS + dr.tzcnt(mask))
                off = dr.select(use_sub, dr.gather(T.UInt32, pl.sub_table, at, use_sub), off)
                cnt = dr.select(use_sub, dr.gather(T.UInt32, pl.sub_table, at + 1, use_sub),
                                cnt)
                base_a = dr.select(use_sub, T.UInt32(pl.sub_a), base_a)
                base_b = dr.select(use_sub, T.UInt32(pl.sub_b), base_b)
            return mask, w, off, cnt, base_a, base_b

        ray_cover, w_bypass, off, cnt, base_a, base_b = if_(
            taken & (cnt > SUB_LIST_MIN), crowded_pixel, ray_cover, w_bypass, off, cnt,
            base_a, base_b)
    b0 = dr.select(use_b, base_b, base_a) + off
    b0, cnt = skip_ahead(data, b0, cnt, use_b, lo, hi, taken, plo, phi)
    cnt_c = FastCounters.zero(width) if counters else None
    s0 = ScanState(active=taken, fcur=b0, fend=b0 + cnt, cand=dr.full(T.UInt32, NONE, width),
                   best_t=T.Float(st.best_t), best_prim=T.UInt32(st.best_prim),
                   best_u=T.Float(st.best_u), best_v=T.Float(st.best_v),
                   i=T.UInt32(fi), j=T.UInt32(fj), t_in=T.Float(t_in), t_out=T.Float(t_fine),
                   m=T.UInt32(m0), moves=dr.select(march, T.UInt32(MARCH_PIXELS - 1),
                                                   T.UInt32(0)),
                   handed=dr.zeros(T.Bool, width), use_b=T.Bool(use_b),
                   ray_cover=T.UInt32(ray_cover), w_bypass=T.Float(w_bypass), counters=cnt_c)
    pa, pb = T.UInt32(pl.a), T.UInt32(pl.b)

    def move(active, handed, i, j, t_in, t_out, m, moves, fcur, fend, use_b, ray_cover,
             w_bypass, best_t):
        """The march's move to the neighbour across plane ``m`` of pixel ``(i, j)`` at
        ``t_out``; lanes without one on this face, or not inside its other three planes
        there, are handed to the walk."""
        ni = dr.select(m == 0, i - 1, dr.select(m == 1, i + 1, i))
        nj = dr.select(m == 2, j - 1, dr.select(m == 3, j + 1, j))
        ok = dr.select(m == 0, i > 0, dr.select(m == 1, i < nd - 1,
                       dr.select(m == 2, j > 0, (m == 3) & (j < nd - 1))))
        ni, nj = dr.select(ok, ni, i), dr.select(ok, nj, j)
        t2 = t_out
        xs, ys, zs = dr.fma(t2, xd, x0), dr.fma(t2, yd, y0), dr.fma(t2, zd, z0)
        u0, u1 = pixel_bounds(ni, nd)
        v0, v1 = pixel_bounds(nj, nd)
        ins = ok & (zs > 0)
        for k, value in enumerate(pixel_planes(xs, ys, zs, u0, u1, v0, v1)):
            # (leaving across U_HI enters across the neighbour's U_LO, and so on)
            ins = ins & ((m == (k ^ 1)) | (value >= 0))
        t_leave, m_leave = frustum_exit(u0, u1, v0, v1, t2, x0, y0, z0, xd, yd, zd)
        nfine = (f * nd + nj) * nd + ni
        lo2, hi2 = depth_interval(data, t2, t_leave, best_t, z0, zd)
        noff, ncnt, nuse_b, nplo, nphi, *_ = _pixel_list(data, nfine, ins, lo2, hi2, zd, any_hit)
        nb0 = dr.select(nuse_b, pb, pa) + noff
        nb0, ncnt = skip_ahead(data, nb0, ncnt, nuse_b, lo2, hi2, ins, nplo, nphi)
        # (a lane handed on keeps ``t_out``: the walk starts there)
        return (ins, handed | ~ins, ni, nj, dr.select(ins, t2, t_in),
                dr.select(ins, t_leave, t2), m_leave, moves - 1, nb0, nb0 + ncnt,
                nuse_b, dr.full(T.UInt32, 0xFFFFFFFF, dr.width(ins)),
                dr.full(T.Float, -INF, dr.width(ins)), best_t)

    def body(s: ScanState):
        if counters:
            s.counters.iterations = s.counters.iterations + dr.select(s.active, 1, 0)
            s.counters.direct_steps = s.counters.direct_steps + dr.select(s.active, 1, 0)
        lo_s, hi_s = depth_interval(data, s.t_in, s.t_out, s.best_t, z0, zd)
        has = s.active & (s.fcur < s.fend)
        if use_cover:
            wlo, whi, ftri, fcov = _fragment_cover(data, s.fcur, has)
        else:
            wlo, whi, ftri = _fragment(data, s.fcur, has)
        stop = has & dr.select(s.use_b, whi < lo_s, wlo > hi_s)
        overlap = has & ~stop & (wlo <= hi_s) & (whi >= lo_s)
        if use_cover:
            overlap = overlap & (((fcov & s.ray_cover) != 0) | (wlo < s.w_bypass))
        s.cand = dr.select(overlap, ftri(overlap), s.cand)
        s.fcur = dr.select(stop, s.fend, dr.select(has, s.fcur + 1, s.fcur))
        if counters:
            s.counters.fragments = s.counters.fragments + dr.select(has, 1, 0)
            s.counters.tests = s.counters.tests + dr.select(overlap, 1, 0)
        s = examine_candidate(data, st.rs, s, any_hit)
        # The pixel's list is done: the answer is final where it lies in the scanned stretch
        # (any hit: a lane that hit is inactive already); else the march moves on, or the
        # lane goes to the walk.
        done = s.active & (s.fcur >= s.fend)
        more = done & march & (s.best_t > s.t_out)
        go = more & (s.moves > 0)
        s.handed = s.handed | (more & ~go)
        s.active = (s.active & ~done) | go
        (s.active, s.handed, s.i, s.j, s.t_in, s.t_out, s.m, s.moves, s.fcur, s.fend, s.use_b,
         s.ray_cover, s.w_bypass, _) = if_(
            go, move, s.active, s.handed, s.i, s.j, s.t_in, s.t_out, s.m, s.moves, s.fcur,
            s.fend, s.use_b, s.ray_cover, s.w_bypass, s.best_t)
        return (s,)

    (scan,) = dr.while_loop((s0,), lambda s: s.active, body, label="apit fast direct path")
    return taken, scan


def _after_direct(st: Start, taken, scan: ScanState) -> Start:
    """``st`` with the rays the direct path answered finished (inactive, their answer as
    the best hit), and the rays it handed on starting where their march ended
    (``scan.t_out``) with their best hit so far, for the walk of the others."""
    handed = taken & scan.handed
    t_h = dr.select(handed, scan.t_out, st.t_start)
    return Start(st.q0, st.d, st.valid, st.rs, (st.active & ~taken) | handed,
                 dr.select(taken, scan.best_t, st.best_t),
                 dr.select(taken, scan.best_prim, st.best_prim),
                 dr.select(taken, scan.best_u, st.best_u), dr.select(taken, scan.best_v, st.best_v),
                 st.t_c, st.perp, st.tb0, st.tb1, st.pending_jump,
                 dr.select(handed, dr.fma(st.d, t_h, st.q0), st.q_start), t_h)


def query_direct(data, o, d, tmax):
    """Closest hits from the direct path alone (:func:`direct_first`, after the near list
    and centre ball of :func:`.walk.start`), without the walk: ``(res, left)``, the answers
    as :func:`.walk.results` gives them (``capped`` all False) and the rays for which they
    are not final: those the direct path did not take and those its march handed on. For
    those, ``res`` holds the nearest hit found so far, if any: the closest hit is no
    farther, so any exact structure's walk over ``(0, res.t)`` finishes them, and where it
    finds nothing ``res`` is the answer (a triangle's watertight test depends on the ray and
    the triangle only, so every structure gives the same ``t``). Used for the rays routed to
    a mirror image, whose remaining rays join the observer's walk (one walk traced instead
    of two)."""
    st = start(data, o, d, tmax, False)
    direct = (data.fast.direct and data.pixel_lists is not None
              and data.pixel_lists.resolution > 0)
    if direct:
        taken, scan = direct_first(data, st, False, False)
        st = _after_direct(st, taken, scan)
    miss = st.best_prim == NONE
    res = dict(t=dr.select(miss, INF, st.best_t), prim=st.best_prim, u=st.best_u,
               v=st.best_v, capped=dr.zeros(T.Bool, dr.width(st.best_t)))
    return res, T.Bool(st.active)


#: The names of the walk's counters (:class:`FastCounters`).
_COUNTER_NAMES = frozenset(f.name for f in fields(FastCounters))


def _resume(st: Start, handed, t_start, best_t, best_prim, best_u, best_v) -> Start:
    """``st`` (rays the direct path left to the walk, started again by :func:`.walk.start`)
    as :func:`_after_direct` gave them to the one-ray-per-lane walk: active, with the best hit
    so far, the ones the march ``handed`` on starting at ``t_start`` (where it ended); the
    others keep their own start."""
    return Start(st.q0, st.d, st.valid, st.rs, dr.full(T.Bool, True, dr.width(best_t)),
                 best_t, best_prim, best_u, best_v, st.t_c, st.perp, st.tb0, st.tb1,
                 st.pending_jump, dr.select(handed, dr.fma(st.d, t_start, st.q0), st.q_start),
                 dr.select(handed, t_start, st.t_start))


@dataclass
class RayCarry:
    """What the refill loop carries per lane of its ray (:func:`_refill`)."""
    o: object
    d: object
    t_c: object
    perp: object
    tb0: object
    tb1: object


def _select(mask, new, old):
    """Lane-wise ``new`` where ``mask``, else ``old``, through nested dataclasses (None and
    Python values are taken from ``old``)."""
    if old is None or isinstance(old, (bool, int, float)):
        return old
    if is_dataclass(old):
        return type(old)(**{f.name: _select(mask, getattr(new, f.name), getattr(old, f.name))
                            for f in fields(old)})
    return dr.select(mask, new, old)


def _refill(data, o, d, tmax, any_hit: bool, counters: bool, lanes: int, initial, make_body,
            left=None):
    """The walk with ray refill: ``lanes`` lanes, each taking the next ray of a shared queue
    (``dr.scatter_inc`` on a counter) whenever its ray is done, in one symbolic loop.

    Per iteration: lanes whose ray is done write its answer (``dr.scatter`` at the ray's
    index) and take the next one (its :func:`.walk.start` and initial state, in a branch
    that packets without such a lane skip); then one iteration of the walk. A lane leaves
    the loop when the queue is empty. Dr.Jit's LLVM backend runs each packet's loop to the
    end before the next packet of its block, so the first packet of each work block drains
    the queue with full lanes and the others find it empty (:func:`refill_lanes`). Every
    ray is traced by the same state machine from the same initial state, so the answers are
    those of the one-ray-per-lane walk. ``left``: per ray, where the direct path's march
    left it (``(handed, t_start, best_t, best_prim, best_u, best_v)``, :func:`_resume`).
    """
    dr.eval(o, d, tmax)
    rays = dr.width(o)
    counter = dr.opaque(T.UInt32, 0, 1)
    # The answers, per ray, as the one-ray-per-lane walk returns them (:func:`.walk.results`); a
    # lane writes its ray's entries when the ray is done.
    out = dict(t=dr.full(T.Float, INF, rays), prim=dr.full(T.UInt32, NONE, rays),
               u=dr.zeros(T.Float, rays), v=dr.zeros(T.Float, rays),
               capped=dr.zeros(T.Bool, rays))
    if counters:
        out.update({f.name: dr.zeros(T.UInt32, rays) for f in fields(FastCounters)})
    dr.eval(out, counter)

    # Every lane starts without a ray (an invalid dummy: NaN tmax) and takes one at once.
    zero = dr.zeros(T.Array3f, lanes)
    st0 = start(data, zero, zero + T.Array3f(1.0, 0.0, 0.0), dr.full(T.Float, float("nan"), lanes),
                any_hit)
    s0 = initial(st0)
    ray0 = dr.full(T.UInt32, NONE, lanes)
    alive0 = dr.full(T.Bool, True, lanes)

    # The loop carries of each ray only what the walk reads and cannot recompute exactly:
    # the ray and its centre-ball crossing. The triangle-test setup and q0 are recomputed
    # by the same operations, so they are bit for bit the ones the one-ray-per-lane walk uses.
    def carried(st):
        return RayCarry(st.rs.o, st.d, st.t_c, st.perp, st.tb0, st.tb1)

    def rays_of(c):
        return Start(q0=c.o - data.center_o, d=c.d, valid=None, rs=ray_setup(c.o, c.d),
                     active=None, best_t=None, best_prim=None, best_u=None, best_v=None,
                     t_c=c.t_c, perp=c.perp, tb0=c.tb0, tb1=c.tb1, pending_jump=None,
                     q_start=None, t_start=None)

    def body(s, c, ray, alive):
        done = alive & ~s.active

        def finish_and_take(s, c, ray, alive):
            """Lanes whose ray is done: write its answer, take the next ray of the queue
            (its start and initial state), or leave when the queue is empty."""
            wrote = done & (ray != NONE)
            for k, value in results(s, counters).items():
                dr.scatter(out[k], value, ray, wrote)
            nxt = dr.scatter_inc(counter, T.UInt32(0), done)
            got = done & (nxt < rays)
            ray = dr.select(done, dr.select(got, nxt, T.UInt32(NONE)), ray)
            alive = alive & ~(done & ~got)
            o_n = dr.gather(T.Array3f, o, ray, got)
            d_n = dr.gather(T.Array3f, d, ray, got)
            tm_n = dr.gather(T.Float, tmax, ray, got)
            st_n = start(data, o_n, d_n, tm_n, any_hit)
            if left is not None:
                st_n = _resume(st_n, *(dr.gather(type(x), x, ray, got) for x in left))
            return _select(got, initial(st_n), s), _select(got, carried(st_n), c), ray, alive

        s, c, ray, alive = dr.if_stmt(args=(s, c, ray, alive), cond=done,
                                      true_fn=finish_and_take, false_fn=lambda *a: a)
        (s,) = make_body(rays_of(c))(s)
        return s, c, ray, alive

    dr.while_loop((s0, carried(st0), ray0, alive0), lambda s, c, ray, alive: alive, body,
                  label="apit fast walk (refill)")
    dr.eval(out)
    return out


#: Fewer rays than this are traced one per lane even when refill is asked for: below it the
#: refill loop's own cost (a branch and about 30 more loop variables per lane) exceeded what
#: full packets saved (measured 2026-12-16, Buddha box, surface rays: 64 rays 0.88 ms plain
#: against 1.38 ms refilled; 1,000 rays 3.0 against 2.9 ms; 4,000 rays 10.4 against 6.6 ms).
REFILL_MIN_RAYS = 1024


def refill_lanes(rays: int) -> int | None:
    """Lanes for :func:`_refill`, or None (trace one ray per lane) below
    :data:`REFILL_MIN_RAYS`. On the LLVM backend one lane per ray: each work block's first
    packet then drains the shared queue with full lanes (measured: as fast as the thread
    count times the block size at up to 16,000 rays, faster at 50,000); on CUDA enough
    threads to fill the GPU, at most one per ray."""
    rays = int(rays)
    if rays < REFILL_MIN_RAYS:
        return None
    if dr.backend_v(T.Float) == dr.JitBackend.LLVM:
        return rays
    return min(rays, 1 << 18)
