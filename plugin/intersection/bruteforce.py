"""Every ray against every triangle, in Dr.Jit: the simplest accelerator with the core's contract.

It exists for tests (a structure-free reference that runs through exactly the same backend
glue as ``apit`` and ``abuffer``) and costs O(rays x triangles), so keep scenes to a few
hundred triangles. The triangle test is Moller-Trumbore in float32, two-sided, edges
included; a hit needs ``0 < t < tmax``. Barycentrics are Mitsuba's,
``p = (1 - u - v) p0 + u p1 + v p2``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import drjit as dr
import mitsuba as mi


@dataclass
class BruteForceHits:
    t: mi.Float
    prim: mi.Int32
    u: mi.Float
    v: mi.Float


class BruteForceAccel:
    """``intersect`` / ``occluded`` / ``stats`` over a fixed triangle list."""

    def __init__(self, vertices, faces):
        v = np.asarray(vertices, np.float32).reshape(-1, 3)
        f = np.asarray(faces, np.int64).reshape(-1, 3)
        self.count = len(f)
        tri = v[f]                                   # (F, 3 corners, 3 coords)
        self._p0 = mi.Point3f(*[mi.Float(tri[:, 0, k]) for k in range(3)])
        self._e1 = mi.Vector3f(*[mi.Float(tri[:, 1, k] - tri[:, 0, k]) for k in range(3)])
        self._e2 = mi.Vector3f(*[mi.Float(tri[:, 2, k] - tri[:, 0, k]) for k in range(3)])
        dr.eval(self._p0, self._e1, self._e2)
        self.stats = {"method": "bruteforce", "triangles": self.count}

    def _test(self, i, o, d, tmax, active):
        """Moller-Trumbore against triangle ``i`` (the same index in every lane)."""
        p0 = dr.gather(mi.Point3f, self._p0, i, active)
        e1 = dr.gather(mi.Vector3f, self._e1, i, active)
        e2 = dr.gather(mi.Vector3f, self._e2, i, active)
        pvec = dr.cross(d, e2)
        det = dr.dot(e1, pvec)
        inv = dr.rcp(det)
        tvec = o - p0
        u = dr.dot(tvec, pvec) * inv
        qvec = dr.cross(tvec, e1)
        v = dr.dot(d, qvec) * inv
        t = dr.dot(e2, qvec) * inv
        hit = active & (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < tmax)
        return hit, t, u, v

    def intersect(self, origins, directions, tmax=float("inf")):
        o, d = mi.Point3f(origins), mi.Vector3f(directions)
        n = dr.width(o)
        best_t = dr.zeros(mi.Float, n) + mi.Float(tmax)   # the nearest hit so far bounds t
        prim = dr.full(mi.Int32, -1, n)
        bu, bv = dr.zeros(mi.Float, n), dr.zeros(mi.Float, n)
        i = dr.zeros(mi.UInt32, n)

        def cond(i, best_t, prim, bu, bv):
            return i < self.count

        def body(i, best_t, prim, bu, bv):
            hit, t, u, v = self._test(i, o, d, best_t, i < self.count)
            best_t = dr.select(hit, t, best_t)
            prim = dr.select(hit, mi.Int32(i), prim)
            bu, bv = dr.select(hit, u, bu), dr.select(hit, v, bv)
            return i + 1, best_t, prim, bu, bv

        i, best_t, prim, bu, bv = dr.while_loop((i, best_t, prim, bu, bv), cond, body,
                                                label="bruteforce closest hit")
        t = dr.select(prim >= 0, best_t, dr.inf)
        return BruteForceHits(t, prim, bu, bv)

    def occluded(self, origins, directions, tmax=float("inf")):
        o, d = mi.Point3f(origins), mi.Vector3f(directions)
        n = dr.width(o)
        tmax = mi.Float(tmax)
        i = dr.zeros(mi.UInt32, n)
        found = dr.zeros(mi.Bool, n)

        def cond(i, found):
            return (i < self.count) & ~found

        def body(i, found):
            hit, _, _, _ = self._test(i, o, d, tmax, i < self.count)
            return i + 1, found | hit

        i, found = dr.while_loop((i, found), cond, body, label="bruteforce any hit")
        return found
