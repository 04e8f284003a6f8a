"""A parallel light buffer: exact shadow rays to a directional light (issue 15).

A directional light's shadow rays are parallel: every one runs along the same direction
``W`` (unit, towards the light). Seen along ``W`` the scene is one orthographic image, so
one grid on the plane perpendicular to ``W`` (``G`` x ``G`` cells over the scene's
projection) holds, per cell, every triangle whose projection may cover the cell, sorted
by its farthest depth towards the light (``wmax``, descending). A shadow ray whose
segment projects into at most 2 x 2 cells (its start and end cells; Mitsuba's spawn offset
makes a directional shadow ray's projection a short segment, not a point) is answered from
those cells' lists alone: it scans each list in order, tests each entry whose depth
interval ``[wmin, wmax]`` overlaps the ray's, and leaves a list at the first entry with
``wmax`` below the ray's lower depth (every later one lies wholly behind the ray's start,
away from the light); it stops at the first hit. It is the
orthographic form of the light-centred structures' direct path, Haines and Greenberg's
Light Buffer (1986) made exact: the answer is the watertight test of
:mod:`.triangle` on the ray's own ``o, d, tmax``, as every other structure's.

Coordinates: ``u = p . U``, ``v = p . V``, ``w = p . W`` in world units (``U, V, W``
orthonormal, right-handed); cell ``(i, j)`` covers ``u0 + i cu <= u < u0 + (i + 1) cu`` and
likewise in ``v``; cell index ``j G + i``.

Exactness (the invariant the tests check against the brute force and Mitsuba's
``ray_test``): a triangle goes into every cell its projected bounding box, widened by
``pad`` on each side, touches; its depth interval is widened by ``pad`` too.
``pad = 1e-5 (M + E)`` (``M``: the largest vertex coordinate, ``E``: the scene's extent),
about 40 times the float32 rounding of a projected coordinate (``~4 M 2^-24``) and of the
watertight test's reach outside a triangle. A ray is *taken* only when the float32 cells of
its start ``o`` and end ``o + tmax d`` are inside the grid and at most one cell apart in
each axis: then the whole segment projects, up to that rounding, into the box of cells
between them (a projection is linear); any point the ray's test can hit lies on it, inside
the projection of its triangle, which therefore reaches one of those cells' widened bounds
and is listed there; its depth lies between the ray's end depths. A ray that is not taken
(not parallel enough, ``tmax`` infinite, outside the grid, invalid) gets no answer here:
the caller traces it with the observer's structure (:meth:`ParallelAccel.occluded` returns
which rays it answered).

Memory: 16 bytes per entry (a packed ``(wmin, wmax, bits(tri), 0)`` record) and 48 per
triangle (its corners, packed as :mod:`.packets` does), 8 per cell; the number of entries is
counted, and checked against ``max_bytes``, before anything is allocated for them.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import drjit as dr
import numpy as np

from .accel import as_rays, default_max_bytes, validate_mesh
from .fragments import lanes_of
from .packets import corners, triangle_records
from .triangle import intersect_triangle, ray_setup
from .variant import backend, types

T = types()

#: Cells per side of the grid: at most this many.
MAX_RESOLUTION = 4096
#: The padding of cell bounds and depth intervals, relative to ``M + E`` (module docstring).
PAD_REL = 1e-5
#: Build memory per entry (the record, and the cell, triangle, depth and sort arrays that
#: make it), used for the estimate checked before the entries are allocated.
BYTES_PER_ENTRY = 64


def suggested_resolution(triangles: int) -> int:
    """Cells per side for a scene of ``triangles`` triangles: the power of two nearest
    ``3 sqrt(triangles)``, within [128, 1024] (``reports/bench_parallel.md``, 2026-12-18:
    of 128-1024, 1024 was fastest on the Armadillo and the Buddha, 69-100 K triangles,
    256-1024 within 10 % on the 5 K-triangle bunny)."""
    x = 3.0 * np.sqrt(max(int(triangles), 1))
    return int(min(max(2 ** int(round(np.log2(x))), 128), 1024))


class ParallelBudgetError(MemoryError):
    """The grid's entries would need more memory than ``max_bytes`` allows; nothing was
    allocated for them."""


def basis(toward) -> np.ndarray:
    """Rows ``U, V, W`` (float64, orthonormal, right-handed) with ``W`` the unit vector of
    ``toward``; a ValueError names ``toward`` when it is not a finite nonzero 3-vector."""
    w = np.asarray(toward, np.float64).reshape(-1)
    if w.shape != (3,) or not np.isfinite(w).all() or not np.any(w != 0):
        raise ValueError(f"toward: expected a finite nonzero 3-vector, got "
                         f"{np.asarray(toward).tolist()}")
    w = w / np.linalg.norm(w)
    a = np.zeros(3)
    a[int(np.argmin(np.abs(w)))] = 1.0
    u = np.cross(a, w)
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    return np.stack([u, v, w])


@dataclass(frozen=True)
class ParallelAccel:
    """The grid of one directional light (built by :func:`build_parallel`). ``toward``:
    the unit vector towards the light; ``resolution``: cells per side ``G``; the other
    fields are Dr.Jit arrays and opaque scalars the query reads (see the module docstring)."""
    toward: tuple
    resolution: int
    axes: tuple          # 9 opaque Floats: U, V, W
    u0: object
    v0: object
    inv_cu: object
    inv_cv: object
    g: object            # opaque UInt32 G
    pad: object          # opaque Float
    offset: object       # UInt32 per cell
    count: object        # UInt32 per cell
    entries: object      # Float, 4 per entry
    tris: object         # Float, 12 per triangle
    w_floor: object = None  # opaque Float: no triangle's padded depth lies below it
    stats: dict = field(default_factory=dict)

    def occluded(self, origins, directions, tmax):
        """``(taken, occluded)`` (Bool arrays) for rays ``origins + t directions``, ``0 < t <
        tmax``: ``taken`` where this grid answers the ray, ``occluded`` its answer there
        (False elsewhere: such rays must be traced by another structure)."""
        taken, occ, _ = self._scan(*as_rays(origins, directions, tmax), counters=False)
        return taken, occ

    def occluded_counted(self, origins, directions, tmax):
        """:meth:`occluded` and the per-ray counters ``{fragments, tests, iterations}``
        (entries read, triangle tests, loop iterations; 0 on rays not taken)."""
        return self._scan(*as_rays(origins, directions, tmax), counters=True)

    def intersect(self, origins, directions, tmax=float("inf"), counters: bool = False):
        """Closest hits: ``(taken, t, prim, u, v, counters)`` for rays ``origins + t
        directions``, ``0 < t < tmax``, that run away from ``toward`` (an orthographic
        camera's rays, for a grid built towards the camera): ``taken`` where this grid
        answers the ray, ``t`` (inf on a miss), ``prim`` (Int32 row of ``faces``, -1 on a
        miss), ``u``, ``v`` the watertight test's. Rays not taken (not parallel enough,
        running towards ``toward``, outside the grid, invalid) must be traced by another
        structure. ``tmax`` may be infinite: the segment that matters ends where the ray
        passes below every triangle's depth (:attr:`w_floor`)."""
        o, d, tm = as_rays(origins, directions, tmax)
        return self._scan(o, d, tm, counters=counters, closest=True)

    def _scan(self, o, d, tm, counters: bool, closest: bool = False):
        U, V, W = (T.Array3f(*self.axes[3 * k:3 * k + 3]) for k in range(3))
        tm_ray = tm
        if closest:
            # A ray running away from W (dW < 0) passes below every triangle's padded depth
            # range once w(t) = w_s + t dW < w_floor: no hit lies beyond t_cap (widened by
            # 1e-4 relative and one padding, far beyond the float32 rounding of ws, dW).
            dw = dr.dot(d, W)
            gap = dr.maximum(dr.dot(o, W) - self.w_floor, 0.0) + self.pad
            t_cap = dr.select(dw < 0, gap / -dw * 1.0001, float("inf"))
            tm = dr.minimum(tm, t_cap)
        end = dr.fma(d, tm, o)
        g = T.Float(self.g)
        valid = (dr.all(dr.isfinite(o)) & dr.all(dr.isfinite(d)) & dr.isfinite(tm)
                 & (tm > 0) & (dr.squared_norm(d) > 0) & dr.all(dr.isfinite(end)))
        if closest:
            valid &= dw < 0

        def cell_of(p):
            x = dr.floor((dr.dot(p, U) - self.u0) * self.inv_cu)
            y = dr.floor((dr.dot(p, V) - self.v0) * self.inv_cv)
            return x, y

        xs, ys = cell_of(o)
        xe, ye = cell_of(end)
        x_lo, x_hi = dr.minimum(xs, xe), dr.maximum(xs, xe)
        y_lo, y_hi = dr.minimum(ys, ye), dr.maximum(ys, ye)
        # The segment's cells: at most 2 x 2 (Mitsuba's spawn offset moves a shadow ray's
        # origin off the line to the light's far point, so its projection is a short
        # segment, not a point, and may cross a cell border).
        taken = (valid & (x_hi - x_lo <= 1) & (y_hi - y_lo <= 1) & (x_lo >= 0) & (y_lo >= 0)
                 & (x_hi < g) & (y_hi < g))
        # A segment whose cells all lie beyond one side of the grid passes outside every
        # triangle's padded projected box (the grid spans them all, with two paddings to
        # spare): answered, a miss, without a scan.
        outside = valid & ((x_hi < 0) | (y_hi < 0) | (x_lo >= g) | (y_lo >= g))
        xl = T.UInt32(dr.select(taken, x_lo, 0.0))
        yl = T.UInt32(dr.select(taken, y_lo, 0.0))
        nx = T.UInt32(dr.select(taken, x_hi - x_lo, 0.0)) + 1
        ncell = nx * (T.UInt32(dr.select(taken, y_hi - y_lo, 0.0)) + 1)
        ws, we = dr.dot(o, W), dr.dot(end, W)
        lo = dr.minimum(ws, we) - self.pad
        hi = dr.maximum(ws, we) + self.pad
        cell = yl * self.g + xl
        cur = dr.gather(T.UInt32, self.offset, cell, taken)
        stop_at = cur + dr.gather(T.UInt32, self.count, cell, taken)
        rs = ray_setup(o, d)
        width = dr.width(tm)
        zero = dr.zeros(T.UInt32, width)
        state = (T.Bool(taken), zero, cur, stop_at, dr.zeros(T.Bool, width), zero, zero, zero)
        tris = self.tris
        if closest:
            taken_c, *rest = self._closest(o, d, tm_ray, rs, taken, ws, lo, hi, cur, stop_at,
                                           nx, ncell, xl, yl, state, counters)
            return (taken_c | outside, *rest)

        def body(active, k, cur, stop_at, hit, n_read, n_test, n_iter):
            has = active & (cur < stop_at)
            r = dr.gather(T.Array4f, self.entries, cur, has)
            behind = has & (r[1] < lo)
            test = has & ~behind & (r[0] <= hi)
            tri = dr.reinterpret_array(T.UInt32, r[2])

            def tri_test(hit):
                h, *_ = intersect_triangle(rs, *corners(tris, tri, test), tm, test)
                return (hit | h,)

            (hit,) = dr.if_stmt(args=(hit,), cond=test, true_fn=tri_test,
                                false_fn=lambda h: (h,))
            if counters:
                n_read = n_read + dr.select(has, 1, 0)
                n_test = n_test + dr.select(test, 1, 0)
                n_iter = n_iter + dr.select(active, 1, 0)
            # This cell's list is done (exhausted, or the rest lies behind the ray): the
            # segment's next cell, if any.
            done = ~has | behind | (cur + 1 >= stop_at)
            move = active & ~hit & done & (k + 1 < ncell)
            k, cur, stop_at = self._next_cell(move, k, cur, stop_at, nx, xl, yl)
            active = active & ~hit & (~done | move)
            return active, k, cur, stop_at, hit, n_read, n_test, n_iter

        _, _, _, _, hit, n_read, n_test, n_iter = dr.while_loop(
            state, lambda a, *rest: a, body, label="apit parallel light buffer")
        cnt = dict(fragments=n_read, tests=n_test, iterations=n_iter) if counters else None
        return taken | outside, taken & hit, cnt

    def _next_cell(self, move, k, cur, stop_at, nx, xl, yl):
        """Both scans' step along a list: the lanes ``move`` go to the segment's next cell
        (``k + 1`` of its ``nx``-wide box of cells from ``(xl, yl)``), the others to their
        list's next entry. Returns ``(k, cur, stop_at)``."""
        k = dr.select(move, k + 1, k)
        row = k // nx
        nxt = (yl + row) * self.g + xl + (k - row * nx)
        off = dr.gather(T.UInt32, self.offset, nxt, move)
        stop_at = dr.select(move, off + dr.gather(T.UInt32, self.count, nxt, move), stop_at)
        return k, dr.select(move, off, cur + 1), stop_at

    def _closest(self, o, d, tm, rs, taken, ws, lo, hi, cur, stop_at, nx, ncell, xl, yl,
                 state, counters):
        """The closest-hit scan of :meth:`intersect`: each of the segment's cells' lists in
        order (``wmax`` descending: nearest the camera first) until its first entry wholly
        below the ray's lower depth, which rises to the best hit's as hits are found (every
        later entry of the list lies wholly beyond it); every entry overlapping the ray's
        depth range is tested, so the nearest hit of the segment is found."""
        W = T.Array3f(*self.axes[6:9])
        tris = self.tris
        width = dr.width(tm)
        best_t = dr.select(taken, tm, 0.0) + dr.zeros(T.Float, width)
        prim = dr.full(T.Int32, -1, width)
        bu, bv = dr.zeros(T.Float, width), dr.zeros(T.Float, width)
        active, k, _, _, _, n_read, n_test, n_iter = state
        lo = lo + dr.zeros(T.Float, width)

        def body(active, k, cur, stop_at, lo, best_t, prim, bu, bv, n_read, n_test, n_iter):
            has = active & (cur < stop_at)
            r = dr.gather(T.Array4f, self.entries, cur, has)
            behind = has & (r[1] < lo)
            test = has & ~behind & (r[0] <= hi)
            tri = dr.reinterpret_array(T.UInt32, r[2])

            def tri_test(best_t, prim, bu, bv, lo):
                h, t, u, v = intersect_triangle(rs, *corners(tris, tri, test), best_t, test)
                best_t = dr.select(h, t, best_t)
                prim = dr.select(h, T.Int32(tri), prim)
                bu, bv = dr.select(h, u, bu), dr.select(h, v, bv)
                w_hit = dr.dot(dr.fma(d, t, o), W)
                lo = dr.select(h, dr.minimum(ws, w_hit) - self.pad, lo)
                return best_t, prim, bu, bv, lo

            best_t, prim, bu, bv, lo = dr.if_stmt(
                args=(best_t, prim, bu, bv, lo), cond=test, true_fn=tri_test,
                false_fn=lambda *a: a)
            if counters:
                n_read = n_read + dr.select(has, 1, 0)
                n_test = n_test + dr.select(test, 1, 0)
                n_iter = n_iter + dr.select(active, 1, 0)
            done = ~has | behind | (cur + 1 >= stop_at)
            move = active & done & (k + 1 < ncell)
            k, cur, stop_at = self._next_cell(move, k, cur, stop_at, nx, xl, yl)
            active = active & (~done | move)
            return active, k, cur, stop_at, lo, best_t, prim, bu, bv, n_read, n_test, n_iter

        out = dr.while_loop((active, k, cur, stop_at, lo, best_t, prim, bu, bv, n_read, n_test,
                             n_iter), lambda a, *rest: a, body,
                            label="apit parallel buffer, closest hit")
        _, _, _, _, _, best_t, prim, bu, bv, n_read, n_test, n_iter = out
        hit = taken & (prim >= 0)
        t = dr.select(hit, best_t, float("inf"))
        cnt = dict(fragments=n_read, tests=n_test, iterations=n_iter) if counters else None
        return taken, t, dr.select(hit, prim, -1), bu, bv, cnt

    def __repr__(self):
        s = self.stats
        return (f"ParallelAccel(toward={tuple(round(x, 6) for x in self.toward)}, "
                f"resolution={self.resolution}, triangles={s.get('triangles')}, "
                f"entries={s.get('entries')}, bytes={s.get('bytes')})")


