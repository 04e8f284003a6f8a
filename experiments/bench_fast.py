"""Benchmark of the ``fast`` method: what each of its ideas buys, and how it scales.

Two studies, each timing every method in one process and one run (ratios compare only
within a run; the date of each record is kept):

* ``ablation``: each mesh of ``--meshes`` normalised in its closed box
  (:func:`apit_ref.meshes.mesh_in_box`), N = ``--resolution``, the ray sets of
  :mod:`bench_queries`; methods: Mitsuba's Embree (``mitsuba``), the paper's ``pit``, and
  ``fast`` with all its ideas on, with each one off (``fast -skip``: no tile skipping;
  ``fast -lists``: node lists scanned whole), with both off, without the direct path
  (``fast -direct``: every ray walked), without packed records (``fast -packets``: one
  gather per value, :mod:`apit_drjit.packets`), ``fast`` tracing the rays in
  (direction octant, origin pixel) order (``fast +sorted``: ``Accel.intersect(...,
  sort=True)``, the sort's time included), ``fast`` with lane refill (``fast +refill``:
  lanes take the next ray of a shared queue as soon as theirs is done,
  :func:`apit_drjit.walk_fast._refill`; for evaluated batches of rays), and, on shadow rays
  only, ``fast`` built around the rays' light (``fast @light``: every ray aims at the
  centre and takes the direct path, as ``apit_fast``'s light-centred structures do).
* ``scaling``: an icosphere of growing level (20 * 4^level triangles, radius 0.35) inside a
  closed box [-1, 1]^3, the centre at (0.6, 0.5, 0.55) outside the sphere, 100,000
  incoherent rays (uniform origins inside the box, uniform directions); ``pit``, ``fast``,
  ``fast +refill`` and Embree: Mrays/s, build time (second build, after a compiling one), bytes, counters.

Timing: :func:`bench_queries.timed` (warm-up call, then the median of ``--repeats`` calls,
``dr.eval`` + ``dr.sync_thread``). Results: ``reports/bench_fast.json`` (records written as
they are measured; a rerun skips cells already there, ``--fresh`` starts over) and
``reports/bench_fast.md``. Never asserts a timing.

Run: ``.venv/bin/python experiments/bench_fast.py [ablation|scaling|both] [--rays 100000]``
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import apit_drjit as ad  # first: chooses libLLVM
import mitsuba as mi
import numpy as np

from apit_drjit.accel import FastOptions
from apit_ref import meshes, raysets
from _study import Records, machine, machine_line
from bench_queries import (RAY_SETS, meshes_in_boxes, mitsuba_query_call, mitsuba_scene,
                           query_call, timed)

REPORTS = Path(__file__).resolve().parents[1] / "reports"
VARIANTS = {  # name -> build arguments (None: Mitsuba's Embree)
    "mitsuba": None,
    "pit": dict(method="pit"),
    "fast": dict(method="fast"),
    "fast -skip": dict(method="fast", fast=FastOptions(skip=False)),
    "fast -lists": dict(method="fast", fast=FastOptions(sorted_lists=False)),
    "fast -skip -lists": dict(method="fast", fast=FastOptions(skip=False, sorted_lists=False)),
    "fast -direct": dict(method="fast", fast=FastOptions(direct=False)),
    "fast -packets": dict(method="fast", fast=FastOptions(packets=False)),
    "fast +sorted": dict(method="fast"),
    "fast +refill": dict(method="fast"),
    # The structure centred on the shadow rays' light (shadow rays only): each ray aims at
    # the centre and takes the direct path; what apit_fast's light-centred structures buy.
    "fast @light": dict(method="fast"),
}
#: Variants measured on some ray sets only.
ONLY = {"fast @light": ("shadow",)}
LEVELS = (5, 6, 7, 8)


def measure(V, F, center, n: int, sets: dict, variants, repeats: int, label: dict, rec: Records,
            light=None):
    """Time every variant on every ray set of ``sets`` (name -> (o, d, tmax, query));
    ``light``: the shadow rays' light (the centre of ``fast @light``)."""
    ms = mitsuba_scene(V, F)
    T = ad.types()
    for name in variants:
        args = VARIANTS[name]
        todo = [s for s in sets if not rec.done(**label, ray_set=s, method=name)
                and s in ONLY.get(name, sets)]
        if not todo:
            continue
        acc = build_ms = None
        if args is not None:
            at = light if name.endswith("@light") else center
            ad.build(V, F, at, resolution=n, **args)  # compiles
            t0 = time.perf_counter()
            acc = ad.build(V, F, at, resolution=n, **args)
            build_ms = (time.perf_counter() - t0) * 1e3
        for rs in todo:
            o, d, tmax, query = sets[rs]
            tm = np.full(len(o), np.inf, np.float32) if tmax is None else tmax
            if acc is None:
                _, comp, runs = timed(mitsuba_query_call(ms, query, o, d, tm), repeats)
                cnt = {}
            else:
                O, D, TM = T.Array3f(o.T), T.Array3f(d.T), T.Float(tm)
                _, comp, runs = timed(query_call(acc, query, O, D, TM,
                                                 refill=name.endswith("+refill"),
                                                 sort=name.endswith("+sorted")), repeats)
                counted = (acc.occluded_counted(O, D, TM)[1] if query == "occluded"
                           else acc.intersect(O, D, TM, counters=True).counters)
                cnt = {k: float(np.mean(np.asarray(v))) for k, v in counted.items()}
            med = statistics.median(runs)
            r = dict(**label, ray_set=rs, method=name, query=query, rays=len(o), triangles=len(F),
                     resolution=n, mrays_per_s=len(o) / med / 1e3, run_ms_median=med,
                     run_ms_min=min(runs), run_ms_max=max(runs), compile_ms=comp,
                     build_ms=build_ms, bytes=acc.stats["bytes"] if acc else None,
                     fragments=acc.stats["fragments"] if acc else None, mean_counters=cnt,
                     date=time.strftime("%Y-%m-%d"))
            rec.add(r)
            print(f"{label} {rs:10s} {name:18s} {r['mrays_per_s']:7.2f} Mrays/s "
                  + " ".join(f"{k}={v:.1f}" for k, v in cnt.items()), flush=True)


