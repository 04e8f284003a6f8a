"""What every stability case shares: the record format, the standard hit judgement against a
reference, small helpers, and meshes made here.

A case is a function ``case(method, fast) -> list[record]`` (``method`` in
``("pit", "abuffer")``; ``fast`` picks the reduced sizes the test suite runs). A record is a
dict ``{case, method, criterion, measured, passed, note}``. Every criterion is judged
against an independent reference: Embree (``embreex``) for hits on big meshes, the float64
brute force of :mod:`apit_ref.brute` on small ones, or an analytic answer (a ray from inside
a closed mesh must hit; a ray from the centre of a sphere hits at a distance between its
inscribed and circumscribed radius). Nothing is compared with the code's own output.

Standard hit criterion (``STD``, :mod:`apit_ref.hit_compare`): no leaks; hit/miss as the
reference for >= 99.99 % of the rays away from triangle edges (0.1 % at edges); ``t``
within ``1e-4 * D`` (D: scene diagonal) plus the float32 grazing term; another ``prim``
only as a tie; ``(prim, u, v)`` rebuilds the hit point; no ray at the walk's step cap.
"""
from __future__ import annotations

import apit_drjit  # noqa: F401  (first: chooses libLLVM)
import numpy as np

from .. import brute, hit_compare, meshes

METHODS = ("pit", "abuffer", "fast")
STD = ("suite criteria: 0 leaks, hit/miss >= 99.99% (edges 0.1%), t within 1e-4 D "
       "+ grazing term, prim or tie, (prim,u,v) consistent, 0 capped")
#: Spawn offset of secondary rays, as Mitsuba's ``spawn_ray``: along the normal by
#: ``RAY_EPSILON * (1 + max |p|)``, RAY_EPSILON = 1500 * 2^-24 (Mitsuba's math::RayEpsilon).
RAY_EPSILON = 1500 * 2.0 ** -24
SHADOW_EPSILON = 10 * RAY_EPSILON


def record(case, method, criterion, measured, passed, note=""):
    return {"case": case, "method": method, "criterion": criterion, "measured": measured,
            "passed": bool(passed), "note": note}


def judge(case, method, scene, acc, o, d, ref, tmax=None, marginal_fraction=1e-3, note=""):
    """One record: the core's closest hits of ``(o, d, tmax)`` against reference hits.

    As the suite leaves out rays whose reference hit is within ``1e-6 D`` of the origin
    (they start on a surface), rays whose *own* hit lies on a triangle whose plane stays
    within ``1e-6 D`` of the ray from its origin to the hit are left out too and counted."""
    v, f, info = scene
    h = acc.intersect(o, d) if tmax is None else acc.intersect(o, d, tmax)
    capped = int(np.asarray(h.capped).astype(bool).sum())
    got = hit_compare.as_hits(h)
    D = float(info["diagonal"])
    o = np.asarray(o, np.float32)
    d = np.asarray(d, np.float32)
    dlen = np.linalg.norm(d.astype(np.float64), axis=1)
    # Left out: the segment from the origin to our hit stays within 1e-6 D of the plane of
    # the triangle hit (the ray starts on it, or runs along it): not decidable in float32.
    near = got.prim >= 0
    if near.any():
        tri = np.asarray(v, np.float64)[np.asarray(f)[np.where(near, got.prim, 0)]]
        nrm = _unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
        o64 = o.astype(np.float64)
        with np.errstate(invalid="ignore"):
            end = o64 + np.where(near, got.t, 0)[:, None] * d
            d0 = np.abs(np.einsum("ij,ij->i", nrm, o64 - tri[:, 0]))
            d1 = np.abs(np.einsum("ij,ij->i", nrm, end - tri[:, 0]))
        near &= (d0 <= 1e-6 * D) & (d1 <= 1e-6 * D)
    keep = ~near
    sub = lambda x: None if x is None else (x[keep] if np.ndim(x) else x)  # noqa: E731
    ref = brute.Hits(ref.t[keep], ref.prim[keep], ref.u[keep], ref.v[keep])
    got = brute.Hits(got.t[keep], got.prim[keep], got.u[keep], got.v[keep])
    c = hit_compare.compare_hits(scene, o[keep], d[keep], got, ref, sub(tmax))
    fails = c.failures(marginal_fraction=marginal_fraction)
    if capped:
        fails.append(f"{capped} capped")
    measured = (f"{len(o)} rays: leaks {len(c.leaks)}, hit/miss {len(c.hit_mismatch)} "
                f"({len(c.marginal)} at edges), t_off {len(c.t_off)}, wrong_prim "
                f"{len(c.wrong_prim)}, ties {len(c.ties)}, start on a surface "
                f"{len(c.ambiguous) + int(near.sum())} (left out)")
    if fails:
        note = "; ".join(fails) + ("\n" + c.report(per_category=2) if not note else "; " + note)
    return record(case, method, STD, measured, not fails, note)