def build_parallel(vertices, faces, toward, resolution: int = 512, *,
                   max_bytes: int | None = None) -> ParallelAccel:
    """The parallel light buffer of the light seen in direction ``toward`` (a 3-vector
    pointing from the scene to the light; any length), ``resolution`` cells per side.

    :param vertices: float32 (V, 3) world positions; :param faces: int (F, 3) indices.
    Triangles with a NaN or infinite vertex raise (they cannot be placed); zero-area ones
    can never be hit by the watertight test and are left out, counted in
    ``stats["degenerate_triangles"]``. ``max_bytes``: the build's memory budget (default
    :func:`.accel.default_max_bytes`); a grid over it raises :class:`ParallelBudgetError`
    naming the entry count before allocating them.
    """
    t_all = time.perf_counter()
    if not isinstance(resolution, (int, np.integer)) or not 1 <= resolution <= MAX_RESOLUTION:
        raise ValueError(f"resolution={resolution!r}: expected an integer in "
                         f"[1, {MAX_RESOLUTION}]")
    g = int(resolution)
    # The float32 axes the query projects with, used by the build too (any linear
    # projection is exact for the argument; build and query must only share it).
    exact = basis(toward)
    axes = exact.astype(np.float32).astype(np.float64)
    v, f = validate_mesh(vertices, faces)
    max_bytes = default_max_bytes() if max_bytes is None else int(max_bytes)
    nt = len(f)
    tri = v[f] if nt else np.zeros((0, 3, 3), np.float32)
    finite = np.isfinite(tri).all(axis=(1, 2))
    if not finite.all():
        first = int(np.nonzero(~finite)[0][0])
        raise ValueError(f"vertices: {int((~finite).sum())} triangle(s) have a NaN or infinite "
                         f"vertex (first: face {first} = {f[first].tolist()})")
    t64 = tri.astype(np.float64)
    degenerate = ~np.any(np.cross(t64[:, 1] - t64[:, 0], t64[:, 2] - t64[:, 0]) != 0, axis=1)
    usable = ~degenerate
    # Projected corners (float64), per triangle: (F, 3 corners) each of u, v, w.
    proj = t64 @ axes.T  # (F, 3, 3): [..., 0] = u, 1 = v, 2 = w
    if usable.any():
        pu = proj[usable]
        big = float(np.abs(t64[usable]).max())
        lo_uv = pu.min(axis=(0, 1))
        hi_uv = pu.max(axis=(0, 1))
        extent = float((hi_uv - lo_uv).max())
    else:
        big, extent = 1.0, 1.0
        lo_uv = hi_uv = np.zeros(3)
    pad = PAD_REL * (big + extent) if big + extent > 0 else PAD_REL
    # float32 values: the query's, so that build and query place a point alike.
    u0 = float(np.float32(lo_uv[0] - 2 * pad))
    v0 = float(np.float32(lo_uv[1] - 2 * pad))
    cu = max(float(hi_uv[0] - lo_uv[0] + 4 * pad) / g, 1e-30)
    cv = max(float(hi_uv[1] - lo_uv[1] + 4 * pad) / g, 1e-30)
    inv_cu, inv_cv = float(np.float32(1.0 / cu)), float(np.float32(1.0 / cv))
    cu, cv = 1.0 / inv_cu, 1.0 / inv_cv   # the float32 scale the query uses

    t0 = time.perf_counter()
    ids = np.nonzero(usable)[0].astype(np.uint32)
    bmin = proj[ids].min(axis=1) - pad        # (K, 3)
    bmax = proj[ids].max(axis=1) + pad
    # Cell ranges per usable triangle, in Dr.Jit (float64: the box bounds are exact sums).
    D = T.Float64
    gi = []
    for k, (c0, inv) in enumerate(((u0, 1.0 / cu), (v0, 1.0 / cv))):
        a = dr.clip(dr.floor((D(bmin[:, k]) - c0) * inv), 0.0, g - 1.0)
        b = dr.clip(dr.floor((D(bmax[:, k]) - c0) * inv), 0.0, g - 1.0)
        gi.append((T.UInt32(a), T.UInt32(b)))
    (i0, i1), (j0, j1) = gi
    wdt = i1 - i0 + 1
    cnt = wdt * (j1 - j0 + 1)
    dr.eval(i0, j0, wdt, cnt)
    total = int(dr.sum(T.Float64(cnt))[0]) if len(ids) else 0
    est = total * BYTES_PER_ENTRY + nt * 48 + g * g * 8
    if est > max_bytes or total >= 2**31:
        raise ParallelBudgetError(
            f"build_parallel(resolution={g}, {nt} triangles): {total:,} (triangle, cell) "
            f"entries need about {est / 2**30:.2f} GiB (limit: max_bytes = "
            f"{max_bytes / 2**30:.2f} GiB and 2^31 entries); lower the resolution")

    # Packed triangle corners (:mod:`.packets`' layout), one record at least.
    flat = tri.reshape(-1, 3) if nt else np.zeros((3, 3), np.float32)
    tris = triangle_records(*(T.Float(np.ascontiguousarray(flat[:, k])) for k in range(3)))
    # float32 of the padded bounds: within half a float32 spacing of them, far inside the
    # padding (1e-5 of the scene), so still outside the triangle's true depth range.
    wlo = T.Float(np.float32(bmin[:, 2]))
    whi = T.Float(np.float32(bmax[:, 2]))
    ids_d = T.UInt32(ids)
    if total:
        p, local = lanes_of(cnt, total)  # the triangle of each entry, its cell's rank in it
        w = dr.maximum(dr.gather(T.UInt32, wdt, p), 1)   # no division by 0 in tail lanes
        jj = local // w
        cell = ((dr.gather(T.UInt32, j0, p) + jj) * g + dr.gather(T.UInt32, i0, p)
                + (local - jj * w))
        e_whi = dr.gather(T.Float, whi, p)
        dr.eval(cell, e_whi)
        order = dr.argsort(-e_whi)                       # stable: wmax descending
        order = dr.gather(T.UInt32, order, dr.argsort(dr.gather(T.UInt32, cell, order)))
        src = dr.gather(T.UInt32, p, order)
        cell_sorted = dr.gather(T.UInt32, cell, order)
        entries = dr.zeros(T.Float, 4 * total)
        k = dr.arange(T.UInt32, total) * 4
        dr.scatter(entries, dr.gather(T.Float, wlo, src), k)
        dr.scatter(entries, dr.gather(T.Float, whi, src), k + 1)
        dr.scatter(entries, dr.reinterpret_array(T.Float, dr.gather(T.UInt32, ids_d, src)),
                   k + 2)
        count = dr.zeros(T.UInt32, g * g)
        dr.scatter_reduce(dr.ReduceOp.Add, count, T.UInt32(1), cell_sorted)
    else:
        entries = dr.zeros(T.Float, 4)
        count = dr.zeros(T.UInt32, g * g)
    offset = dr.prefix_sum(count)
    dr.eval(entries, count, offset, tris)
    dr.sync_thread()
    build_ms = (time.perf_counter() - t0) * 1e3
    nbytes = 16 * max(total, 1) + 48 * max(nt, 1) + 8 * g * g
    a32 = [dr.opaque(T.Float, float(x)) for x in axes.reshape(-1)]
    stats = dict(method="parallel", resolution=g, triangles=nt, entries=total,
                 degenerate_triangles=int(degenerate.sum()),
                 empty_cells=int(dr.count(count == 0)[0]),
                 cells=g * g, max_entries_per_cell=int(dr.max(count)[0]) if g else 0,
                 bytes=nbytes, pad=pad, build_ms=build_ms,
                 total_ms=(time.perf_counter() - t_all) * 1e3, backend=backend(),
                 toward=[float(x) for x in exact[2]])
    return ParallelAccel(
        toward=tuple(float(x) for x in exact[2]), resolution=g, axes=tuple(a32),
        u0=dr.opaque(T.Float, u0), v0=dr.opaque(T.Float, v0),
        inv_cu=dr.opaque(T.Float, inv_cu), inv_cv=dr.opaque(T.Float, inv_cv),
        g=dr.opaque(T.UInt32, g), pad=dr.opaque(T.Float, float(pad)),
        offset=offset, count=count, entries=entries, tris=tris,
        w_floor=dr.opaque(T.Float, float(np.float32(bmin[:, 2].min())) if len(ids) else 0.0),
        stats=stats)
