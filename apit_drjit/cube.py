"""Geometry of the cube of pixel frusta around the centre ``c``.

Conventions (stated once, used everywhere):

* Face ``f`` in 0..5 has major axis ``k = f // 2`` with sign ``sigma = +1`` for even
  ``f`` and ``-1`` for odd ``f`` (faces +X, -X, +Y, -Y, +Z, -Z). Its minor axes are
  ``s = (k + 1) % 3`` and ``t = (k + 2) % 3``.
* For ``q = p - c``: depth ``w = sigma * q[k]`` (view-space z, linear in p and in the
  ray parameter), face coordinates ``u = q[s] / w`` and ``v = q[t] / w`` in [-1, 1].
* Pixel ``(i, j)`` of face ``f`` covers ``u in [i*(2/N) - 1, (i+1)*(2/N) - 1]`` and
  likewise ``v`` with ``j``. Its global index is ``(f * N + j) * N + i``.
* The pixel frustum is the intersection of four half-spaces through ``c``, written in
  face-local coordinates ``(x, y, z) = (q[s], q[t], w)``:
  ``x - u0 z >= 0``, ``u1 z - x >= 0``, ``y - v0 z >= 0``, ``v1 z - y >= 0``
  (planes 0..3). These four alone bound exactly the frustum (no ``w >= 0`` plane is
  needed: for ``w < 0`` they would ask ``u <= u0 < u1 <= u``).
  Adjacent pixels share a plane with exactly negated coefficients, so the ray walk
  computes the same crossing parameter on both sides.

All functions take and return Dr.Jit arrays of the chosen backend and are traced into
the caller's kernel.
"""
from __future__ import annotations

import drjit as dr

from .variant import types

T = types()

#: Plane indices of a pixel frustum, in the order of ``pixel_planes``.
U_LO, U_HI, V_LO, V_HI = 0, 1, 2, 3


def comp(v, k):
    """Component ``k`` (UInt32 per lane, 0..2) of the 3-vector ``v``."""
    return dr.select(k == 0, v[0], dr.select(k == 1, v[1], v[2]))


def face_axes(f):
    """``(k, s, t, sigma)`` of face ``f`` (see module docstring)."""
    k = f >> 1
    s = dr.select(k == 2, 0, k + 1)
    t = dr.select(k == 0, 2, k - 1)
    sigma = dr.select((f & 1) == 0, T.Float(1.0), T.Float(-1.0))
    return k, s, t, sigma


def to_face(q, f):
    """Face-local coordinates ``(x, y, z) = (q[s], q[t], w)`` of vector ``q`` on face ``f``."""
    k, s, t, sigma = face_axes(f)
    return comp(q, s), comp(q, t), sigma * comp(q, k)


def dominant_face(q):
    """Face whose frustum contains direction ``q`` (largest |component|; ties to the
    lower axis; a zero component counts as positive)."""
    ax, ay, az = dr.abs(q[0]), dr.abs(q[1]), dr.abs(q[2])
    k = dr.select((ax >= ay) & (ax >= az), T.UInt32(0), dr.select(ay >= az, T.UInt32(1), T.UInt32(2)))
    neg = comp(q, k) < 0
    return 2 * k + dr.select(neg, T.UInt32(1), T.UInt32(0))


def pixel_index_1d(u, n: int):
    """Pixel column (or row) of face coordinate ``u``, clamped to [0, n-1]."""
    x = dr.floor((u + 1.0) * (0.5 * n))
    x = dr.clip(x, 0.0, float(n - 1))
    return T.UInt32(x)


def pixel_of_face(q, f, n: int):
    """``(i, j)`` of the pixel of face ``f`` that contains ``q`` (clamped to the face)."""
    x, y, z = to_face(q, f)
    inv = dr.rcp(z)
    return pixel_index_1d(x * inv, n), pixel_index_1d(y * inv, n)


def pixel_bounds(i, n: int):
    """``(lo, hi)`` face coordinates of pixel column ``i`` (same formula everywhere, so
    neighbours agree bit for bit on their shared bound)."""
    step = 2.0 / n
    lo = T.Float(i) * step - 1.0
    hi = T.Float(i + 1) * step - 1.0
    return lo, hi


def pixel_planes(x, y, z, u0, u1, v0, v1):
    """Values of the four frustum planes (U_LO, U_HI, V_LO, V_HI) at face-local ``(x, y, z)``."""
    return (dr.fma(-u0, z, x), dr.fma(u1, z, -x), dr.fma(-v0, z, y), dr.fma(v1, z, -y))
