"""Interleaved A/B of the ``fast`` method's options: each idea on and off, timed in rounds
that alternate the variants, so that the machine's drift (up to 2x within minutes on a
shared 2-core VM) falls on every variant alike.

``bench_fast.py`` times each variant in a block of its own (warm-up, then ``--repeats``
calls); on a machine that drifts, a block can land in a slow minute, and two variants that
run the same kernel can read 1.5x apart. Here, per scene: every variant is built once, every
(variant, ray set) query compiled and run twice, then ``--rounds`` rounds each call every
query ``--calls`` times in turn; a cell's figure is the median of its ``rounds x calls``
times, its ratio against Embree (``mitsuba``) taken in the same rounds.

Variants: ``mitsuba`` (Embree), ``fast`` (as shipped), ``fast -packets`` (one gather per
value instead of the packed records, :mod:`apit_drjit.packets`), ``fast -direct`` (every
ray walked, no direct path), ``fast -march`` (the direct path without its pixel march:
a ray whose stretch leaves its first pixel is walked from its start), ``fast direct x4`` and ``fast direct x1`` (the direct grid at
4 and 1 times N instead of 2), ``fast -sub`` (no sub-cell lists in crowded direct-grid
pixels), ``fast -cover`` (no coverage masks either, :func:`apit_drjit.cover.cover_mask`),
and ``fast -order`` (triangle records in the caller's order, not Morton order,
``FastOptions.spatial_order``). Scenes: the paper's meshes in their closed boxes
(:func:`bench_queries.meshes_in_boxes`), N = ``--resolution``, the ray sets of
:mod:`bench_queries`. Results: ``reports/bench_fast_ab.json`` (one record per scene, written
as measured; a rerun skips scenes already there, ``--fresh`` starts over) and
``reports/bench_fast_ab.md``. Never asserts a timing.

    .venv/bin/python experiments/bench_fast_ab.py [--meshes bunny armadillo happy_buddha]
"""
from __future__ import annotations

import argparse
import statistics
import time

import apit_drjit as ad  # first: chooses libLLVM
import mitsuba as mi
import numpy as np

from apit_drjit.accel import FastOptions
from apit_ref import raysets
from _study import REPORTS, Records, machine, machine_line
from bench_queries import RAY_SETS, meshes_in_boxes, mitsuba_query_call, mitsuba_scene, query_call

VARIANTS = {  # name -> FastOptions arguments (None: Mitsuba's Embree)
    "mitsuba": None,
    "fast": {},
    "fast -packets": dict(packets=False),
    "fast -direct": dict(direct=False),
    "fast -march": dict(march=False),
    "fast direct x4": dict(direct_factor=4),
    "fast direct x1": dict(direct_factor=1),
    "fast -sub": dict(sub_lists=False),
    "fast -cover": dict(cover=False),
    "fast -order": dict(spatial_order=False),
}
SETS = ("incoherent", "surface", "shadow", "primary")


def measure(mesh, V, F, info, args) -> dict:
    """One scene's record: per (variant, ray set) the median Mrays/s over the rounds, and
    each variant's build time (second build) and bytes."""
    T = ad.types()
    sets = {}
    for rs in SETS:
        fam, query = RAY_SETS[rs]
        o, d, tmax = raysets.FAMILIES[fam]((V, F, info), args.rays, 0, args.resolution)
        sets[rs] = (o, d, np.full(len(o), np.inf, np.float32) if tmax is None else tmax, query)
    ms = mitsuba_scene(V, F)
    calls, builds = {}, {}
    for name, opt in VARIANTS.items():
        if opt is None:
            for rs, (o, d, tm, q) in sets.items():
                calls[(name, rs)] = mitsuba_query_call(ms, q, o, d, tm)
            continue
        fast = FastOptions(**opt)
        ad.build(V, F, info["center"], args.resolution, "fast", fast=fast)  # compiles
        t0 = time.perf_counter()
        acc = ad.build(V, F, info["center"], args.resolution, "fast", fast=fast)
        builds[name] = dict(build_ms=(time.perf_counter() - t0) * 1e3, bytes=acc.stats["bytes"])
        for rs, (o, d, tm, q) in sets.items():
            calls[(name, rs)] = query_call(acc, q, T.Array3f(o.T), T.Array3f(d.T), T.Float(tm))
    for c in calls.values():  # compile, warm caches
        c()
        c()
    runs = {k: [] for k in calls}
    for r in range(args.rounds):
        for k, c in calls.items():
            for _ in range(args.calls):
                t0 = time.perf_counter()
                c()
                runs[k].append(time.perf_counter() - t0)
        print(f"  {mesh}: round {r + 1}/{args.rounds}", flush=True)
    cells = {f"{name}|{rs}": args.rays / statistics.median(runs[(name, rs)]) / 1e6
             for (name, rs) in runs}
    return dict(scene=mesh, rays=args.rays, resolution=args.resolution, rounds=args.rounds,
                calls=args.calls, mrays_per_s=cells, builds=builds,
                date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))


def markdown(rec: Records, meta: dict) -> str:
    L = ["# The `fast` method's options, interleaved A/B", "",
         f"{machine_line(meta)}. Produced by `experiments/bench_fast_ab.py`; raw records in "
         "`bench_fast_ab.json`. " + " ".join(__doc__.split("\n\n")[1].split()) + " "
         + " ".join(__doc__.split("\n\n")[2].split()), ""]
    for r in rec.items:
        c = r["mrays_per_s"]
        L += [f"## {r['scene']} box (N = {r['resolution']}, {r['rays']:,} rays per set, "
              f"{r['rounds']} rounds x {r['calls']} calls, measured {r['date']})", "",
              "| variant | build ms | MB | " + " | ".join(f"{s} Mrays/s (/ Embree)" for s in SETS)
              + " |", "|---|---:|---:|" + "---:|" * len(SETS)]
        for name in VARIANTS:
            b = r["builds"].get(name, {})
            cols = [f"{c[f'{name}|{s}']:.3g} ({c[f'{name}|{s}'] / c[f'mitsuba|{s}']:.3f})"
                    for s in SETS]
            L.append(f"| {name} | {b.get('build_ms', 0):.0f} | {b.get('bytes', 0) / 1e6:.1f} | "
                     + " | ".join(cols) + " |")
        L += ["", "Each option against `fast` (ratio of Mrays/s, same rounds): "
              + "; ".join(f"`{name}` " + ", ".join(
                  f"{s} {c[f'{name}|{s}'] / c[f'fast|{s}']:.2f}" for s in SETS)
                  for name in VARIANTS if name not in ("mitsuba", "fast")) + ".", ""]
    return "\n".join(L) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--meshes", nargs="+", default=["bunny", "armadillo", "happy_buddha"])
    ap.add_argument("--rays", type=int, default=100_000)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--calls", type=int, default=2)
    ap.add_argument("--fresh", action="store_true")
    args = ap.parse_args(argv)
    mi.set_variant(ad.mitsuba_variant())
    rec = Records(REPORTS / "bench_fast_ab.json", ("scene", "rays", "resolution"), fresh=args.fresh)
    for mesh, V, F, info in meshes_in_boxes(args.meshes):
        if rec.done(scene=mesh, rays=args.rays, resolution=args.resolution):
            continue
        rec.add(measure(mesh, V, F, info, args))
        (REPORTS / "bench_fast_ab.md").write_text(markdown(rec, machine(ad.mitsuba_variant())))
    (REPORTS / "bench_fast_ab.md").write_text(markdown(rec, machine(ad.mitsuba_variant())))


if __name__ == "__main__":
    main()
