"""Exact, conservative intersection of a triangle with a (padded) frustum.

A frustum is given in face-local coordinates ``(x, y, z)`` (see :mod:`.cube`) by its
bounds ``u0 <= x/z <= u1`` and ``v0 <= y/z <= v1``. The intersection polygon of a
triangle with it is convex, and its vertices are of three kinds, all enumerated here
without branching (19 candidates per lane):

1. triangle vertices inside the frustum (3),
2. crossings of a triangle edge with a frustum plane that lie inside the other planes (12),
3. crossings of a frustum edge (the ray from ``c`` through a corner ``(uc, vc, 1)``) with
   the triangle (4), found with Plücker-style triple products,
4. (face stage only) the apex ``c`` when the triangle passes through it.

Depth ``z`` and the face coordinates are extremal at polygon vertices, so min/max over
the valid candidates give the exact depth interval and face-coordinate box of the
clipped polygon: the Sutherland-Hodgman result, without its variable-size lists.
Inside tests are inclusive with a small relative tolerance: a spurious candidate only
widens an interval (costs time), a missed one could drop a fragment (a leak).
"""
from __future__ import annotations

import drjit as dr

from .cube import pixel_planes
from .variant import types

T = types()
_TOL = 1e-6  # relative slack of the inside tests (inclusive side)
INF = float("inf")


def clip_triangle(V, u0, u1, v0, v1, want_uv: bool):
    """Clip triangle ``V = [(x, y, z)] * 3`` (face-local) against the frustum bounds.

    Returns a dict with ``valid`` (non-empty intersection), ``zmin``, ``zmax`` and, when
    ``want_uv``, ``umin, umax, vmin, vmax`` over the clipped polygon (undefined where
    not valid).
    """
    P = [pixel_planes(*V[i], u0, u1, v0, v1) for i in range(3)]  # P[i][m]
    acc = dict(valid=T.Bool(False), zmin=T.Float(INF), zmax=T.Float(-INF))
    if want_uv:
        acc.update(umin=T.Float(INF), umax=T.Float(-INF), vmin=T.Float(INF), vmax=T.Float(-INF))

    def add(ok, x, y, z, uv=None):
        acc["valid"] = acc["valid"] | ok
        acc["zmin"] = dr.select(ok, dr.minimum(acc["zmin"], z), acc["zmin"])
        acc["zmax"] = dr.select(ok, dr.maximum(acc["zmax"], z), acc["zmax"])
        if want_uv:
            if uv is None:
                inv = dr.rcp(z)
                uv = (x * inv, y * inv)
            for key, val in (("u", uv[0]), ("v", uv[1])):
                acc[key + "min"] = dr.select(ok, dr.minimum(acc[key + "min"], val), acc[key + "min"])
                acc[key + "max"] = dr.select(ok, dr.maximum(acc[key + "max"], val), acc[key + "max"])

    scale = [dr.abs(V[i][0]) + dr.abs(V[i][1]) + dr.abs(V[i][2]) for i in range(3)]

    # 1. Triangle vertices inside the frustum.
    for i in range(3):
        tol = -_TOL * scale[i]
        ok = (P[i][0] >= tol) & (P[i][1] >= tol) & (P[i][2] >= tol) & (P[i][3] >= tol)
        add(ok, *V[i])

    # 2. Edge x plane crossings.
    for i, j in ((0, 1), (1, 2), (2, 0)):
        tol = -_TOL * dr.maximum(scale[i], scale[j])
        for m in range(4):
            pi, pj = P[i][m], P[j][m]
            cross = (pi < 0) != (pj < 0)
            s = pi / dr.select(cross, pi - pj, 1.0)
            ok = cross
            for m2 in range(4):
                if m2 != m:
                    ok &= dr.fma(s, P[j][m2] - P[i][m2], P[i][m2]) >= tol
            X = [dr.fma(s, V[j][a] - V[i][a], V[i][a]) for a in range(3)]
            add(ok, *X)

    # 3. Frustum edges (corner rays from c) x triangle.
    e1 = [V[1][a] - V[0][a] for a in range(3)]
    e2 = [V[2][a] - V[0][a] for a in range(3)]
    ng = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]]
    ng_v0 = ng[0] * V[0][0] + ng[1] * V[0][1] + ng[2] * V[0][2]

    def cross3(a, b):
        return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]

    pl = [cross3(V[0], V[1]), cross3(V[1], V[2]), cross3(V[2], V[0])]
    smax = dr.maximum(dr.maximum(scale[0], scale[1]), scale[2])
    for uc, vc in ((u0, v0), (u1, v0), (u0, v1), (u1, v1)):
        dn = 1.0 + dr.abs(uc) + dr.abs(vc)
        tol = _TOL * dn * smax * smax
        e = [uc * p[0] + vc * p[1] + p[2] for p in pl]
        inside = ((e[0] >= -tol) & (e[1] >= -tol) & (e[2] >= -tol)) | \
                 ((e[0] <= tol) & (e[1] <= tol) & (e[2] <= tol))
        ng_d = ng[0] * uc + ng[1] * vc + ng[2]
        lam = ng_v0 / dr.select(ng_d != 0, ng_d, 1.0)
        ok = inside & (ng_d != 0) & (lam > 0) & dr.isfinite(lam)
        add(ok, lam * uc, lam * vc, lam, uv=(uc, vc))

    if want_uv:
        # 4. The apex c itself, when the triangle passes through it (its plane contains c
        # and c lies inside it): then the clipped polygon reaches depth 0, which marks the
        # triangle for the near list. No corner ray finds this point (lam = 0).
        ng_len = dr.sqrt(ng[0] * ng[0] + ng[1] * ng[1] + ng[2] * ng[2])
        on_plane = dr.abs(ng_v0) <= _TOL * ng_len * smax
        e = [ng[0] * p[0] + ng[1] * p[1] + ng[2] * p[2] for p in pl]
        tol = _TOL * ng_len * smax * smax
        inside = ((e[0] >= -tol) & (e[1] >= -tol) & (e[2] >= -tol)) | \
                 ((e[0] <= tol) & (e[1] <= tol) & (e[2] <= tol))
        add(on_plane & inside, T.Float(0.0), T.Float(0.0), T.Float(0.0), uv=(T.Float(0.0), T.Float(0.0)))
    return acc
