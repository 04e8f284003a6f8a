"""What the core's two test files share: running the core on a ray set and judging it.

The criteria (tolerances in :mod:`apit_ref.hit_compare`):

- hit / miss as the reference for >= 99.99 % of rays (marginal edge-grazing cases apart);
- no leaks in a closed box;
- ``t`` within ``1e-4 * diagonal`` (plus float32 grazing-angle conditioning);
- the same ``prim`` unless the ray hits both triangles at the same distance (a tie);
- ``(prim, u, v)`` rebuilds ``o + t d``; ``0 < t < tmax``; no ray hit the walk's step cap;
- ``occluded(o, d, tmax) == (t < tmax)`` with ``t`` from ``intersect(o, d)``, and
  ``intersect(o, d, tmax)`` is ``intersect(o, d)`` cut at ``tmax``.
"""
from __future__ import annotations

import os
import zlib

import numpy as np

from apit_ref import hit_compare
from apit_ref.brute import Hits

#: Rays per family (``APIT_TEST_RAYS`` overrides).
N_RAYS = int(os.environ.get("APIT_TEST_RAYS", 2000))
SEED = 20160101


#: Rays per family in the occluded / tmax consistency checks (the first ones of each family).
N_RAYS_OCCLUDED = int(os.environ.get("APIT_TEST_RAYS_OCCLUDED", 500))


class LastBuild:
    """Keeps only the most recent build alive (big scenes at N = 256 take real memory), and
    beside it ``hits``: the core's unbounded closest hits per family, so that the occluded
    check need not trace them again."""

    def __init__(self):
        self.key = None
        self.value = None
        self.hits: dict = {}

    def get(self, key, make):
        if key != self.key:
            self.key, self.value, self.hits = None, None, {}
            self.value = make()
            self.key = key
        return self.value


def run_intersect(accel, o, d, tmax=None):
    """The core's closest hits as NumPy (:class:`apit_ref.brute.Hits`), and the capped flags."""
    h = accel.intersect(o, d) if tmax is None else accel.intersect(o, d, tmax)
    capped = getattr(h, "capped", None)
    capped = np.zeros(len(o), bool) if capped is None else np.asarray(capped).astype(bool)
    return hit_compare.as_hits(h), capped


def check_intersect(label, accel, scene, o, d, tmax, ref, marginal_fraction=1e-3):
    """Assert the core's ``intersect`` against reference hits ``ref``; the message names the
    case and prints failing rays in full. ``marginal_fraction``: see
    :meth:`apit_ref.hit_compare.Comparison.failures`. Returns the core's hits."""
    got, capped = run_intersect(accel, o, d, tmax)
    c = hit_compare.compare_hits(scene, o, d, got, ref, tmax)
    problems = c.failures(marginal_fraction=marginal_fraction)
    if capped.any():
        problems.append(f"{int(capped.sum())} rays hit the walk's step cap "
                        f"(first: {np.nonzero(capped)[0][:5].tolist()})")
    assert not problems, f"{label}: {'; '.join(problems)}\n{c.report()}"
    return got


def shadow_tmax(scene, o, d, ref, rng):
    """A tmax per ray, well away from the reference hit: ``t * [0.5, 0.99]`` or
    ``t * [1.01, 1.5]``, and at least 4 tolerances (:func:`apit_ref.hit_compare.ray_tolerance`)
    from it, so that no ray's verdict hangs on float32 rounding; on misses, inf or a random
    finite value."""
    n = len(ref.t)
    dlen = np.linalg.norm(d.astype(np.float64), axis=1)
    gap = 4 * hit_compare.ray_tolerance(scene, o, d, ref) / dlen
    f = np.where(rng.uniform(size=n) < 0.5, rng.uniform(0.5, 0.99, n), rng.uniform(1.01, 1.5, n))
    with np.errstate(invalid="ignore"):
        delta = np.maximum(np.abs(f - 1) * ref.t, gap)
        below = (f < 1) & (ref.t - delta > gap)
        tm = np.where(below, ref.t - delta, ref.t + delta)
    miss_tmax = np.where(rng.uniform(size=n) < 0.5, np.inf, rng.uniform(0.1, 10.0, n))
    return np.where(np.isfinite(ref.t), tm, miss_tmax).astype(np.float32)