def ablation(args, rec):
    for mesh, V, F, info in meshes_in_boxes(args.meshes):
        scene = (V, F, info)
        sets = {}
        for rs in args.ray_sets:
            fam, query = RAY_SETS[rs]
            sets[rs] = (*raysets.FAMILIES[fam](scene, args.rays, 0, args.resolution), query)
        measure(V, F, info["center"], args.resolution, sets, list(VARIANTS), args.repeats,
                dict(study="ablation", scene=mesh), rec, light=info["light"])


def scaling(args, rec):
    for level in args.levels:
        v, f = meshes.icosphere(level, radius=0.35)
        wv, wf = meshes.box_walls((-1, -1, -1), (1, 1, 1))
        V = np.concatenate([v, wv]).astype(np.float32)
        F = np.concatenate([f, wf + len(v)])
        center = np.array([0.6, 0.5, 0.55], np.float32)
        info = meshes.open_scene_info(V, F, center, name=f"icosphere{level}")
        info.update(box_lo=np.array([-1, -1, -1], np.float32), box_hi=np.array([1, 1, 1], np.float32),
                    closed=True)
        o, d, tmax = raysets.random_inside((V, F, info), args.rays, 0, args.resolution)
        measure(V, F, center, args.resolution, {"incoherent": (o, d, tmax, "intersect")},
                ["mitsuba", "pit", "fast", "fast +refill"], args.repeats,
                dict(study="scaling", scene=f"icosphere level {level}"), rec)


def markdown(rec: Records, meta: dict) -> str:
    items = rec.items
    dates = sorted({r["date"] for r in items})
    out = ["# The `fast` method: what each idea buys, and how it scales", "",
           f"{machine_line(meta)}. Records measured on {', '.join(dates)} (ratios are taken "
           "within one scene's records, measured in one process). Produced by "
           "`experiments/bench_fast.py`; raw records in `bench_fast.json`. "
           + __doc__.split("\n\n")[1].replace("\n", " "), ""]

    def ratio(a, b):
        return f"{a / b:.3g}" if a and b else ""

    def table(rows, study):
        idx = {(r["scene"], r["ray_set"], r["method"]): r for r in rows}
        out.extend(["| scene | rays | method | Mrays/s | / mitsuba | / pit | frusta | nodes | "
                    "fragments | tests | iterations | build ms | MB |",
                    "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"])
        for r in rows:
            c = r["mean_counters"]
            emb = idx.get((r["scene"], r["ray_set"], "mitsuba"), {}).get("mrays_per_s")
            pit = idx.get((r["scene"], r["ray_set"], "pit"), {}).get("mrays_per_s")
            f = lambda k: f"{c[k]:.1f}" if k in c else ""  # noqa: E731
            out.append(f"| {r['scene']} | {r['ray_set']} | {r['method']} | {r['mrays_per_s']:.3g} | "
                       f"{ratio(r['mrays_per_s'], emb)} | {ratio(r['mrays_per_s'], pit)} | "
                       f"{f('frusta')} | {f('nodes')} | {f('fragments')} | {f('tests')} | "
                       f"{f('iterations')} | "
                       f"{'' if r['build_ms'] is None else format(r['build_ms'], '.0f')} | "
                       f"{'' if r['bytes'] is None else format(r['bytes'] / 1e6, '.1f')} |")
        out.append("")

    abl = [r for r in items if r["study"] == "ablation"]
    if abl:
        out += ["## Each idea alone (on / off)", "",
                f"N = {abl[0]['resolution']}, {abl[0]['rays']:,} rays per set. Counters per ray: "
                "frusta = moves (for `fast`: tiles leapt and pixels left), nodes = tree nodes "
                "arrived at, fragments = fragments read, tests = triangle tests, iterations = loop "
                "iterations the ray was active in.", ""]
        order = list(VARIANTS)
        table(sorted(abl, key=lambda r: (r["scene"], r["ray_set"], order.index(r["method"]))), "ablation")
    sc = [r for r in items if r["study"] == "scaling"]
    if sc:
        out += ["## Scaling with depth complexity", ""]
        order = ["mitsuba", "pit", "fast", "fast +refill"]
        table(sorted(sc, key=lambda r: (r["triangles"], order.index(r["method"]))), "scaling")
        out += ["Throughput at the largest scene as a fraction of the same method's at the "
                "smallest; fragments examined per triangle test at the largest:", "",
                "| method | smallest -> largest triangles | throughput kept | fragments / tests |",
                "|---|---|---:|---:|"]
        for m in order:
            rs = sorted((r for r in sc if r["method"] == m), key=lambda r: r["triangles"])
            if len(rs) >= 2:
                c = rs[-1]["mean_counters"]
                ft = ratio(c.get("fragments"), c.get("tests")) if c else ""
                out.append(f"| {m} | {rs[0]['triangles']:,} -> {rs[-1]['triangles']:,} | "
                           f"{ratio(rs[-1]['mrays_per_s'], rs[0]['mrays_per_s'])} | {ft} |")
        out.append("")
    out += targets(items)
    return "\n".join(out)


