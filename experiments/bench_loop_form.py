"""Benchmark: the walk's loop form, ``nested`` (an inner loop finds each lane's next
candidate triangle, then the outer loop tests it) against ``flat`` (one find step and the
candidate tests in every iteration), for both structures.

Why it matters (``apit_drjit/walk.py``, ``LOOP``): in the nested form the lanes of a SIMD
packet that found their candidate wait for the packet's other lanes; the A-PIT's depth
filter makes candidates rare and irregular, so its lanes wait most.

For each mesh (in its closed box of walls, as in the tests), A-Buffer resolution N and
method: one build, then for each loop form (``apit_drjit.walk.LOOP``, read when a query is
traced, so both forms run in one process on the same structure and rays) the time of
100,000 rays of each set: ``incoherent`` (random inside the box, closest hit), ``surface``
(from points on the surfaces, closest hit), ``shadow`` (from surfaces to a light, any hit);
median of 3 timed calls after a warm-up (``dr.eval`` + ``dr.sync_thread``); compile time is
the warm-up's and is not in the figure. The per-ray counters (frusta, nodes, fragments,
tests) are the same for both forms (the walk is the same; ``tests/test_walk_loop_form.py``
checks it).

Results: ``reports/bench_loop_form.json`` (one record per cell, written as measured; a
rerun skips cells already there) and ``reports/bench_loop_form.md``. Never asserted.

Run: ``.venv/bin/python experiments/bench_loop_form.py [--meshes bunny] [--resolutions 64]``
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _study import REPORTS, Records, machine, machine_line  # noqa: E402

SETS = {"incoherent": ("random_inside", "intersect"), "surface": ("surface_random", "intersect"),
        "shadow": ("surface_to_light", "occluded")}
FORMS = ("nested", "flat")


def measure(acc, scene, rays: int, repeats: int) -> dict:
    """Per ray set: median / min / max ms of ``repeats`` timed queries after a warm-up."""
    import apit_drjit as ad
    from apit_ref import raysets
    from bench_queries import query_call, timed

    T = ad.types()
    out = {}
    for name, (family, query) in SETS.items():
        o, d, tmax = raysets.FAMILIES[family](scene, rays, 0, 128)
        O, D = T.Array3f(o.T), T.Array3f(d.T)
        TM = float("inf") if tmax is None else T.Float(tmax)
        first, compile_ms, runs = timed(query_call(acc, query, O, D, TM), repeats)
        out[name] = dict(ms_median=statistics.median(runs), ms_min=min(runs), ms_max=max(runs),
                         first_call_ms=first, compile_ms=compile_ms)
    return out


def write_markdown(path: Path, recs: list, meta: dict) -> None:
    lines = ["# The walk's loop form: nested against flat", "",
             f"What: {__doc__.split(chr(10) + chr(10))[2].replace(chr(10), ' ')}", "",
             f"Machine: {machine_line(meta)}. Produced by `experiments/bench_loop_form.py`; "
             f"raw records in `bench_loop_form.json`.", "",
             "| mesh | method | N | " + " | ".join(f"{s} nested ms | {s} flat ms | {s} speed-up"
                                                  for s in SETS) + " |",
             "|---|---|---:|" + "---:|" * (3 * len(SETS))]
    cells = {(r["mesh"], r["method"], r["resolution"], r["form"]): r for r in recs}
    for (mesh, method, n) in sorted({(r["mesh"], r["method"], r["resolution"]) for r in recs}):
        a, b = cells.get((mesh, method, n, "nested")), cells.get((mesh, method, n, "flat"))
        row = f"| {mesh} | {method} | {n} |"
        for s in SETS:
            ta = a["sets"][s]["ms_median"] if a else None
            tb = b["sets"][s]["ms_median"] if b else None
            row += (f" {ta:.0f} |" if ta else " - |") + (f" {tb:.0f} |" if tb else " - |")
            row += f" {ta / tb:.2f}x |" if ta and tb else " - |"
        lines.append(row)
    path.write_text("\n".join(lines) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="+", default=["bunny", "armadillo", "happy_buddha"])
    ap.add_argument("--resolutions", nargs="+", type=int, default=[64, 128, 256])
    ap.add_argument("--methods", nargs="+", default=["abuffer", "pit"])
    ap.add_argument("--rays", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(REPORTS / "bench_loop_form.json"))
    ap.add_argument("--fresh", action="store_true")
    args = ap.parse_args(argv)
    import apit_drjit as ad  # first: chooses libLLVM
    from apit_drjit import walk
    from apit_ref import meshes

    meta = machine(ad.mitsuba_variant())
    recs = Records(Path(args.out), ("mesh", "method", "resolution", "form"), fresh=args.fresh)
    todo = [(m, n, me) for m in args.meshes for n in args.resolutions for me in args.methods
            if any(not recs.done(mesh=m, method=me, resolution=n, form=f) for f in FORMS)]
    print(f"{len(todo)} structures to measure ({len(recs.items)} cells already in "
          f"{args.out})", flush=True)
    t_all = time.perf_counter()
    default_form = walk.LOOP
    for k, (mesh, n, method) in enumerate(todo, 1):
        try:
            V, F, info = meshes.mesh_in_box(mesh)
        except meshes.MeshNotFoundError as e:
            print(f"skipping {mesh}: {e}")
            continue
        acc = ad.build(V, F, info["center"], resolution=n, method=method)
        for form in FORMS:
            if recs.done(mesh=mesh, method=method, resolution=n, form=form):
                continue
            walk.LOOP = form
            try:
                sets = measure(acc, (V, F, info), args.rays, args.repeats)
            finally:
                walk.LOOP = default_form
            recs.add(dict(mesh=mesh, method=method, resolution=n, form=form, rays=args.rays,
                          repeats=args.repeats, sets=sets, machine=meta))
            print(f"[{k}/{len(todo)} {time.perf_counter() - t_all:5.0f} s] {mesh} N={n} "
                  f"{method} {form}: "
                  + "  ".join(f"{s} {v['ms_median']:.0f} ms" for s, v in sets.items()), flush=True)
            write_markdown(Path(args.out).with_suffix(".md"), recs.items, meta)
    if recs.items:
        write_markdown(Path(args.out).with_suffix(".md"), recs.items, recs.items[-1]["machine"])
    print(f"wrote {args.out} and its .md")


if __name__ == "__main__":
    main()
