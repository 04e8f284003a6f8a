"""Ray queries: walk the pixel frusta in order of t (apit.md section 5).

One symbolic Dr.Jit loop per query. Each iteration a lane may (1) step to the next
frustum when its current one is exhausted, (2) take one step of the pre-order walk of
that pixel's tree (``pit``; parent links, no stack), and (3) examine one fragment and
run the watertight triangle test on it. Invariants:

* The frusta visited partition the ray's parameter range ``[0, tmax)``: each starts
  where the previous one ended (``t_in = t_out``), and the crossing parameter of a plane
  is computed from the same coefficients on both sides.
* The walk stops when the best hit so far lies before the start of the next frustum, at
  ``tmax``, or when the ray stays in its frustum forever (``t_out = inf``).
* Inside the ball of radius ``near_radius`` around the centre (where the projection is
  ill-conditioned) there is no frustum walk: every triangle that reaches into that ball
  is on the near list, which every ray tests first; the walk jumps across the ball. Rays
  that start at the centre (primary rays) therefore start directly in the frustum of
  their direction, with depth interval [0, inf).
* A frustum-step cap (``12 N + 16``, more than any arc on the cube can cross) guards
  against an endless walk; rays that reach it are flagged (``capped``), never silent.

Counters (frusta, nodes, fragments examined, triangle tests) exist only when asked for:
without them the loop state and the kernel do not contain them.
"""
from __future__ import annotations

import os

import drjit as dr

from .cube import (comp, dominant_face, face_axes, pixel_bounds, pixel_of_face, pixel_planes,
                   to_face)
from .triangle import intersect_triangle, ray_setup
from .variant import types

T = types()
INF = float("inf")
NONE = 0xFFFFFFFF
FROM_PARENT, FROM_LEFT, FROM_RIGHT = 0, 1, 2
#: Inner blocks as real branches (``dr.if_stmt``) instead of masked straight-line code.
BRANCHES = os.environ.get("APIT_WALK_BRANCHES", "1") == "1"
#: Loop form. ``flat`` (default): every iteration takes one find step (section 1-3 of
#: ``find_body``) and then tests the candidate triangle of the lanes that have one.
#: ``nested``: an inner loop finds each lane's next candidate, then the outer loop tests;
#: the lanes of a SIMD packet that found theirs wait there for the others, and since the
#: A-PIT's depth filter makes candidates rare and irregular, the wait dominates: the flat
#: form measured 1.7-2.5x faster for ``pit`` on rays from surfaces and shadow rays (three
#: meshes, N = 64-256, 100,000 rays) and 0.8-1.4x, mostly within noise, for ``abuffer``
#: (``reports/bench_loop_form.md``). ``APIT_WALK_LOOP=nested`` keeps the old form. Read
#: when a query is traced, so a test can switch it.
LOOP = os.environ.get("APIT_WALK_LOOP", "flat")
LOOP_FORMS = ("flat", "nested")


def _check_loop(value, name: str) -> None:
    if value not in LOOP_FORMS:
        raise ValueError(f"{name}={value!r}: expected 'flat' or 'nested'")


_check_loop(LOOP, "APIT_WALK_LOOP")


def _tri_vertices(data, tri, active):
    out = []
    for c in range(3):
        idx = tri * 3 + c
        out.append(T.Array3f(dr.gather(T.Float, data.px, idx, active),
                             dr.gather(T.Float, data.py, idx, active),
                             dr.gather(T.Float, data.pz, idx, active)))
    return out


