"""NumPy brute-force ray-triangle queries: every ray against every triangle, in float64.

This is the reference for small meshes (up to a few thousand triangles): it has no structure
that could be wrong, only the triangle test. The test is Moller-Trumbore in float64 on the
float32 inputs, two-sided, with the edges included (``u >= 0, v >= 0, u + v <= 1``), so a ray
through a shared edge hits both triangles and the lower index wins the tie. Degenerate
(zero-area) triangles are never hit.

Conventions (the same as ``apit_drjit``): ray ``o + t d``, ``t`` in units of ``d``; a hit needs
``tmin <= t < tmax``; a miss has ``t = inf`` and ``prim = -1``; ``(u, v)`` are Mitsuba's
barycentrics, ``p = (1 - u - v) p0 + u p1 + v p2``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Ray x triangle pairs evaluated per chunk (bounds the temporary arrays to a few hundred MB).
CHUNK_PAIRS = 1 << 20


@dataclass
class Hits:
    """Closest hits of R rays: ``t`` float64 (inf on a miss), ``prim`` int32 (-1), ``u``, ``v``."""

    t: np.ndarray
    prim: np.ndarray
    u: np.ndarray
    v: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.prim >= 0


def _rays(origins, directions, tmax, n_rays_hint=None):
    o = np.asarray(origins, np.float32).astype(np.float64).reshape(-1, 3)
    d = np.asarray(directions, np.float32).astype(np.float64).reshape(-1, 3)
    if tmax is None:
        tmax = np.inf
    tm = np.broadcast_to(np.asarray(tmax, np.float64), (len(o),)).copy()
    return o, d, tm


def _triangles(vertices, faces):
    v = np.asarray(vertices, np.float32).astype(np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    p0 = v[f[:, 0]]
    return p0, v[f[:, 1]] - p0, v[f[:, 2]] - p0


def _chunk_test(o, d, p0, e1, e2):
    """Moller-Trumbore for rays (r,) x triangles (k,): returns t, u, v of shape (r, k), with
    t = nan where the ray misses the triangle (outside, parallel or degenerate)."""
    dx, dy, dz = (d[:, i:i + 1] for i in range(3))
    e1x, e1y, e1z = (e1[None, :, i] for i in range(3))
    e2x, e2y, e2z = (e2[None, :, i] for i in range(3))
    px = dy * e2z - dz * e2y
    py = dz * e2x - dx * e2z
    pz = dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        sx = o[:, 0:1] - p0[None, :, 0]
        sy = o[:, 1:2] - p0[None, :, 1]
        sz = o[:, 2:3] - p0[None, :, 2]
        u = (sx * px + sy * py + sz * pz) * inv
        qx = sy * e1z - sz * e1y
        qy = sz * e1x - sx * e1z
        qz = sx * e1y - sy * e1x
        v = (dx * qx + dy * qy + dz * qz) * inv
        t = (e2x * qx + e2y * qy + e2z * qz) * inv
        ok = (det != 0) & np.isfinite(inv) & (u >= 0) & (v >= 0) & (u + v <= 1)
    return np.where(ok, t, np.nan), u, v


def intersect(vertices, faces, origins, directions, tmax=None, tmin: float = 0.0) -> Hits:
    """Closest hit of each ray (float64 arithmetic). ``tmax``: scalar or (R,), default inf."""
    o, d, tm = _rays(origins, directions, tmax)
    p0, e1, e2 = _triangles(vertices, faces)
    n_r, n_f = len(o), len(p0)
    best_t = np.full(n_r, np.inf)
    best_p = np.full(n_r, -1, np.int64)
    best_u = np.zeros(n_r)
    best_v = np.zeros(n_r)
    if n_f == 0 or n_r == 0:
        return Hits(best_t, best_p.astype(np.int32), best_u, best_v)
    for r0, rs, f0, (t, u, v) in _chunks(o, d, p0, e1, e2):
        valid = (t >= tmin) & (t < tm[rs, None])  # nan compares False
        t = np.where(valid, t, np.inf)
        k = np.argmin(t, axis=1)  # first (lowest index) of equal minima
        rows = np.arange(len(k))
        tk = t[rows, k]
        better = tk < best_t[rs]
        idx = np.nonzero(better)[0]
        gi = idx + r0
        best_t[gi] = tk[idx]
        best_p[gi] = k[idx] + f0
        best_u[gi] = u[idx, k[idx]]
        best_v[gi] = v[idx, k[idx]]
    return Hits(best_t, best_p.astype(np.int32), best_u, best_v)


def _chunks(o, d, p0, e1, e2):
    """Yield ``(r0, ray slice, f0, _chunk_test(...))`` over ray x triangle blocks of at
    most ``CHUNK_PAIRS`` pairs (the memory bound of the float64 brute force)."""
    n_r, n_f = len(o), len(p0)
    tri_chunk = max(1, min(n_f, CHUNK_PAIRS // 64))
    ray_chunk = max(1, CHUNK_PAIRS // tri_chunk)
    for r0 in range(0, n_r, ray_chunk):
        rs = slice(r0, min(n_r, r0 + ray_chunk))
        for f0 in range(0, n_f, tri_chunk):
            fs = slice(f0, min(n_f, f0 + tri_chunk))
            yield r0, rs, f0, _chunk_test(o[rs], d[rs], p0[fs], e1[fs], e2[fs])


def occluded(vertices, faces, origins, directions, tmax=None, tmin: float = 0.0) -> np.ndarray:
    """Any hit with ``tmin <= t < tmax`` (bool (R,)), float64 arithmetic."""
    o, d, tm = _rays(origins, directions, tmax)
    p0, e1, e2 = _triangles(vertices, faces)
    n_r, n_f = len(o), len(p0)
    out = np.zeros(n_r, bool)
    if n_f == 0 or n_r == 0:
        return out
    for _, rs, _, (t, _, _) in _chunks(o, d, p0, e1, e2):
        out[rs] |= np.any((t >= tmin) & (t < tm[rs, None]), axis=1)
    return out


def intersect_one_each(vertices, faces, prims, origins, directions, eps: float = 0.0):
    """Ray ``i`` against triangle ``prims[i]`` only, in float64. Returns ``(t, u, v)``; ``t`` is
    nan where the ray misses it, with the barycentric bounds loosened by ``eps`` (so that a hit
    on a shared edge can be confirmed on the neighbour too). Used to judge ties between two
    references that picked different triangles at the same distance."""
    o = np.asarray(origins, np.float32).astype(np.float64).reshape(-1, 3)
    d = np.asarray(directions, np.float32).astype(np.float64).reshape(-1, 3)
    p0, e1, e2 = _triangles(vertices, np.asarray(faces)[np.asarray(prims, np.int64)])
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = o - p0
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, e1)
        v = np.einsum("ij,ij->i", d, q) * inv
        t = np.einsum("ij,ij->i", e2, q) * inv
        ok = (det != 0) & np.isfinite(inv) & (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps)
    return np.where(ok, t, np.nan), u, v
