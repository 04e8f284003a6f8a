"""Ray-by-ray comparison of an intersector's hits against a reference (brute force or Embree).

:func:`compare_hits` sorts every ray into the ways it can disagree and keeps the indices, so a
test can assert on the counts and print the first few failing rays in full (origin, direction,
expected and obtained t / prim), ready to paste into a reproduction.

Tolerances, all as distances along the ray (``|t - t_ref| * |d|``, so unnormalized directions
are judged fairly), relative to the scene diagonal ``D`` (``info["diagonal"]``):

- ``t``: ``|t - t_ref| * |d| <= tol_rel * D + 16 eps32 * S / sin(theta)`` where both hit
  (default ``tol_rel = 1e-4``). The second term is the float32 conditioning of any ray-plane
  intersection: ``theta`` is the angle between the ray and the reference triangle's plane,
  ``S`` the largest coordinate magnitude involved (origin, hit point, triangle), and
  ``eps32 = 2^-23``. It only matters for grazing rays: Embree itself is off by up to about
  1 eps32 * S / sin(theta) there (measured), so a float32 structure cannot do better.
- ``prim``: where both hit and ``t`` agrees, a different triangle is accepted only as a tie:
  the ray must hit both triangles (float64 test, barycentrics loosened by ``1e-4``) at
  distances within the same tolerance of each other (shared edges, coincident faces).
- ``u, v``: the obtained hit point rebuilt from ``(prim, u, v)`` must lie within the same
  tolerance of ``o + t d``.
- hit / miss: a disagreement is *marginal* when the float64 test puts the disputed crossing
  (on the reference's triangle for a miss, on ours for an extra hit) within ``1e-4`` in
  barycentric terms of the triangle's boundary: such rays graze an edge, where float32 cannot
  tell. :meth:`Comparison.failures` allows ``1e-4 * n`` non-marginal mismatches and
  ``1e-3 * n`` marginal ones; leaks (below) are never allowed, marginal or not.
- hit / miss at ``tmax``: a disagreement whose one hit lies within the ray's ``t`` tolerance
  of ``tmax`` is *at_tmax*: which side of the segment's end it falls is float32 rounding
  (Embree's depends on the CPU's instruction set), so either answer is right, as for a tie.
  :func:`compare_occluded` classifies any-hit answers the same way.
- Rays whose reference hit is closer than ``1e-6 * D`` start on the surface: whether they hit
  at ``t ~ 0`` is not well posed in float32, so they are counted as ``ambiguous`` and left out.

A *leak* is a ray that the reference sees hitting while ours misses, from an origin strictly
inside a closed box (``info["closed"]``): in a closed scene every such ray must hit something.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import brute
from .brute import Hits


def as_hits(h) -> Hits:
    """Any object with ``t, prim, u, v`` (Dr.Jit arrays included) as float64 / int32 NumPy."""
    t = np.asarray(h.t, dtype=np.float64).reshape(-1)
    prim = np.asarray(h.prim).astype(np.int64).reshape(-1)
    u = np.asarray(h.u, dtype=np.float64).reshape(-1)
    v = np.asarray(h.v, dtype=np.float64).reshape(-1)
    return Hits(t, prim.astype(np.int32), u, v)


@dataclass
class Comparison:
    """Outcome of :func:`compare_hits`; every list holds ray indices."""

    n: int
    tol: float
    hit_mismatch: list = field(default_factory=list)   # hit/miss differs
    marginal: list = field(default_factory=list)        # ... at an edge, within float32 reach
    at_tmax: list = field(default_factory=list)         # ... the hit at t ~ tmax (either is right)
    missed: list = field(default_factory=list)          # ref hits, ours misses
    extra: list = field(default_factory=list)           # ours hits, ref misses
    leaks: list = field(default_factory=list)           # missed, from inside a closed box
    t_off: list = field(default_factory=list)           # both hit, t differs beyond tol
    wrong_prim: list = field(default_factory=list)      # t agrees, prim differs, not a tie
    ties: list = field(default_factory=list)            # prim differs, accepted as a tie
    bad_uv: list = field(default_factory=list)          # (prim, u, v) does not give o + t d
    bad_range: list = field(default_factory=list)       # t < 0 or t >= tmax, or nan
    ambiguous: list = field(default_factory=list)       # start on the surface: left out
    details: dict = field(default_factory=dict)

    @property
    def agreement(self) -> float:
        """Fraction of (non-ambiguous) rays with the same hit/miss as the reference."""
        m = self.n - len(self.ambiguous)
        return 1.0 if m == 0 else 1.0 - len(self.hit_mismatch) / m

    def allowed_mismatches(self, fraction: float = 1e-4) -> int:
        return int(np.floor(fraction * (self.n - len(self.ambiguous))))

    def summary(self) -> str:
        keys = ["hit_mismatch", "marginal", "at_tmax", "missed", "extra", "leaks", "t_off", "wrong_prim", "ties",
                "bad_uv", "bad_range", "ambiguous"]
        return (f"{self.n} rays, agreement {self.agreement:.6f}, tol {self.tol:.3g}: "
                + ", ".join(f"{k} {len(getattr(self, k))}" for k in keys))

    def describe(self, i: int) -> str:
        """One ray in full: enough to reproduce it (float32 values print round-trip exact)."""
        d = self.details
        o, dv = d["origins"][i], d["directions"][i]
        tm = d["tmax"][i]
        return (f"ray {i}: origin=({o[0]!r}, {o[1]!r}, {o[2]!r}) "
                f"direction=({dv[0]!r}, {dv[1]!r}, {dv[2]!r}) tmax={tm!r}: "
                f"expected t={d['ref'].t[i]!r} prim={d['ref'].prim[i]} "
                f"u={d['ref'].u[i]:.6g} v={d['ref'].v[i]:.6g}; "
                f"got t={d['got'].t[i]!r} prim={d['got'].prim[i]} "
                f"u={d['got'].u[i]:.6g} v={d['got'].v[i]:.6g}")

    def report(self, categories=("leaks", "missed", "extra", "t_off", "wrong_prim", "bad_uv",
                                 "bad_range"), per_category: int = 3) -> str:
        lines = [self.summary()]
        for k in categories:
            idx = getattr(self, k)
            for i in idx[:per_category]:
                lines.append(f"  [{k}] {self.describe(i)}")
        return "\n".join(lines)

    def failures(self, fraction: float = 1e-4, marginal_fraction: float = 1e-3) -> list[str]:
        """What is wrong by the suite's criteria (empty when the comparison passes):
        at most ``fraction`` of the rays may disagree on hit / miss away from triangle edges,
        and ``marginal_fraction`` at them (1.0 where a ray set touches edges by design)."""
        out = []
        hard = len(set(self.hit_mismatch) - set(self.marginal) - set(self.at_tmax))
        if hard > self.allowed_mismatches(fraction):
            out.append(f"hit/miss agreement {self.agreement:.6f}: {hard} rays disagree away from "
                       f"triangle edges, {self.allowed_mismatches(fraction)} allowed")
        if len(self.marginal) > self.allowed_mismatches(marginal_fraction):
            out.append(f"{len(self.marginal)} rays disagree at triangle edges, "
                       f"{self.allowed_mismatches(marginal_fraction)} allowed")
        for k in ("leaks", "t_off", "wrong_prim", "bad_uv", "bad_range"):
            if getattr(self, k):
                out.append(f"{len(getattr(self, k))} {k}")
        return out


def ray_tolerance(scene, origins, directions, ref: Hits, tol_rel: float = 1e-4) -> np.ndarray:
    """Per-ray distance tolerance: ``tol_rel * D``, plus ``16 eps32 S / sin(theta)`` where the
    reference hits (the float32 conditioning of the crossing at grazing angles; see the module
    docstring)."""
    vertices, faces, info = scene
    o = np.asarray(origins, np.float32).reshape(-1, 3).astype(np.float64)
    d = np.asarray(directions, np.float32).reshape(-1, 3).astype(np.float64)
    tol = np.full(len(o), tol_rel * float(info["diagonal"]))
    ref_hit = np.asarray(ref.prim) >= 0
    if not ref_hit.any():
        return tol
    rp = np.where(ref_hit, ref.prim, 0)
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)[rp]]   # (n, 3, 3)
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        sin_theta = np.abs(np.einsum("ij,ij->i", nrm, d)) / (
            np.linalg.norm(nrm, axis=1) * np.linalg.norm(d, axis=1))
        hit_pt = o + np.where(ref_hit, ref.t, 0)[:, None] * d
        scale = np.maximum(np.maximum(np.abs(o).max(1), np.abs(hit_pt).max(1)),
                           np.abs(tri).max((1, 2)))
        graze = 16 * 2.0 ** -23 * scale / np.maximum(sin_theta, 1e-30)
    return np.where(ref_hit & np.isfinite(graze), tol + graze, tol)


def compare_hits(scene, origins, directions, got, ref: Hits, tmax=None,
                 tol_rel: float = 1e-4) -> Comparison:
    """Compare hits ``got`` (anything with ``t, prim, u, v``) to the reference ``ref`` for the
    rays ``(origins, directions, tmax)`` in ``scene = (vertices, faces, info)``."""
    vertices, faces, info = scene
    got = as_hits(got)
    o = np.asarray(origins, np.float32).reshape(-1, 3)
    d = np.asarray(directions, np.float32).reshape(-1, 3)
    n = len(o)
    tm = np.full(n, np.inf) if tmax is None else np.broadcast_to(
        np.asarray(tmax, np.float64), (n,))
    if len(got.t) != n or len(ref.t) != n:
        raise ValueError(f"{n} rays but {len(got.t)} obtained / {len(ref.t)} reference hits")
    D = float(info["diagonal"])
    tol = tol_rel * D
    dlen = np.linalg.norm(d.astype(np.float64), axis=1)
    c = Comparison(n=n, tol=tol)
    c.details = {"origins": o, "directions": d, "tmax": tm.astype(np.float32), "ref": ref,
                 "got": got}

    ref_hit = ref.prim >= 0
    got_hit = (got.prim >= 0) & np.isfinite(got.t)
    ambiguous = ref_hit & (ref.t * dlen <= 1e-6 * D)
    c.ambiguous = np.nonzero(ambiguous)[0].tolist()
    keep = ~ambiguous

    bad_range = got_hit & ~((got.t >= 0) & (got.t < tm))
    bad_range |= np.isnan(got.t) | ((got.prim >= 0) != np.isfinite(got.t))
    c.bad_range = np.nonzero(bad_range & keep)[0].tolist()

    mism = (ref_hit != got_hit) & keep
    c.hit_mismatch = np.nonzero(mism)[0].tolist()
    c.missed = np.nonzero(mism & ref_hit)[0].tolist()
    c.extra = np.nonzero(mism & got_hit)[0].tolist()
    if info.get("closed"):
        lo, hi = np.asarray(info["box_lo"], float), np.asarray(info["box_hi"], float)
        inside = np.all((o > lo) & (o < hi), axis=1)
        c.leaks = np.nonzero(mism & ref_hit & inside)[0].tolist()

    # Marginal hit/miss disagreements: the disputed triangle is crossed right at its boundary.
    mi = np.array(c.hit_mismatch, dtype=np.int64)
    if len(mi):
        disputed = np.where(ref_hit[mi], ref.prim[mi], got.prim[mi])
        ok = (disputed >= 0) & (disputed < len(faces))
        t_m, u_m, v_m = brute.intersect_one_each(
            vertices, faces, np.where(ok, disputed, 0), o[mi], d[mi], np.inf)
        margin = np.minimum(np.minimum(u_m, v_m), 1 - u_m - v_m)
        with np.errstate(invalid="ignore"):
            c.marginal = mi[ok & (np.abs(margin) <= 1e-4)].tolist()

    tol_ray = ray_tolerance(scene, o, d, ref, tol_rel)

    # Hit/miss decided at the segment's end: the one hit lies within the ray's tolerance of
    # tmax, where float32 rounding (the CPU's instruction set, for Embree) picks the side.
    if len(mi):
        t_hit = np.where(ref_hit[mi], ref.t[mi], got.t[mi])
        with np.errstate(invalid="ignore"):
            near_end = np.abs(t_hit - tm[mi]) * dlen[mi] <= tol_ray[mi]
        c.at_tmax = mi[near_end].tolist()
        c.leaks = sorted(set(c.leaks) - set(c.at_tmax))     # the segment ended: no leak

    both = ref_hit & got_hit & keep
    with np.errstate(invalid="ignore"):
        t_err = np.abs(got.t - ref.t) * dlen
    t_off = both & ~(t_err <= tol_ray)
    c.t_off = np.nonzero(t_off)[0].tolist()

    diff = np.nonzero(both & ~t_off & (got.prim != ref.prim))[0]
    if len(diff):
        t_g, _, _ = brute.intersect_one_each(vertices, faces, got.prim[diff], o[diff], d[diff], 1e-4)
        t_r, _, _ = brute.intersect_one_each(vertices, faces, ref.prim[diff], o[diff], d[diff], 1e-4)
        with np.errstate(invalid="ignore"):
            tie = (np.isfinite(t_g) & np.isfinite(t_r)
                   & (np.abs(t_g - t_r) * dlen[diff] <= tol_ray[diff]))
        c.ties = diff[tie].tolist()
        c.wrong_prim = diff[~tie].tolist()

    # (prim, u, v) must rebuild the hit point.
    gi = np.nonzero(got_hit & keep & ~bad_range & (got.prim < len(faces)))[0]
    if len(gi):
        v64 = np.asarray(vertices, np.float64)
        f = np.asarray(faces, np.int64)[got.prim[gi]]
        u, w = got.u[gi, None], got.v[gi, None]
        p_uv = (1 - u - w) * v64[f[:, 0]] + u * v64[f[:, 1]] + w * v64[f[:, 2]]
        p_t = o[gi].astype(np.float64) + got.t[gi, None] * d[gi].astype(np.float64)
        err = np.linalg.norm(p_uv - p_t, axis=1)
        c.bad_uv = gi[~(err <= tol_ray[gi])].tolist()
    out_of_range = got_hit & keep & (got.prim >= len(faces))
    c.bad_range = sorted(set(c.bad_range) | set(np.nonzero(out_of_range)[0].tolist()))
    return c


@dataclass
class OccludedComparison:
    """Outcome of :func:`compare_occluded`; every list holds ray indices."""

    n: int
    differ: list = field(default_factory=list)      # the any-hit answer differs
    at_tmax: list = field(default_factory=list)     # ... decided by a crossing at t ~ tmax
    marginal: list = field(default_factory=list)    # ... by a crossing at a triangle's edge
    hard: list = field(default_factory=list)        # ... by neither: a wrong answer
    ambiguous: list = field(default_factory=list)   # start on a surface: left out

    def allowed(self, fraction: float) -> int:
        return int(np.floor(fraction * (self.n - len(self.ambiguous))))

    def failures(self, fraction: float = 1e-4, marginal_fraction: float = 1e-3) -> list[str]:
        """As :meth:`Comparison.failures`: at most ``fraction`` of the rays may differ away
        from edges and from ``tmax``, ``marginal_fraction`` at edges; a crossing at ``tmax``
        is either answer (as a tie is), so those are not limited."""
        out = []
        if len(self.hard) > self.allowed(fraction):
            out.append(f"occluded differs on {len(self.hard)} rays away from triangle edges "
                       f"and from tmax, {self.allowed(fraction)} allowed (first: "
                       f"{self.hard[:5]})")
        if len(self.marginal) > self.allowed(marginal_fraction):
            out.append(f"occluded differs on {len(self.marginal)} rays at triangle edges, "
                       f"{self.allowed(marginal_fraction)} allowed")
        return out

    def summary(self) -> str:
        return (f"{self.n} rays: occluded differs on {len(self.differ)} (at tmax "
                f"{len(self.at_tmax)}, at edges {len(self.marginal)}, hard {len(self.hard)}), "
                f"ambiguous {len(self.ambiguous)}")


def compare_occluded(scene, origins, directions, got, ref, tmax=None, tol_rel: float = 1e-4,
                     edge_eps: float = 1e-4) -> OccludedComparison:
    """Compare any-hit answers ``got`` with the reference's ``ref`` (bool (R,)) and classify
    each ray they answer differently from the geometry alone (float64, every triangle the
    ray crosses or nearly crosses, barycentrics loosened by ``edge_eps``):

    - ``at_tmax``: a crossing within the ray's tolerance (:func:`ray_tolerance`) of ``tmax``:
      whether it counts (``t < tmax``) is float32 rounding, which depends on the CPU's
      instruction set for Embree (SSE / AVX2 / AVX-512 kernels round differently);
    - ``marginal``: a crossing before ``tmax`` within ``edge_eps`` (barycentric) of its
      triangle's boundary: a ray grazing an edge;
    - ``hard``: anything else.

    Rays whose float64 closest hit is nearer than ``1e-6 D`` start on a surface and are left
    out (``ambiguous``), as in :func:`compare_hits`."""
    vertices, faces, info = scene
    o = np.asarray(origins, np.float32).reshape(-1, 3)
    d = np.asarray(directions, np.float32).reshape(-1, 3)
    n = len(o)
    tm = np.full(n, np.inf) if tmax is None else np.broadcast_to(
        np.asarray(tmax, np.float64), (n,)).copy()
    got = np.asarray(got, bool).reshape(-1)
    ref = np.asarray(ref, bool).reshape(-1)
    D = float(info["diagonal"])
    c = OccludedComparison(n=n)
    diff = np.nonzero(got != ref)[0]
    if not len(diff):
        return c
    closest = brute.intersect(vertices, faces, o[diff], d[diff])
    dlen = np.linalg.norm(d[diff].astype(np.float64), axis=1)
    amb = np.isfinite(closest.t) & (closest.t * dlen <= 1e-6 * D)
    c.ambiguous = diff[amb].tolist()
    keep = diff[~amb]
    c.differ = keep.tolist()
    if not len(keep):
        return c
    tol = ray_tolerance(scene, o[keep], d[keep], brute.Hits(
        closest.t[~amb], closest.prim[~amb], closest.u[~amb], closest.v[~amb]), tol_rel)
    tol = tol / np.linalg.norm(d[keep].astype(np.float64), axis=1)   # in units of t
    nf = len(faces)
    for j, i in enumerate(keep):
        prims = np.arange(nf)
        t, u, v = brute.intersect_one_each(vertices, faces, prims, np.repeat(o[i:i + 1], nf, 0),
                                           np.repeat(d[i:i + 1], nf, 0), edge_eps)
        crossed = np.isfinite(t) & (t >= 0)
        margin = np.minimum(np.minimum(u, v), 1 - u - v)
        if (crossed & (np.abs(t - tm[i]) <= tol[j])).any():
            c.at_tmax.append(int(i))
        elif (crossed & (t < tm[i] + tol[j]) & (np.abs(margin) <= edge_eps)).any():
            c.marginal.append(int(i))
        else:
            c.hard.append(int(i))
    return c


#: How far (in units of the coordinates' magnitude) float32 rounding of a ray and a triangle
#: can move a crossing point: the 16 eps32 of :func:`ray_tolerance`'s grazing term.
FLOAT32_REACH = 16 * 2.0 ** -23


def boundary_distance(vertices, faces, prims, origins, directions):
    """Per ray ``i``, the float64 crossing of its line with the plane of triangle
    ``prims[i]``: ``(distance from it to the triangle's boundary (world units), smallest
    altitude h of the triangle, L, scale S)``, S the largest coordinate magnitude of origin,
    crossing and triangle, and the longest edge L. A crossing within ``FLOAT32_REACH * S``
    of the boundary, or on a triangle thinner than that, is decided by the rounding of the
    inputs (any float32 intersector, on any CPU), not by the structure; a float32 (u, v) on a
    triangle of smallest altitude h is only known to about ``FLOAT32_REACH * S * L / h`` in
    position."""
    prims = np.asarray(prims, np.int64)
    o = np.asarray(origins, np.float32).astype(np.float64).reshape(-1, 3)
    d = np.asarray(directions, np.float32).astype(np.float64).reshape(-1, 3)
    t, u, v = brute.intersect_one_each(vertices, faces, prims, o, d, np.inf)
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)[prims]]   # (n, 3, 3)
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    edges = np.stack([np.linalg.norm(tri[:, 2] - tri[:, 1], axis=1),     # opposite p0
                      np.linalg.norm(tri[:, 2] - tri[:, 0], axis=1),     # opposite p1
                      np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1)], 1)  # opposite p2
    with np.errstate(divide="ignore", invalid="ignore"):
        heights = area2[:, None] / edges
        w = np.stack([1 - u - v, u, v], 1)
        # inside: to the nearest edge; outside: to the farthest violated edge's line (a
        # lower bound of the distance to the triangle)
        dist = np.where((w >= 0).all(1), np.min(w * heights, axis=1),
                        np.max(np.where(w < 0, -w * heights, 0.0), axis=1))
        p = o + t[:, None] * d
        scale = np.maximum(np.maximum(np.abs(o).max(1), np.nan_to_num(np.abs(p).max(1))),
                           np.abs(tri).max((1, 2)))
    return (np.nan_to_num(dist, nan=0.0), np.nan_to_num(heights.min(1), nan=0.0),
            edges.max(1), scale)
