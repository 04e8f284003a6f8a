"""Watertight ray-triangle intersection (Woop, Benthin and Wald, JCGT 2013).

Per ray, :func:`ray_setup` computes the axis permutation and shear once; per candidate
triangle, :func:`intersect_triangle` gives the hit. Edge functions that round to exactly
zero are recomputed in double precision, which is what makes the test watertight along
shared edges and vertices: a ray through an edge hits at least one of its triangles.

Barycentrics follow Mitsuba: the hit point is ``(1-u-v) p0 + u p1 + v p2``.
A hit counts when ``tmin < t < tmax`` (strict on both ends; t in units of ``d``).
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr

from .cube import comp
from .variant import types

T = types()


@dataclass
class RaySetup:
    o: object
    kx: object
    ky: object
    kz: object
    sx: object
    sy: object
    sz: object


def ray_setup(o, d) -> RaySetup:
    """Permutation (kz = dominant axis of ``d``) and shear constants of a ray."""
    ax, ay, az = dr.abs(d[0]), dr.abs(d[1]), dr.abs(d[2])
    kz = dr.select((ax >= ay) & (ax >= az), T.UInt32(0), dr.select(ay >= az, T.UInt32(1), T.UInt32(2)))
    kx = dr.select(kz == 2, 0, kz + 1)
    ky = dr.select(kx == 2, 0, kx + 1)
    dz = comp(d, kz)
    # Preserve winding so that the sign tests below keep their meaning.
    swap = dz < 0
    kx, ky = dr.select(swap, ky, kx), dr.select(swap, kx, ky)
    sz = dr.rcp(dz)
    sx = comp(d, kx) * sz
    sy = comp(d, ky) * sz
    return RaySetup(o, kx, ky, kz, sx, sy, sz)


def intersect_triangle(r: RaySetup, p0, p1, p2, tmax, active, branch_fallback: bool = False):
    """Returns ``(hit, t, u, v)`` for triangles ``p0, p1, p2`` (Array3f) against ray ``r``.

    ``hit`` is False where ``active`` is False, where the ray misses, where the triangle
    is degenerate (zero determinant), and where t is not in (0, tmax).

    ``branch_fallback``: compute the double-precision edge functions in a branch that SIMD
    packets with no exactly-zero edge function skip (as pbrt and Embree do), instead of for
    every lane and then selecting them. The same answers bit for bit; the ``fast`` method's
    option ``FastOptions.branch_fallback`` (``pit`` and ``abuffer`` keep the select form).
    """
    a = p0 - r.o
    b = p1 - r.o
    c = p2 - r.o
    az_, bz_, cz_ = comp(a, r.kz), comp(b, r.kz), comp(c, r.kz)
    ax = dr.fma(-r.sx, az_, comp(a, r.kx))
    ay = dr.fma(-r.sy, az_, comp(a, r.ky))
    bx = dr.fma(-r.sx, bz_, comp(b, r.kx))
    by = dr.fma(-r.sy, bz_, comp(b, r.ky))
    cx = dr.fma(-r.sx, cz_, comp(c, r.kx))
    cy = dr.fma(-r.sy, cz_, comp(c, r.ky))
    uu = cx * by - cy * bx
    vv = ax * cy - ay * cx
    ww = bx * ay - by * ax
    # Double-precision fallback on exact zeros (the watertightness guarantee).
    zero = (uu == 0) | (vv == 0) | (ww == 0)
    if branch_fallback:
        uu, vv, ww = dr.if_stmt(args=(uu, vv, ww), cond=zero & active,
                                true_fn=lambda uu, vv, ww: _edges_f64(ax, ay, bx, by, cx, cy),
                                false_fn=lambda uu, vv, ww: (uu, vv, ww))
    else:
        f64 = _edges_f64(ax, ay, bx, by, cx, cy)
        uu, vv, ww = (dr.select(zero, e, e32) for e, e32 in zip(f64, (uu, vv, ww)))
    neg = (uu < 0) | (vv < 0) | (ww < 0)
    pos = (uu > 0) | (vv > 0) | (ww > 0)
    det = uu + vv + ww
    az = r.sz * az_
    bz = r.sz * bz_
    cz = r.sz * cz_
    tt = uu * az + vv * bz + ww * cz
    inv_det = dr.rcp(det)
    t = tt * inv_det
    hit = active & ~(neg & pos) & (det != 0) & (t > 0) & (t < tmax)
    return hit, t, vv * inv_det, ww * inv_det


def _edges_f64(ax, ay, bx, by, cx, cy):
    """The three edge functions ``(u, v, w)`` of the sheared corners in double precision,
    rounded to float32 (the watertight test's fallback where a float32 one is exactly 0)."""
    D = T.Float64
    return (T.Float(D(cx) * D(by) - D(cy) * D(bx)), T.Float(D(ax) * D(cy) - D(ay) * D(cx)),
            T.Float(D(bx) * D(ay) - D(by) * D(ax)))