def cut_hits(ref, tmax):
    """The closest hit with ``t < tmax``, from the unbounded closest hit: it is the same hit
    where ``t < tmax``, and a miss elsewhere (nothing nearer was there)."""
    keep = ref.t < tmax
    return Hits(np.where(keep, ref.t, np.inf), np.where(keep, ref.prim, -1).astype(np.int32),
                np.where(keep, ref.u, 0.0), np.where(keep, ref.v, 0.0))


def check_occluded(label, accel, scene, rays, touching=None, core_hits=None):
    """``rays``: list of (family, o, d, tmax, ref_hits), ``ref_hits`` the reference's closest
    hits for that tmax (None: unbounded); the first :data:`N_RAYS_OCCLUDED` rays of each are
    used. ``core_hits``: family -> the core's hits for the same rays and tmax, when already
    traced. Each family that has no tmax of its own gets one from the reference hit
    (:func:`shadow_tmax`); then

    - ``occluded(o, d, tmax) == (t < tmax)`` with ``t`` from the core's ``intersect(o, d)``;
    - ``intersect(o, d, tmax)`` is exactly ``intersect(o, d)`` cut at ``tmax``;
    - that cut closest hit passes :func:`check_intersect`'s criteria against the reference
      cut at ``tmax`` (so ``occluded`` agrees with the reference too); ``touching`` maps the
      families that touch triangle edges by design to the fraction of their rays allowed to
      disagree at an edge (others: 1e-3).
    """
    problems = []
    core_hits = core_hits or {}
    for family, o, d, tmax, ref in rays:
        k = min(len(o), N_RAYS_OCCLUDED)
        o, d = o[:k], d[:k]
        ref = Hits(ref.t[:k], ref.prim[:k], ref.u[:k], ref.v[:k])
        rng = np.random.default_rng([7, zlib.crc32(family.encode())])
        if tmax is not None:
            tmax = tmax[:k]
        tm = tmax if tmax is not None else shadow_tmax(scene, o, d, ref, rng)
        if family in core_hits and tmax is None:
            h = core_hits[family]
            full = Hits(h.t[:k], h.prim[:k], h.u[:k], h.v[:k])
        else:
            full, _ = run_intersect(accel, o, d, None)
        occ = np.asarray(accel.occluded(o, d, tm)).astype(bool).reshape(-1)
        cut, _ = run_intersect(accel, o, d, tm)
        dlen = np.linalg.norm(d.astype(np.float64), axis=1)
        ambiguous = np.isfinite(full.t) & (full.t * dlen <= 1e-6 * scene[2]["diagonal"])
        want = full.t < tm
        bad = np.nonzero((occ != want) & ~ambiguous)[0]
        if len(bad):
            i = bad[0]
            problems.append(
                f"[{family}] occluded != (t < tmax) on {len(bad)} rays; e.g. ray {i}: "
                f"origin={tuple(o[i])!r} direction={tuple(d[i])!r} tmax={tm[i]!r}: "
                f"occluded={occ[i]} but intersect t={full.t[i]!r} prim={full.prim[i]}")
        want_t = np.where(want, full.t, np.inf)
        same = (cut.t == want_t) | (np.isinf(cut.t) & np.isinf(want_t))
        bad = np.nonzero(~same & ~ambiguous)[0]
        if len(bad):
            i = bad[0]
            problems.append(
                f"[{family}] intersect(o, d, tmax) is not intersect(o, d) cut at tmax on "
                f"{len(bad)} rays; e.g. ray {i}: origin={tuple(o[i])!r} "
                f"direction={tuple(d[i])!r} tmax={tm[i]!r}: cut t={cut.t[i]!r} "
                f"prim={cut.prim[i]}, full t={full.t[i]!r} prim={full.prim[i]}")
        c = hit_compare.compare_hits(scene, o, d, cut, cut_hits(ref, tm), tm)
        fails = c.failures(marginal_fraction=(touching or {}).get(family, 1e-3))
        if fails:
            problems.append(f"[{family}] with tmax: {'; '.join(fails)}\n{c.report()}")
    assert not problems, f"{label}:\n" + "\n".join(problems)