def query(data, o, d, tmax, any_hit: bool, counters: bool):
    """Closest hit (``any_hit=False``) or first hit of rays ``o + t d``, ``0 < t < tmax``.

    ``data`` is an :class:`apit_drjit.accel.Accel`'s array bundle. Returns a dict of
    Dr.Jit arrays: ``t``, ``prim`` (UInt32, NONE on a miss), ``u``, ``v``, ``capped``
    and, with ``counters``, ``frusta``, ``nodes``, ``fragments``, ``tests``.
    """
    n = data.resolution
    pit = data.method == "pit"
    c = data.center_o
    q0 = o - c
    dd = dr.squared_norm(d)
    valid = (dd > 0) & dr.isfinite(dd) & dr.all(dr.isfinite(q0)) & ~dr.isnan(tmax)
    rs = ray_setup(o, d)

    best_t = dr.select(valid, T.Float(tmax), T.Float(0.0))
    best_prim = dr.full(T.UInt32, NONE, dr.width(best_t))
    best_u = dr.zeros(T.Float, dr.width(best_t))
    best_v = dr.zeros(T.Float, dr.width(best_t))
    active = T.Bool(valid)

    # --- Near list: triangles reaching within near_radius of the centre ---
    if data.near_count:
        k = T.UInt32(0)

        def near_body(k, best_t, best_prim, best_u, best_v, active):
            tri = dr.gather(T.UInt32, data.near_tris, k)
            p0, p1, p2 = _tri_vertices(data, tri, active)
            hit, t, u, v = intersect_triangle(rs, p0, p1, p2, best_t, active)
            best_t = dr.select(hit, t, best_t)
            best_prim = dr.select(hit, tri, best_prim)
            best_u = dr.select(hit, u, best_u)
            best_v = dr.select(hit, v, best_v)
            if any_hit:
                active = active & (~hit)
            return k + 1, best_t, best_prim, best_u, best_v, active

        k, best_t, best_prim, best_u, best_v, active = dr.while_loop(
            (k, best_t, best_prim, best_u, best_v, active),
            lambda k, bt, bp, bu, bv, a: a & (k < data.near_count_o), near_body)
        active = T.Bool(valid) & (best_prim == NONE) if any_hit else T.Bool(valid)

    # --- The ball around the centre: where the walk starts or jumps ---
    inv_dd = dr.rcp(dd)
    t_c = -dr.dot(q0, d) * inv_dd
    perp = dr.fma(d, t_c, q0)
    dist2 = dr.squared_norm(perp)
    r2 = data.near_radius * data.near_radius
    half = dr.sqrt(dr.maximum(r2 - dist2, 0.0) * inv_dd)
    has_ball = valid & (dist2 < r2) & (t_c + half > 0)
    tb0 = t_c - half
    tb1 = t_c + half
    start_in_ball = has_ball & (tb0 <= 0)
    pending_jump = has_ball & (tb0 > 0)
    q_start = dr.select(start_in_ball, dr.fma(d, tb1 - t_c, perp), q0)
    t_start = dr.select(start_in_ball, tb1, 0.0)
    active = active & (t_start < best_t)

    def frustum_exit(i, j, t_in, x0, y0, z0, xd, yd, zd):
        """(t_out, exit plane 0..3 or 4) of pixel (i, j) of the face in whose local
        coordinates the ray is ``(x0, y0, z0) + t (xd, yd, zd)``."""
        u0, u1 = pixel_bounds(i, n)
        v0, v1 = pixel_bounds(j, n)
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

    def enter_point(q):
        f = dominant_face(q)
        i, j = pixel_of_face(q, f, n)
        return f, i, j

    f, i, j = enter_point(q_start)
    t_in = T.Float(t_start)
    x0, y0, z0 = to_face(q0, f)
    xd, yd, zd = to_face(d, f)
    t_out, m_out = frustum_exit(i, j, t_in, x0, y0, z0, xd, yd, zd)
    pixel = (f * n + j) * n + i
    linear = int(getattr(data, "linear_below", 0)) if pit else 0
    if pit:
        node = dr.gather(T.Int32, data.entry, pixel, active)
        from_ = T.UInt32(FROM_PARENT)
        fcur = T.UInt32(0)
        fend = T.UInt32(0)
        if linear:
            # Shallow pixels: scan the pixel's fragments as a list, no tree.
            pc = dr.gather(T.UInt32, data.pix_count, pixel, active)
            flat = active & (pc <= linear)
            fcur = dr.select(flat, dr.gather(T.UInt32, data.pix_offset, pixel, flat), fcur)
            fend = dr.select(flat, fcur + pc, fend)
            node = dr.select(flat, -1, node)
    else:
        node = T.Int32(-1)
        from_ = T.UInt32(0)
        fcur = dr.gather(T.UInt32, data.pix_offset, pixel, active)
        fend = fcur + dr.gather(T.UInt32, data.pix_count, pixel, active)
    steps = T.UInt32(1)
    capped = T.Bool(False)
    cap = 12 * n + 16
    w_ = dr.width(best_t)
    cnt = [dr.full(T.UInt32, 1, w_)] + [dr.zeros(T.UInt32, w_) for _ in range(3)] if counters else []

    cand = dr.full(T.UInt32, NONE, dr.width(best_t))
    state = [active, f, i, j, t_in, t_out, m_out, z0, zd, node, from_, fcur, fend,
             best_t, best_prim, best_u, best_v, pending_jump, steps, capped, cand,
             x0, y0, xd, yd] + cnt
    NS = 25  # state entries before the counters

    def depth_interval(t_in, t_out, best_t, z0, zd):
        t_hi = dr.minimum(t_out, best_t)
        wa = dr.fma(t_in, zd, z0)
        wb = dr.select(dr.isinf(t_hi), dr.select(zd > 0, INF, dr.select(zd < 0, -INF, z0)),
                       dr.fma(t_hi, zd, z0))
        lo, hi = dr.minimum(wa, wb), dr.maximum(wa, wb)
        pad = data.pad_w_rel * dr.maximum(dr.abs(lo), dr.abs(hi)) + data.pad_w_abs
        return lo - pad, hi + pad

    # No in-place operators (``a |= b``) inside branch functions: Dr.Jit arrays are
    # mutated in place, which would leak into the masked-select form below.
    def if_(cond, fn, *args):
        """Symbolic branch: Dr.Jit's LLVM backend really skips it for SIMD packets whose
        lanes are all False (measured 20x faster than a masked select on a rare branch)."""
        if BRANCHES:
            return dr.if_stmt(args=args, cond=cond, true_fn=fn, false_fn=lambda *a: a)
        new = fn(*args)
        return tuple(dr.select(cond, b, a) for a, b in zip(args, new))

    def next_frustum(active, f, i, j, t_in, t_out, m_out, z0, zd, node, from_, fcur, fend,
                     pending_jump, steps, capped, best_t, c0, x0, y0, xd, yd):
        """Lanes whose frustum is exhausted: stop, or step to the next frustum."""
        jump = pending_jump & (t_out >= tb0)
        t_next = dr.select(jump, tb1, t_out)
        # best_t starts at tmax, so this also stops at tmax.
        finished = (best_t <= t_next) | (~jump & ((m_out == 4) | (steps >= cap)))
        capped = capped | (~jump & (m_out != 4) & (steps >= cap) & (best_t > t_next))
        active = active & (~finished)
        step = ~finished
        m = m_out
        inner = ~jump & dr.select(m == 0, i > 0, dr.select(m == 1, i < n - 1,
                                                        dr.select(m == 2, j > 0, j < n - 1)))
        i = dr.select(step & inner & (m == 0), i - 1, dr.select(step & inner & (m == 1), i + 1, i))
        j = dr.select(step & inner & (m == 2), j - 1, dr.select(step & inner & (m == 3), j + 1, j))

        def cross_face(f, i, j, x0, y0, z0, xd, yd, zd):
            # Adjacent face at a face border (or the far side of the centre ball).
            _, s_ax, t_ax, _ = face_axes(f)
            axis = dr.select(m < 2, s_ax, t_ax)
            nf = 2 * axis + dr.select((m == 0) | (m == 2), T.UInt32(1), T.UInt32(0))
            q_e = dr.select(jump, dr.fma(d, tb1 - t_c, perp), dr.fma(d, t_out, q0))
            nf = dr.select(jump, dominant_face(q_e), nf)
            ci, cj = pixel_of_face(q_e, nf, n)
            x0, y0, z0 = to_face(q0, nf)
            xd, yd, zd = to_face(d, nf)
            return nf, ci, cj, x0, y0, z0, xd, yd, zd

        f, i, j, x0, y0, z0, xd, yd, zd = if_(step & ~inner, cross_face, f, i, j,
                                              x0, y0, z0, xd, yd, zd)
        pending_jump = pending_jump & (~(step & jump))
        t_in = dr.select(step, t_next, t_in)
        n_t_out, n_m = frustum_exit(i, j, t_in, x0, y0, z0, xd, yd, zd)
        t_out = dr.select(step, n_t_out, t_out)
        m_out = dr.select(step, n_m, m_out)
        steps = steps + (dr.select(step, 1, 0))
        pixel = (f * n + j) * n + i
        if pit:
            # Per-pixel depth bounds: skip the tree when nothing can overlap.
            lo, hi = depth_interval(t_in, t_out, best_t, z0, zd)
            plo = dr.gather(T.Float, data.pix_wlo, pixel, step)
            phi = dr.gather(T.Float, data.pix_whi, pixel, step)
            enter = step & (plo <= hi) & (phi >= lo)
            node = dr.select(enter, dr.gather(T.Int32, data.entry, pixel, enter), -1)
            from_ = T.UInt32(FROM_PARENT)
            if linear:
                pc = dr.gather(T.UInt32, data.pix_count, pixel, enter)
                flat = enter & (pc <= linear)
                b0 = dr.gather(T.UInt32, data.pix_offset, pixel, flat)
                fcur = dr.select(flat, b0, fcur)
                fend = dr.select(flat, b0 + pc, fend)
                node = dr.select(flat, -1, node)
        else:
            b0 = dr.gather(T.UInt32, data.pix_offset, pixel, step)
            fcur = dr.select(step, b0, fcur)
            fend = dr.select(step, b0 + dr.gather(T.UInt32, data.pix_count, pixel, step), fend)
        c0 = c0 + dr.select(step, 1, 0)
        return (active, f, i, j, t_in, t_out, m_out, z0, zd, node, from_, fcur, fend,
                pending_jump, steps, capped, best_t, c0, x0, y0, xd, yd)

    def tree_step(node, from_, fcur, fend, lo, hi, c1):
        """One move of the stackless pre-order walk (parent links) of a pixel's PIT."""
        ok = node >= 0
        nd = dr.gather(T.Float, data.disc, node, ok)
        L = dr.gather(T.Int32, data.left, node, ok)
        R = dr.gather(T.Int32, data.right, node, ok)
        P = dr.gather(T.Int32, data.parent, node, ok)
        go_l = (lo < nd) & (L >= 0)
        go_r = (hi > nd) & (R >= 0)
        arrive = ok & (from_ == FROM_PARENT)
        b0 = dr.gather(T.UInt32, data.node_begin, node, arrive)
        fcur = dr.select(arrive, b0, fcur)
        fend = dr.select(arrive, b0 + dr.gather(T.UInt32, data.node_count, node, arrive), fend)
        c1 = c1 + dr.select(arrive, 1, 0)
        down_l = arrive & go_l
        down_r = (arrive & ~go_l & go_r) | ((from_ == FROM_LEFT) & go_r)
        up = ~down_l & ~down_r
        pl = dr.gather(T.Int32, data.left, P, up & (P >= 0))
        new_node = dr.select(down_l, L, dr.select(down_r, R, P))
        new_from = dr.select(up, dr.select(pl == node, T.UInt32(FROM_LEFT), T.UInt32(FROM_RIGHT)),
                             T.UInt32(FROM_PARENT))
        return new_node, new_from, fcur, fend, lo, hi, c1

    def find_body(*s):
        """One find step: next frustum, one tree move, one fragment through the depth filter
        (the body of the flat loop; repeated until a candidate in the nested form)."""
        (active, f, i, j, t_in, t_out, m_out, z0, zd, node, from_, fcur, fend,
         best_t, best_prim, best_u, best_v, pending_jump, steps, capped, cand,
         x0, y0, xd, yd) = s[:NS]
        cnt = list(s[NS:])
        c0 = cnt[0] if counters else T.UInt32(0)
        c1 = cnt[1] if counters else T.UInt32(0)

        # --- 1. Next frustum, when this one has nothing left to examine ---
        idle = active & (cand == NONE) & (fcur >= fend) & (node < 0)
        (active, f, i, j, t_in, t_out, m_out, z0, zd, node, from_, fcur, fend, pending_jump,
         steps, capped, _, c0, x0, y0, xd, yd) = if_(
            idle, next_frustum, active, f, i, j, t_in, t_out, m_out, z0, zd, node, from_, fcur,
            fend, pending_jump, steps, capped, best_t, c0, x0, y0, xd, yd)
        lo, hi = depth_interval(t_in, t_out, best_t, z0, zd)

        # --- 2. One step of the pre-order walk of the pixel's tree (pit) ---
        if pit:
            tstep = active & (cand == NONE) & (fcur >= fend) & (node >= 0)
            node, from_, fcur, fend, _, _, c1 = if_(tstep, tree_step, node, from_, fcur, fend, lo, hi, c1)

        # --- 3. Examine one fragment: depth filter (pit) -> candidate triangle ---
        has = active & (cand == NONE) & (fcur < fend)
        if pit:
            wlo = dr.gather(T.Float, data.frag_wmin, fcur, has)
            whi = dr.gather(T.Float, data.frag_wmax, fcur, has)
            test = has & (wlo <= hi) & (whi >= lo)
        else:
            test = has
        cand = dr.select(test, dr.gather(T.UInt32, data.frag_tri, fcur, test), cand)
        fcur = dr.select(has, fcur + 1, fcur)
        if counters:
            cnt[0], cnt[1] = c0, c1
            cnt[2] = cnt[2] + (dr.select(has, 1, 0))
            cnt[3] = cnt[3] + (dr.select(test, 1, 0))
        return (active, f, i, j, t_in, t_out, m_out, z0, zd, node, from_, fcur, fend,
                best_t, best_prim, best_u, best_v, pending_jump, steps, capped, cand,
                x0, y0, xd, yd, *cnt)

    def body(*s):
        # --- Find the next candidate triangle (one step, or an inner loop: see LOOP) ---
        _check_loop(LOOP, "apit_drjit.walk.LOOP")
        if LOOP == "flat":
            s = list(find_body(*s))
        else:
            s = list(dr.while_loop(tuple(s), lambda *s: s[0] & (s[20] == NONE), find_body))
        active, best_t, best_prim, best_u, best_v, cand = s[0], s[13], s[14], s[15], s[16], s[20]
        # --- Watertight triangle test on it (expensive, once per outer step) ---
        test = active & (cand != NONE)

        def tri_test(active, best_t, best_prim, best_u, best_v):
            ok = cand != NONE
            p0, p1, p2 = _tri_vertices(data, cand, ok)
            hit, t, u, v = intersect_triangle(rs, p0, p1, p2, best_t, ok)
            if any_hit:
                active = active & ~hit
            return (active, dr.select(hit, t, best_t), dr.select(hit, cand, best_prim),
                    dr.select(hit, u, best_u), dr.select(hit, v, best_v))

        s[0], s[13], s[14], s[15], s[16] = if_(test, tri_test, active, best_t, best_prim, best_u, best_v)
        s[20] = dr.select(test, T.UInt32(NONE), cand)
        return tuple(s)

    out = dr.while_loop(tuple(state), lambda *s: s[0], body)
    best_t, best_prim, best_u, best_v = out[13:17]
    capped = out[19]
    miss = best_prim == NONE
    res = dict(t=dr.select(miss, INF, best_t), prim=best_prim, u=best_u, v=best_v, capped=capped)
    if counters:
        res.update(frusta=out[NS], nodes=out[NS + 1], fragments=out[NS + 2], tests=out[NS + 3])
    return res
