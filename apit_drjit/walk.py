"""Ray queries: walk the pixel frusta in order of t (apit.md section 5).

One symbolic Dr.Jit loop per query. Each iteration a lane may (1) step to the next
frustum when its current one is exhausted, (2) take one step of the pre-order walk of
that pixel's tree (``pit``; :func:`.tree_walk.tree_move`, parent links, no stack), and (3)
examine one fragment and run the watertight triangle test on it. Invariants:

* The frusta visited partition the ray's parameter range ``[0, tmax)``: each starts
  where the previous one ended (``t_in = t_out``), and the crossing parameter of a plane
  is computed from the same coefficients on both sides.
* The walk stops when the best hit so far lies before the start of the next frustum, at
  ``tmax``, or when the ray stays in its frustum forever (``t_out = inf``).
* Inside the ball of radius ``ball_radius = BALL_FRACTION * near_radius`` around the
  centre (where the projection is ill-conditioned) there is no frustum walk: every
  triangle that reaches within ``near_radius`` is on the near list, which every ray tests
  first, so every triangle reaching into the smaller ball is on it with a margin; the walk
  jumps across the ball. Rays
  that start at the centre (primary rays) therefore start directly in the frustum of
  their direction, with depth interval [0, inf).
* A frustum-step cap (``12 N + 16``, more than any arc on the cube can cross) guards
  against an endless walk; rays that reach it are flagged (``capped``), never silent.

Counters (frusta, nodes, fragments examined, triangle tests) exist only when asked for:
without them the loop state and the kernel do not contain them.

The steps here that the ``fast`` walk (:mod:`.walk_fast`) shares: :func:`start` (ray
validity, near list, centre ball), :func:`frustum_exit`, :func:`depth_interval`,
:func:`leave` (finish / centre-ball jump / step cap when a lane leaves a frustum or tile),
:func:`cross_face` / :func:`next_face`, :func:`examine_candidate`, :func:`results`,
:class:`Counters`, and the parts of the loop state (:class:`Position`, :class:`Examined`,
:class:`Candidate`); the tree move is :mod:`.tree_walk`'s.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

import drjit as dr

from .cube import (dominant_face, face_axes, pixel_bounds, pixel_of_face, pixel_planes,
                   to_face)
from .packets import tri_vertices_prim
from .tree_walk import FROM_PARENT, tree_move
from .triangle import RaySetup, intersect_triangle, ray_setup
from .variant import types

T = types()
INF = float("inf")
NONE = 0xFFFFFFFF
#: The walk's loop form is flat: every iteration takes one find step and then tests the
#: candidate triangle of the lanes that have one. (A nested form, an inner loop finding each
#: lane's next candidate, measured 1.7-2.5x slower for ``pit`` on rays from surfaces and
#: shadow rays, ``reports/bench_loop_form.md``, 2026-12-14, and was removed; so was the
#: switch to masked straight-line code instead of real branches, measured 20x slower on a
#: rare branch.)
#: The ball the walk jumps has this fraction of the near list's radius: a triangle that
#: reaches into the jumped ball lies within the listing radius with a margin of half that
#: radius, far above the float32 rounding of either distance (``tests/test_near_centre.py``).
BALL_FRACTION = 0.5


@dataclass
class Counters:
    """Per-ray work counters (only in the kernel when asked for): frusta entered, tree nodes
    arrived at, fragments examined (read through the depth filter), triangle tests."""
    frusta: object
    nodes: object
    fragments: object
    tests: object

    @classmethod
    def zero(cls, width: int):
        """Counters of rays that have not moved: ``frusta`` is 1 (the first frustum), the
        others 0 (a subclass's added counters too)."""
        return cls(dr.full(T.UInt32, 1, width),
                   *(dr.zeros(T.UInt32, width) for _ in fields(cls)[1:]))


@dataclass
class Candidate:
    """The part of every walk's loop state that :func:`examine_candidate` reads and changes
    (besides ``active``): ``cand``, the triangle waiting for its test (NONE = none), and the
    best hit so far, ``best_*`` (``best_t`` starts at ``tmax``)."""
    cand: object
    best_t: object
    best_prim: object
    best_u: object
    best_v: object


@dataclass
class Position:
    """Where a lane is on the cube, in both walks' loop states: ``active`` (its ray is still
    traced), face ``f``, pixel ``(i, j)``, the ray parameter ``t_in`` where it entered its
    current frustum (a pixel's, or in the ``fast`` walk a tile's), the ray in that face's
    local coordinates ``(x0, y0, z0) + t (xd, yd, zd)`` (z = depth); ``pending_jump``: the
    ray has yet to cross the centre ball; ``steps``: frusta entered, against the cap;
    ``capped``: the cap was reached."""
    active: object
    f: object
    i: object
    j: object
    t_in: object
    x0: object
    y0: object
    z0: object
    xd: object
    yd: object
    zd: object
    pending_jump: object
    steps: object
    capped: object


@dataclass
class Examined:
    """The frustum a lane examines and what it scans next, in both walks' loop states: the
    ray's parameter range in it ends at ``t_out``, across its exit plane ``m_out`` (0..3,
    4 = never leaves); the tree walk's ``node`` (-1 = none) and the direction it was reached
    from (``from_``, :mod:`.tree_walk`); the fragment range being scanned, ``[fcur, fend)``."""
    t_out: object
    m_out: object
    node: object
    from_: object
    fcur: object
    fend: object


@dataclass
class WalkState(Examined, Position, Candidate):
    """The walk's loop state, one lane per ray (a Dr.Jit PyTree: ``dr.while_loop`` carries
    every field): a :class:`Position`, the :class:`Examined` frustum (the tree walk:
    ``pit`` only), a :class:`Candidate` and the counters."""
    counters: Counters | None = None


def _tri_vertices_prim(data, tri, active):
    """``(p0, p1, p2, prim)``: the corners of triangle ``tri`` and the row of the caller's
    ``faces`` a hit on it reports. With packed records ``tri`` names a record (as packed
    fragments do) and ``prim`` is the triangle it holds (``FastOptions.spatial_order``);
    without, ``tri`` itself."""
    if getattr(data, "packets", None) is not None:
        return tri_vertices_prim(data.packets, tri, active)
    return (*_tri_vertices(data, tri, active), tri)


def _tri_vertices(data, tri, active):
    """The corners (Array3f) of triangle ``tri`` from the unpacked corner arrays: nine
    scalar gathers."""
    out = []
    for c in range(3):
        idx = tri * 3 + c
        out.append(T.Array3f(dr.gather(T.Float, data.tris.px, idx, active),
                             dr.gather(T.Float, data.tris.py, idx, active),
                             dr.gather(T.Float, data.tris.pz, idx, active)))
    return out


@dataclass
class Start:
    """What every walk shares before its loop (:func:`start`): the ray's validity and
    triangle-test setup, the best hit after the near list, and the centre ball crossing
    (``tb0 < tb1``: where the ray enters / leaves the ball; ``t_c``, ``perp``: the ray's
    closest approach to the centre), the walk's first point ``q_start`` at ``t_start``."""
    q0: object
    d: object
    valid: object
    rs: RaySetup
    active: object
    best_t: object
    best_prim: object
    best_u: object
    best_v: object
    t_c: object
    perp: object
    tb0: object
    tb1: object
    pending_jump: object
    q_start: object
    t_start: object


def start(data, o, d, tmax, any_hit: bool) -> Start:
    """Ray validity, the near list (tested first, by every ray) and the centre ball."""
    c = data.center_o
    q0 = o - c
    dd = dr.squared_norm(d)
    valid = (dd > 0) & dr.isfinite(dd) & dr.all(dr.isfinite(q0)) & ~dr.isnan(tmax)
    rs = ray_setup(o, d)

    best_t = dr.select(valid, T.Float(tmax), T.Float(0.0))
    best_prim = dr.full(T.UInt32, NONE, dr.width(best_t))
    best_u = dr.zeros(T.Float, dr.width(best_t))
    best_v = dr.zeros(T.Float, dr.width(best_t))
    # Rays with tmax <= 0 (routed elsewhere: mirror images, light buffers) can hit nothing:
    # they skip the near list as they skip the walk.
    active = T.Bool(valid) & (best_t > 0)

    # --- Near list: triangles reaching within near_radius of the centre ---
    if data.near.count:
        k = T.UInt32(0)
        packets = getattr(data, "packets", None)
        # (with packed records, the near list names each triangle by its record)
        near_tris = data.near.tris if packets is None else packets.near

        def near_body(k, best_t, best_prim, best_u, best_v, active):
            tri = dr.gather(T.UInt32, near_tris, k)
            p0, p1, p2, prim = _tri_vertices_prim(data, tri, active)
            hit, t, u, v = intersect_triangle(rs, p0, p1, p2, best_t, active)
            best_t = dr.select(hit, t, best_t)
            best_prim = dr.select(hit, prim, best_prim)
            best_u = dr.select(hit, u, best_u)
            best_v = dr.select(hit, v, best_v)
            if any_hit:
                active = active & (~hit)
            return k + 1, best_t, best_prim, best_u, best_v, active

        k, best_t, best_prim, best_u, best_v, active = dr.while_loop(
            (k, best_t, best_prim, best_u, best_v, active),
            lambda k, bt, bp, bu, bv, a: a & (k < data.near.count_o), near_body)
        active = T.Bool(valid) & (best_prim == NONE) if any_hit else T.Bool(valid)

    # --- The ball around the centre: where the walk starts or jumps ---
    inv_dd = dr.rcp(dd)
    t_c = -dr.dot(q0, d) * inv_dd
    perp = dr.fma(d, t_c, q0)
    dist2 = dr.squared_norm(perp)
    r2 = data.near.ball_radius * data.near.ball_radius
    half = dr.sqrt(dr.maximum(r2 - dist2, 0.0) * inv_dd)
    has_ball = valid & (dist2 < r2) & (t_c + half > 0)
    tb0 = t_c - half
    tb1 = t_c + half
    start_in_ball = has_ball & (tb0 <= 0)
    pending_jump = has_ball & (tb0 > 0)
    q_start = dr.select(start_in_ball, dr.fma(d, tb1 - t_c, perp), q0)
    t_start = dr.select(start_in_ball, tb1, 0.0)
    active = active & (t_start < best_t)
    return Start(q0, d, valid, rs, active, best_t, best_prim, best_u, best_v, t_c, perp,
                 tb0, tb1, pending_jump, q_start, t_start)


def frustum_exit(u0, u1, v0, v1, t_in, x0, y0, z0, xd, yd, zd):
    """``(t_out, exit plane 0..3 or 4 = never)`` of the frustum ``[u0, u1] x [v0, v1]`` of
    the face in whose local coordinates the ray is ``(x0, y0, z0) + t (xd, yd, zd)``;
    ``t_out >= t_in``. Bounds from :func:`.cube.pixel_bounds` (a tile's are its border
    pixels'), so neighbours compute the same crossing parameter."""
    P0 = pixel_planes(x0, y0, z0, u0, u1, v0, v1)
    Pd = pixel_planes(xd, yd, zd, u0, u1, v0, v1)
    t_out = T.Float(INF)
    m_out = T.UInt32(4)
    for m in range(4):
        tm = dr.select(Pd[m] < 0, -P0[m] / Pd[m], INF)
        better = tm < t_out
        t_out = dr.select(better, tm, t_out)
        m_out = dr.select(better, T.UInt32(m), m_out)
    return dr.maximum(t_out, t_in), m_out


def depth_interval(data, t_in, t_out, best_t, z0, zd):
    """The ray's depth range ``[lo, hi]`` over ``[t_in, min(t_out, best_t)]`` (depth
    ``z0 + t zd``, linear in t), padded as the fragments' intervals are."""
    t_hi = dr.minimum(t_out, best_t)
    wa = dr.fma(t_in, zd, z0)
    wb = dr.select(dr.isinf(t_hi), dr.select(zd > 0, INF, dr.select(zd < 0, -INF, z0)),
                   dr.fma(t_hi, zd, z0))
    lo, hi = dr.minimum(wa, wb), dr.maximum(wa, wb)
    pad = data.pad_w_rel * dr.maximum(dr.abs(lo), dr.abs(hi)) + data.pad_w_abs
    return lo - pad, hi + pad


def next_face(st: Start, n: int, f, m, jump, t_exit):
    """Where a ray continues after leaving face ``f``'s frustum across its border plane
    ``m`` at ``t_exit`` (or, where ``jump``, after crossing the centre ball): the adjacent
    face, the pixel there and the ray in that face's local coordinates, as
    ``(f, i, j, x0, y0, z0, xd, yd, zd)``."""
    q0, d = st.q0, st.d
    _, s_ax, t_ax, _ = face_axes(f)
    axis = dr.select(m < 2, s_ax, t_ax)
    nf = 2 * axis + dr.select((m == 0) | (m == 2), T.UInt32(1), T.UInt32(0))
    q_e = dr.select(jump, dr.fma(d, st.tb1 - st.t_c, st.perp), dr.fma(d, t_exit, q0))
    nf = dr.select(jump, dominant_face(q_e), nf)
    ci, cj = pixel_of_face(q_e, nf, n)
    x0, y0, z0 = to_face(q0, nf)
    xd, yd, zd = to_face(d, nf)
    return nf, ci, cj, x0, y0, z0, xd, yd, zd


class Leave(NamedTuple):
    """What :func:`leave` decides for lanes leaving a frustum or tile at ``t_exit``."""
    jump: object     #: the ray crosses the centre ball next (and goes on at ``tb1``)
    t_next: object   #: where it goes on: ``tb1`` where it jumps, else ``t_exit``
    go: object       #: it goes on (not finished)
    active: object   #: ``active`` without the finished lanes
    capped: object   #: ``capped`` with the lanes that reached the step cap


def leave(st: Start, t_exit, m, active, best_t, pending_jump, steps, capped, cap: int) -> Leave:
    """The rule both walks apply when a lane leaves its frustum (``pit`` / ``abuffer``: a
    pixel; ``fast``: a pixel or a tile) at ``t_exit`` across plane ``m`` (4 = never): it jumps
    the centre ball when it reaches it (``pending_jump``); it is finished when its best hit
    (``best_t``, which starts at ``tmax``) lies before where it would go on, when it never
    leaves (``m == 4``), or at the step cap (``steps >= cap``; ``capped`` flags the lanes
    stopped by the cap alone)."""
    jump = pending_jump & (t_exit >= st.tb0)
    t_next = dr.select(jump, st.tb1, t_exit)
    finished = (best_t <= t_next) | (~jump & ((m == 4) | (steps >= cap)))
    capped = capped | (~jump & (m != 4) & (steps >= cap) & (best_t > t_next))
    return Leave(jump, t_next, ~finished, active & ~finished, capped)


def cross_face(st: Start, n: int, cond, m, jump, t_exit, f, i, j, x0, y0, z0, xd, yd, zd):
    """:func:`next_face` for the lanes of ``cond`` (a real branch), the others unchanged:
    ``(f, i, j, x0, y0, z0, xd, yd, zd)``."""
    def cross(f, i, j, x0, y0, z0, xd, yd, zd):
        return next_face(st, n, f, m, jump, t_exit)

    return if_(cond, cross, f, i, j, x0, y0, z0, xd, yd, zd)


def results(out, counters: bool) -> dict:
    """A walk's answers from its final state ``out`` (a :class:`WalkState` or
    :class:`.walk_fast.FastState`): ``t`` (inf on a miss), ``prim`` (NONE on a miss), ``u``,
    ``v``, ``capped``, and with ``counters`` every field of ``out.counters``."""
    miss = out.best_prim == NONE
    res = dict(t=dr.select(miss, INF, out.best_t), prim=out.best_prim, u=out.best_u,
               v=out.best_v, capped=out.capped)
    if counters:
        res.update({f.name: getattr(out.counters, f.name) for f in fields(out.counters)})
    return res


# No in-place operators (``a |= b``) inside branch functions: Dr.Jit arrays are
# mutated in place, which would leak into the masked-select form below.
def if_(cond, fn, *args):
    """Symbolic branch: Dr.Jit's LLVM backend really skips it for SIMD packets whose
    lanes are all False (measured 20x faster than a masked select on a rare branch)."""
    return dr.if_stmt(args=args, cond=cond, true_fn=fn, false_fn=lambda *a: a)


def examine_candidate(data, rs: RaySetup, s, any_hit: bool):
    """The step both walks end each iteration with: the watertight test of each lane's
    candidate triangle ``s.cand`` (NONE: none), keeping the nearer hit in ``s.best_*`` (any
    hit: the lane stops), and ``cand`` cleared. ``s`` is a walk state (its fields
    ``active``, ``cand``, ``best_t``, ``best_prim``, ``best_u``, ``best_v``)."""
    test = s.active & (s.cand != NONE)
    cand = s.cand

    def tri_test(active, best_t, best_prim, best_u, best_v):
        ok = cand != NONE
        p0, p1, p2, prim = _tri_vertices_prim(data, cand, ok)
        hit, t, u, v = intersect_triangle(rs, p0, p1, p2, best_t, ok)
        if any_hit:
            active = active & ~hit
        return (active, dr.select(hit, t, best_t), dr.select(hit, prim, best_prim),
                dr.select(hit, u, best_u), dr.select(hit, v, best_v))

    s.active, s.best_t, s.best_prim, s.best_u, s.best_v = if_(
        test, tri_test, s.active, s.best_t, s.best_prim, s.best_u, s.best_v)
    s.cand = dr.select(test, T.UInt32(NONE), cand)
    return s


def query(data, o, d, tmax, any_hit: bool, counters: bool):
    """Closest hit (``any_hit=False``) or first hit of rays ``o + t d``, ``0 < t < tmax``.

    ``data`` is an :class:`~apit_drjit.accel.ABufferAccel` or a
    :class:`~apit_drjit.accel.PitAccel`. Returns a dict of Dr.Jit arrays: ``t``, ``prim``
    (UInt32, NONE on a miss), ``u``, ``v``, ``capped`` and, with ``counters``, ``frusta``,
    ``nodes``, ``fragments``, ``tests``.
    """
    n = data.resolution
    pit = data.method == "pit"
    st = start(data, o, d, tmax, any_hit)
    q0, rs, active = st.q0, st.rs, st.active
    best_t, best_prim, best_u, best_v = st.best_t, st.best_prim, st.best_u, st.best_v
    pending_jump, q_start, t_start = st.pending_jump, st.q_start, st.t_start

    def pixel_exit(i, j, t_in, x0, y0, z0, xd, yd, zd):
        u0, u1 = pixel_bounds(i, n)
        v0, v1 = pixel_bounds(j, n)
        return frustum_exit(u0, u1, v0, v1, t_in, x0, y0, z0, xd, yd, zd)

    def enter_point(q):
        f = dominant_face(q)
        i, j = pixel_of_face(q, f, n)
        return f, i, j

    f, i, j = enter_point(q_start)
    t_in = T.Float(t_start)
    x0, y0, z0 = to_face(q0, f)
    xd, yd, zd = to_face(d, f)
    t_out, m_out = pixel_exit(i, j, t_in, x0, y0, z0, xd, yd, zd)
    pixel = (f * n + j) * n + i
    if pit:
        node = dr.gather(T.Int32, data.trees.entry, pixel, active)
        from_ = T.UInt32(FROM_PARENT)
        fcur = T.UInt32(0)
        fend = T.UInt32(0)
    else:
        node = T.Int32(-1)
        from_ = T.UInt32(0)
        fcur = dr.gather(T.UInt32, data.pixels.offset, pixel, active)
        fend = fcur + dr.gather(T.UInt32, data.pixels.count, pixel, active)
    steps = T.UInt32(1)
    capped = T.Bool(False)
    cap = 12 * n + 16

    cand = dr.full(T.UInt32, NONE, dr.width(best_t))
    s0 = WalkState(active=active, f=f, i=i, j=j, t_in=t_in, t_out=t_out, m_out=m_out,
                   x0=x0, y0=y0, z0=z0, xd=xd, yd=yd, zd=zd, node=node, from_=from_,
                   fcur=fcur, fend=fend, best_t=best_t, best_prim=best_prim, best_u=best_u,
                   best_v=best_v, pending_jump=pending_jump, steps=steps, capped=capped,
                   cand=cand, counters=Counters.zero(dr.width(best_t)) if counters else None)

    def next_frustum(active, f, i, j, t_in, t_out, m_out, z0, zd, node, from_, fcur, fend,
                     pending_jump, steps, capped, best_t, c0, x0, y0, xd, yd):
        """Lanes whose frustum is exhausted: stop, or step to the next frustum."""
        jump, t_next, step, active, capped = leave(st, t_out, m_out, active, best_t,
                                                   pending_jump, steps, capped, cap)
        m = m_out
        inner = ~jump & dr.select(m == 0, i > 0, dr.select(m == 1, i < n - 1,
                                                        dr.select(m == 2, j > 0, j < n - 1)))
        i = dr.select(step & inner & (m == 0), i - 1, dr.select(step & inner & (m == 1), i + 1, i))
        j = dr.select(step & inner & (m == 2), j - 1, dr.select(step & inner & (m == 3), j + 1, j))

        f, i, j, x0, y0, z0, xd, yd, zd = cross_face(st, n, step & ~inner, m, jump, t_out,
                                                     f, i, j, x0, y0, z0, xd, yd, zd)
        pending_jump = pending_jump & (~(step & jump))
        t_in = dr.select(step, t_next, t_in)
        n_t_out, n_m = pixel_exit(i, j, t_in, x0, y0, z0, xd, yd, zd)
        t_out = dr.select(step, n_t_out, t_out)
        m_out = dr.select(step, n_m, m_out)
        steps = steps + (dr.select(step, 1, 0))
        pixel = (f * n + j) * n + i
        if pit:
            # Per-pixel depth bounds: skip the tree when nothing can overlap.
            lo, hi = depth_interval(data, t_in, t_out, best_t, z0, zd)
            plo = dr.gather(T.Float, data.pixels.wlo, pixel, step)
            phi = dr.gather(T.Float, data.pixels.whi, pixel, step)
            enter = step & (plo <= hi) & (phi >= lo)
            node = dr.select(enter, dr.gather(T.Int32, data.trees.entry, pixel, enter), -1)
            from_ = T.UInt32(FROM_PARENT)
        else:
            b0 = dr.gather(T.UInt32, data.pixels.offset, pixel, step)
            fcur = dr.select(step, b0, fcur)
            fend = dr.select(step, b0 + dr.gather(T.UInt32, data.pixels.count, pixel, step), fend)
        c0 = c0 + dr.select(step, 1, 0)
        return (active, f, i, j, t_in, t_out, m_out, z0, zd, node, from_, fcur, fend,
                pending_jump, steps, capped, best_t, c0, x0, y0, xd, yd)

    def tree_step(node, from_, fcur, fend, lo, hi, c1):
        """One move of the pixel's tree walk (:func:`.tree_walk.tree_move`); on arrival at a
        node, its fragments are the range to scan."""
        mv = tree_move(data.trees, node, from_, lo, hi)
        fcur = dr.select(mv.arrive, mv.begin, fcur)
        fend = dr.select(mv.arrive, mv.begin + mv.count, fend)
        c1 = c1 + dr.select(mv.arrive, 1, 0)
        return mv.node, mv.from_, fcur, fend, lo, hi, c1

    def find_body(s: WalkState) -> WalkState:
        """One find step: next frustum, one tree move, one fragment through the depth filter
        (the first part of the flat loop's body)."""
        c0 = s.counters.frusta if counters else T.UInt32(0)
        c1 = s.counters.nodes if counters else T.UInt32(0)

        # --- 1. Next frustum, when this one has nothing left to examine ---
        idle = s.active & (s.cand == NONE) & (s.fcur >= s.fend) & (s.node < 0)
        (s.active, s.f, s.i, s.j, s.t_in, s.t_out, s.m_out, s.z0, s.zd, s.node, s.from_,
         s.fcur, s.fend, s.pending_jump, s.steps, s.capped, _, c0,
         s.x0, s.y0, s.xd, s.yd) = if_(
            idle, next_frustum, s.active, s.f, s.i, s.j, s.t_in, s.t_out, s.m_out, s.z0, s.zd,
            s.node, s.from_, s.fcur, s.fend, s.pending_jump, s.steps, s.capped, s.best_t, c0,
            s.x0, s.y0, s.xd, s.yd)
        lo, hi = depth_interval(data, s.t_in, s.t_out, s.best_t, s.z0, s.zd)

        # --- 2. One step of the pre-order walk of the pixel's tree (pit) ---
        if pit:
            tstep = s.active & (s.cand == NONE) & (s.fcur >= s.fend) & (s.node >= 0)
            s.node, s.from_, s.fcur, s.fend, _, _, c1 = if_(
                tstep, tree_step, s.node, s.from_, s.fcur, s.fend, lo, hi, c1)

        # --- 3. Examine one fragment: depth filter (pit) -> candidate triangle ---
        has = s.active & (s.cand == NONE) & (s.fcur < s.fend)
        if pit:
            wlo = dr.gather(T.Float, data.frags.wmin, s.fcur, has)
            whi = dr.gather(T.Float, data.frags.wmax, s.fcur, has)
            test = has & (wlo <= hi) & (whi >= lo)
        else:
            test = has
        s.cand = dr.select(test, dr.gather(T.UInt32, data.frags.tri, s.fcur, test), s.cand)
        s.fcur = dr.select(has, s.fcur + 1, s.fcur)
        if counters:
            s.counters.frusta, s.counters.nodes = c0, c1
            s.counters.fragments = s.counters.fragments + dr.select(has, 1, 0)
            s.counters.tests = s.counters.tests + dr.select(test, 1, 0)
        return s

    def body(s: WalkState):
        s = find_body(s)
        # --- Watertight triangle test on it (expensive, once per outer step) ---
        return (examine_candidate(data, rs, s, any_hit),)

    (out,) = dr.while_loop((s0,), lambda s: s.active, body)
    return results(out, counters)
