"""Where the ``fast`` method's time goes on one ray set: loop iterations per ray, and how
many of a SIMD packet's lane-iterations do work.

The walk is one symbolic loop: a packet of W lanes (Dr.Jit's LLVM backend: the CPU's vector
width, 16 on AVX-512, 8 on AVX2) iterates until its slowest lane is done, so the loop runs
``max`` over the packet, not the mean. This script measures, for the bunny box at N = 128
and 100,000 rays per set (the ray sets of ``bench_queries.py``), with and without the
(direction octant, origin pixel) ray order: mean iterations per ray, mean over packets of
the packet's maximum, their ratio (the lane utilisation), and the wall time per
iteration-lane. Writes ``reports/profile_fast.json`` / ``.md``.

    .venv/bin/python experiments/profile_fast.py [--mesh bunny] [--width W]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import apit_drjit as ad  # first: chooses libLLVM
import drjit as dr
import mitsuba as mi
import numpy as np

from apit_ref import meshes, raysets
from _study import REPORTS, machine, machine_line
from bench_queries import RAY_SETS, query_call, timed


#: Per-phase counters (``apit_drjit.walk_fast.FastCounters``) -> column title: the fraction
#: of the packets' lane-iterations in which a lane did that phase's work.
PHASES = {"advances": "move / descend / enter", "tree_steps": "tree move",
          "fragments": "fragment read", "tests": "triangle test",
          "direct_steps": "direct path"}


def packet_iterations(cnt: dict, n: int, width: int) -> np.ndarray:
    """Loop iterations each packet of ``width`` consecutive lanes ran (the first ``n``
    rays): the direct path's loop and the walk's loop each run until the packet's slowest
    lane in it is done, so each contributes the packet's maximum."""
    direct = cnt["direct_steps"][:n].reshape(-1, width)
    walk = cnt["iterations"][:n].reshape(-1, width) - direct
    return direct.max(axis=1) + walk.max(axis=1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mesh", default="bunny")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--rays", type=int, default=100_000)
    ap.add_argument("--width", type=int, default=None,
                    help="SIMD packet width (default: the one Dr.Jit runs with, "
                         "apit_drjit.variant.packet_width())")
    args = ap.parse_args(argv)
    from apit_drjit.variant import packet_width
    args.width_source = "as given" if args.width else "detected: Dr.Jit's LLVM vector width"
    args.width = args.width or packet_width()
    mi.set_variant(ad.mitsuba_variant())
    V, F, info = meshes.mesh_in_box(args.mesh)
    acc = ad.build(V, F, info["center"], args.resolution, "fast")
    T = ad.types()
    rows = []
    for rs in ("incoherent", "surface", "shadow", "primary"):
        fam, query = RAY_SETS[rs]
        o, d, tmax = raysets.FAMILIES[fam]((V, F, info), args.rays, 0, args.resolution)
        tm = np.full(len(o), np.inf, np.float32) if tmax is None else tmax
        for order in ("as given", "sorted"):
            O, D, TM = T.Array3f(o.T), T.Array3f(d.T), T.Float(tm)
            if order == "sorted":
                p = acc.ray_order(O, D)
                O, D, TM = dr.gather(T.Array3f, O, p), dr.gather(T.Array3f, D, p), dr.gather(T.Float, TM, p)
            cnt = {k: np.asarray(v, np.float64) for k, v in
                   (acc.occluded_counted(O, D, TM)[1] if query == "occluded" else
                    acc.intersect(O, D, TM, counters=True).counters).items()}
            it = cnt["iterations"]
            n = len(it) // args.width * args.width
            packet_max = packet_iterations(cnt, n, args.width)
            _, _, runs = timed(query_call(acc, query, O, D, TM), 3)
            ms = statistics.median(runs)
            slots = float(packet_max.sum()) * args.width  # lane-iterations the packets ran
            rows.append(dict(ray_set=rs, order=order, mean_iterations=float(it.mean()),
                             packet_max_mean=float(packet_max.mean()),
                             utilisation=float(it[:n].sum() / slots),
                             phases={k: float(cnt[k][:n].sum() / slots) for k in PHASES},
                             ms=ms, ns_per_packet_iteration_lane=ms * 1e6 / (packet_max.mean() * len(it)),
                             mrays_per_s=len(it) / ms / 1e3))
            print(rows[-1], flush=True)
    meta = machine(ad.mitsuba_variant())
    (REPORTS / "profile_fast.json").write_text(json.dumps(dict(meta=meta, args=vars(args), rows=rows), indent=1))
    L = ["# Where the `fast` method's time goes", "",
         f"{machine_line(meta)}. `experiments/profile_fast.py`: {args.mesh} box, N = "
         f"{args.resolution}, {args.rays:,} rays per set, packets of {args.width} lanes ({args.width_source}). "
         + " ".join(__doc__.split("\n\n")[1].split()), "",
         "| rays | order | iterations / ray | packet max (mean) | lane utilisation | ms | ns per packet-iteration and lane | Mrays/s |",
         "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        L.append(f"| {r['ray_set']} | {r['order']} | {r['mean_iterations']:.1f} | "
                 f"{r['packet_max_mean']:.1f} | {r['utilisation']:.0%} | {r['ms']:.0f} | "
                 f"{r['ns_per_packet_iteration_lane']:.1f} | {r['mrays_per_s']:.3g} |")
    L += ["", "## Active lanes per phase", "",
          "Counted inside the kernel (`FastCounters`: per lane, the iterations in which it did "
          "each phase's work), divided by the lane-iterations its packets ran (packet width "
          f"{args.width}; the direct path's loop and the walk's each run to their slowest lane). "
          "A lane may do several phases in one iteration (a move and a tree step, a fragment "
          "read and a test), so a row need not sum to the utilisation.", "",
          "| rays | order | lane utilisation | " + " | ".join(PHASES.values()) + " |",
          "|---|---|---:|" + "---:|" * len(PHASES)]
    for r in rows:
        L.append(f"| {r['ray_set']} | {r['order']} | {r['utilisation']:.0%} | "
                 + " | ".join(f"{r['phases'][k]:.0%}" for k in PHASES) + " |")
    (REPORTS / "profile_fast.md").write_text("\n".join(L) + "\n")


if __name__ == "__main__":
    main()
