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


def intersect_triangle(r: RaySetup, p0, p1, p2, tmax, active):
    """Returns ``(hit, t, u, v)`` for triangles ``p0, p1, p2`` (Array3f) against ray ``r``.

    ``hit`` is False where ``active`` is False, where the ray misses, where the triangle
    is degenerate (zero determinant), and where t is not in (0, tmax).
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
    D = T.Float64
    uu = dr.select(zero, T.Float(D(cx) * D(by) - D(cy) * D(bx)), uu)
    vv = dr.select(zero, T.Float(D(ax) * D(cy) - D(ay) * D(cx)), vv)
    ww = dr.select(zero, T.Float(D(bx) * D(ay) - D(by) * D(ax)), ww)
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