def _q(x, q=0.999):
    return float(np.quantile(x, q)) if len(x) else 0.0


def _max(x):
    return float(np.max(x)) if len(x) else 0.0


def _unit(x):
    x = np.asarray(x, np.float64)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _rng(*key):
    import zlib
    return np.random.default_rng([zlib.crc32("/".join(map(str, key)).encode())])


# --------------------------------------------------------------------------------------
# Meshes made here
# --------------------------------------------------------------------------------------

def sliver_sphere(n_triangles: int = 100_000, radius: float = 1.0):
    """A closed sphere of slivers: two rings of ``n_triangles / 4`` vertices at latitude
    +-30 degrees, joined to the poles by fans and to each other by a band; every triangle is
    about 1 long and ``2 pi cos 30 / (n / 4)`` wide (aspect ~4,000 at 100,000 triangles)."""
    m = n_triangles // 4
    phi = 2 * np.pi * np.arange(m) / m
    lat = np.pi / 6
    ring = np.stack([np.cos(phi) * np.cos(lat), np.sin(phi) * np.cos(lat), np.full(m, np.sin(lat))], 1)
    v = np.vstack([ring, ring * [1, 1, -1], [[0, 0, 1], [0, 0, -1]]]) * radius
    i = np.arange(m)
    j = (i + 1) % m
    north, south = 2 * m, 2 * m + 1
    f = np.vstack([np.stack([i, j, np.full(m, north)], 1),
                   np.stack([m + j, m + i, np.full(m, south)], 1),
                   np.stack([i, m + i, j], 1), np.stack([j, m + i, m + j], 1)])
    return v.astype(np.float32), f.astype(np.int32)


def ref_sub(h, idx):
    return brute.Hits(h.t[idx], h.prim[idx], h.u[idx], h.v[idx])


def _winding(v, f, p, chunk=64):
    """Generalised winding number of points ``p`` (float64; ~1 inside a closed mesh)."""
    tri = np.asarray(v, np.float64)[f]
    out = np.zeros(len(p))
    for s in range(0, len(p), chunk):
        a = tri[None, :, 0] - p[s:s + chunk, None]
        b = tri[None, :, 1] - p[s:s + chunk, None]
        c = tri[None, :, 2] - p[s:s + chunk, None]
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        det = np.einsum("ijk,ijk->ij", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ijk,ijk->ij", a, b) * lc
               + np.einsum("ijk,ijk->ij", b, c) * la + np.einsum("ijk,ijk->ij", c, a) * lb)
        out[s:s + chunk] = np.arctan2(det, den).sum(1) / (2 * np.pi)
    return out


def _convex_inside(v, f, p, chunk=256):
    """For a closed convex mesh: 1.0 where ``p`` is strictly inside every face plane, else
    0.0 (the winding number of a convex mesh, at a fraction of its cost)."""
    tri = np.asarray(v, np.float64)[f]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    cen = tri.mean((0, 1))
    nrm *= np.sign(np.einsum("ij,ij->i", nrm, tri[:, 0] - cen))[:, None]  # outward
    off = np.einsum("ij,ij->i", nrm, tri[:, 0])
    out = np.zeros(len(p))
    for s in range(0, len(p), chunk):
        out[s:s + chunk] = ((np.asarray(p[s:s + chunk], np.float64) @ nrm.T - off).max(1) < 0)
    return out


def _inside_origins(v, f, k, rng, depth=0.004, winding=None):
    """``k`` points strictly inside a closed mesh: centroids stepped inward, kept where the
    winding number is 1."""
    winding = winding or _winding
    tri = np.asarray(v, np.float64)[f]
    nrm = _unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
    sign = 1.0 if vol > 0 else -1.0  # outward normals
    idx = rng.choice(len(f), size=3 * k)
    p = tri[idx].mean(1) - sign * depth * nrm[idx]
    w = winding(v, f, p)
    p = p[np.abs(w - 1) < 1e-3][:k]
    return p.astype(np.float32)


def _base_box(fast):
    try:
        if fast:
            raise meshes.MeshNotFoundError("fast: the small icosphere")
        return meshes.bunny_box(), "bunny"
    except meshes.MeshNotFoundError:
        return meshes.mesh_in_box(meshes.icosphere(3, 1.0)), "icosphere(3)"


#: The centre of the cube in the cube-structure cases (dyadic: exact in float32).
CUBE_CENTER = np.float32([0.125, 0.1875, 0.8125])
