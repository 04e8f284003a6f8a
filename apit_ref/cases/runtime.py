"""Stability cases, runtime: resolution extremes, tiny scenes (empty, one triangle, camera
inside a mesh), and the memory budget's refusal before allocating.

Record format and criteria: :mod:`apit_ref.cases.common`.
"""
from __future__ import annotations

import resource
import time

import apit_drjit as ad  # first: chooses libLLVM
import numpy as np

from .. import brute, hit_compare, meshes, raysets
from ..embree import EmbreeReference
from .common import _base_box, _rng, _unit, judge, record


# --------------------------------------------------------------------------------------
# Sizes and resources
# --------------------------------------------------------------------------------------

def resolution_extremes(method, fast):
    (v, f, info), base = _base_box(fast)
    out = []
    for n_pix in (1, 512 if fast else 2048):
        o, d, _ = raysets.random_inside((v, f, info), 1000 if fast else 5000, 21, n_pix)
        t0 = time.perf_counter()
        acc = ad.build(v, f, info["center"], n_pix, method)
        bs = time.perf_counter() - t0
        r = judge(f"sizes/resolution_{n_pix}", method, (v, f, info), acc, o, d,
                  EmbreeReference(v, f).intersect(o, d))
        r["measured"] += (f"; {base} box, {acc.stats['fragments']:,} fragments, "
                          f"{acc.stats['bytes'] / 2**20:.0f} MiB, build {bs:.1f} s")
        out.append(r)
        del acc
    return out


def tiny_scenes(method, fast):
    out = []
    rng = _rng("tiny")
    o = rng.uniform(-2, 2, (1000, 3)).astype(np.float32)
    d = _unit(rng.normal(size=(1000, 3))).astype(np.float32)
    try:
        acc = ad.build(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), (0, 0, 0), 8, method)
        h = hit_compare.as_hits(acc.intersect(o, d))
        occ = np.asarray(acc.occluded(o, d)).astype(bool)
        ok, m = bool((h.prim < 0).all() and np.isinf(h.t).all() and not occ.any()), \
            f"{int((h.prim >= 0).sum())} hits, {int(occ.sum())} occluded of 1000"
    except Exception as e:  # an error is a failure here: an empty scene is valid input
        ok, m = False, f"{type(e).__name__}: {e}"
    out.append(record("sizes/empty_scene", method, "an empty scene builds; every ray misses",
                      m, ok))
    v, f = meshes.single_triangle()
    acc = ad.build(v, f, (0.2, 0.2, 1.0), 8, method)
    info = meshes.open_scene_info(v, f, (0.2, 0.2, 1.0))
    o2 = np.vstack([np.tile(np.float32([0.2, 0.2, 1.0]), (500, 1)), o[:500]])
    out.append(judge("sizes/one_triangle", method, (v, f, info), acc, o2, d,
                     brute.intersect(v, f, o2, d)))
    # camera inside a closed mesh: the centre inside an icosphere; every ray from it hits
    sv, sf = meshes.icosphere(3, 1.0)
    c = np.float32([0.1, -0.2, 0.05])
    acc = ad.build(sv, sf, c, 16, method)
    oc = np.tile(c, (2000, 1))
    dc = _unit(rng.normal(size=(2000, 3))).astype(np.float32)
    t = np.asarray(acc.intersect(oc, dc).t)
    ref = brute.intersect(sv, sf, oc, dc)
    out.append(record("sizes/camera_inside_mesh", method,
                      "centre inside a closed sphere: every ray from it hits, t = brute force "
                      "within 1e-6 relative",
                      f"2000 rays: {int((~np.isfinite(t)).sum())} leaks, max rel t error "
                      f"{np.max(np.abs(t - ref.t) / ref.t):.2e}",
                      np.isfinite(t).all() and np.allclose(t, ref.t, rtol=1e-6)))
    return out


def budget_refusal(method, fast):
    """Two stages: the per-pixel arrays (checked before any upload) and the candidate
    (triangle, pixel) pairs, the fragment estimate (checked before the big stage)."""
    out = []
    for stage, (v, f), n_pix, budget, what in (
            ("pixel_arrays", meshes.icosphere(3, 1.0), 4096, 256 << 20, "per-pixel arrays"),
            ("fragment_estimate", meshes.box_walls((-1, -1, -1), (1, 1, 1)), 1024, 128 << 20,
             "candidate (triangle, pixel) pairs")):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t0 = time.perf_counter()
        try:
            ad.build(v, f, (0.1, 0.2, 0.3), n_pix, method, max_bytes=budget)
            msg, ok = "no error", False
        except ad.BudgetError as e:
            msg = str(e)
            ok = (f"max_bytes={budget / 2**30:.2f} GiB" in msg and f"resolution={n_pix}" in msg
                  and what in msg)
        dt = time.perf_counter() - t0
        grew = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
        out.append(record(
            f"sizes/budget_refusal_{stage}", method,
            "an estimate over max_bytes: BudgetError naming the estimate, the budget and the "
            "stage, raised before that stage allocates (peak RSS grows < 64 MiB)",
            f"{msg[:220]} (after {dt * 1e3:.0f} ms; peak RSS grew {grew:.0f} MiB)",
            ok and grew < 64))
    return out