def targets(items) -> list:
    """The issue's targets, each with the figure measured here and whether it is met
    (computed from the records, so a rerun rewrites the verdicts)."""
    idx = {(r["study"], r["scene"], r["ray_set"], r["method"]): r for r in items}
    rows = []

    def get(study, scene, rs, m, key="mrays_per_s"):
        r = idx.get((study, scene, rs, m))
        return None if r is None else (r[key] if key in r else r["mean_counters"].get(key))

    # Each target for `fast` as one ray per lane (the form inside the megakernel) and with
    # lane refill (evaluated batches: the wavefront form, these ray sets).
    for m in ("fast", "fast +refill"):
        for rs in ("incoherent", "surface"):
            f, e = get("ablation", "bunny", rs, m), get("ablation", "bunny", rs, "mitsuba")
            if f and e:
                rows.append((f"`{m}` / Embree, bunny box, {rs} rays", ">= 0.2", f / e))
        for rs in ("incoherent", "surface", "shadow"):
            f, p = get("ablation", "bunny", rs, m), get("ablation", "bunny", rs, "pit")
            if f and p:
                rows.append((f"`{m}` / `pit`, bunny box, {rs} rays", ">= 3", f / p))
        sc = sorted((r for r in items if r["study"] == "scaling" and r["method"] == m),
                    key=lambda r: r["triangles"])
        if len(sc) >= 2:
            rows.append((f"`{m}` throughput at {sc[-1]['triangles']:,} / at "
                         f"{sc[0]['triangles']:,} triangles", ">= 0.5",
                         sc[-1]["mrays_per_s"] / sc[0]["mrays_per_s"]))
            c = sc[-1]["mean_counters"]
            rows.append((f"`{m}` fragments examined / triangle tests at {sc[-1]['triangles']:,}",
                         "<= 4", c["fragments"] / c["tests"] if c.get("tests") else float("inf")))
    # Issue 15: rays through a centre, every mesh box.
    for scene in sorted({r["scene"] for r in items if r["study"] == "ablation"}):
        f, e = get("ablation", scene, "primary", "fast"), get("ablation", scene, "primary", "mitsuba")
        if f and e:
            rows.append((f"`fast` / Embree, {scene} box, camera rays (from the centre)", ">= 2",
                         f / e))
        f, e = (get("ablation", scene, "shadow", "fast @light"),
                get("ablation", scene, "shadow", "mitsuba"))
        if f and e:
            rows.append((f"`fast @light` / Embree any hit, {scene} box, shadow rays", ">= 1",
                         f / e))
    if not rows:
        return []
    out = ["## Targets", "", "| target | wanted | measured | |", "|---|---:|---:|---|"]
    for name, want, got in rows:
        op, bound = want.split()
        ok = got >= float(bound) if op == ">=" else got <= float(bound)
        out.append(f"| {name} | {want} | {got:.3g} | {'met' if ok else 'missed'} |")
    return out + [""]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("study", nargs="?", default="both", choices=("ablation", "scaling", "both"))
    ap.add_argument("--rays", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--meshes", nargs="+", default=["bunny", "armadillo", "happy_buddha"])
    ap.add_argument("--ray-sets", nargs="+", default=["incoherent", "surface", "shadow", "primary"])
    ap.add_argument("--levels", nargs="+", type=int, default=list(LEVELS))
    ap.add_argument("--fresh", action="store_true")
    args = ap.parse_args(argv)
    mi.set_variant(ad.mitsuba_variant())
    rec = Records(REPORTS / "bench_fast.json", ("study", "scene", "ray_set", "method"),
                  fresh=args.fresh)
    meta = machine(ad.mitsuba_variant())
    try:
        if args.study in ("ablation", "both"):
            ablation(args, rec)
        if args.study in ("scaling", "both"):
            scaling(args, rec)
    finally:
        (REPORTS / "bench_fast.md").write_text(markdown(rec, meta) + "\n")
        print(f"wrote {REPORTS / 'bench_fast.md'}")


if __name__ == "__main__":
    main()
