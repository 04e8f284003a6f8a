"""Benchmark: ray-query throughput of the A-Buffer and A-PIT against Embree.

For each mesh (bunny, armadillo, happy_buddha, each normalised inside a closed box of
walls, as in the tests), A-Buffer resolution N and ray set, measures:

* ``abuffer`` and ``pit``: :meth:`apit_drjit.Accel.intersect` (closest hit) or
  :meth:`~apit_drjit.Accel.occluded` (shadow rays), after one warm-up call; the warm-up's
  JIT compile time (``dr.kernel_history()``: codegen + backend) is reported apart;
  ``mrays_per_s`` = rays / median of ``--repeats`` timed calls (``dr.eval`` +
  ``dr.sync_thread``).
* ``mitsuba``: Mitsuba's own ``scene.ray_intersect_preliminary`` / ``scene.ray_test``
  (Embree on LLVM) on the same triangles, timed the same way.
* ``embreex``: the independent Embree binding (one ray at a time, single thread: it is
  the correctness reference, timed for completeness).

Also build time (after a first, compiling build), fragment count and bytes. Results go to
``reports/bench_queries.json`` (one record per measurement, written as it is measured;
a rerun skips records already there, so an interrupted run resumes) and a Markdown
table ``reports/bench_queries.md``. Timings are never asserted; this is not a test.

Run: ``.venv/bin/python experiments/bench_queries.py [--rays 100000] [--meshes bunny]``
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import apit_drjit as ad  # first: chooses libLLVM
import drjit as dr
import mitsuba as mi
import numpy as np

from apit_ref import meshes, raysets
from apit_ref.embree import EmbreeReference

REPORTS = Path(__file__).resolve().parents[1] / "reports"
#: Structure methods timed (``apit_drjit.build(method=...)``): the paper's two and ``fast``;
#: ``fast+refill`` is ``fast`` queried with lane refill (``Accel.intersect(..., refill=True)``,
#: for evaluated ray batches: the wavefront integrator, these sets).
METHODS = ("abuffer", "pit", "fast", "fast+refill")


def build_method(method: str) -> str:
    """The ``apit_drjit.build`` method of a timed method name."""
    return method.split("+")[0]
RAY_SETS = {  # name in the report -> (family, query)
    "incoherent": ("random_inside", "intersect"),
    "primary": ("from_center", "intersect"),
    "surface": ("surface_random", "intersect"),
    "shadow": ("surface_to_light", "occluded"),
}


def machine() -> str:
    """CPU model, thread count and OS (the same line for every study report)."""
    import os
    import platform

    from _study import cpu_model
    return f"{cpu_model()}, {os.cpu_count()} threads, {platform.system()} {platform.release()}"


def query_call(acc, query: str, O, D, TM, refill: bool = False, sort: bool = False):
    """A function that runs one evaluated, synchronised query (``"intersect"``: closest hit,
    ``"occluded"``: any hit) of all rays through ``acc``: what the benchmarks time.
    ``refill``: with lane refill (method ``fast``); ``sort``: the rays traced in
    :meth:`apit_drjit.accel.Accel.ray_order` (the sort's time included)."""
    kw = {"refill": True} if refill else {}
    if sort:
        kw["sort"] = True

    def fn():
        if query == "occluded":
            dr.eval(acc.occluded(O, D, TM, **kw))
        else:
            h = acc.intersect(O, D, TM, **kw)
            dr.eval(h.t, h.prim, h.u, h.v)
        dr.sync_thread()
    return fn


def mitsuba_query_call(mscene, query: str, o, d, tm):
    """As :func:`query_call`, through Mitsuba's own ray tracing (Embree on LLVM) of the
    scene ``mscene`` (:func:`mitsuba_scene`), NumPy rays ``o``, ``d`` and ``tm`` (tmax)."""
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T), mi.Float(np.minimum(tm, 3e38)))

    def fn():
        if query == "occluded":
            dr.eval(mscene.ray_test(ray))
        else:
            r = mscene.ray_intersect_preliminary(ray)
            dr.eval(r.t, r.prim_index)
        dr.sync_thread()
    return fn


def meshes_in_boxes(names):
    """``(name, V, F, info)`` of each mesh of ``names`` normalised in its closed box
    (:func:`apit_ref.meshes.mesh_in_box`); a missing mesh is skipped with the message that
    says where to get it."""
    for name in names:
        try:
            V, F, info = meshes.mesh_in_box(name)
        except meshes.MeshNotFoundError as e:
            print(f"skipping {name}: {e}")
            continue
        yield name, V, F, info


def timed(fn, repeats):
    """(first-call ms, compile ms of the first call, list of later-call ms)."""
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    t0 = time.perf_counter()
    fn()
    first = (time.perf_counter() - t0) * 1e3
    hist = dr.kernel_history()
    compile_ms = sum(k.get("codegen_time", 0) + k.get("backend_time", 0) for k in hist
                     if k.get("type") == dr.KernelType.JIT)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        runs.append((time.perf_counter() - t0) * 1e3)
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    return first, compile_ms, runs


def mitsuba_scene(V, F):
    mesh = mi.Mesh("bench", len(V), len(F))
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(V.ravel())
    p["faces"] = mi.UInt32(F.ravel().astype(np.uint32))
    p.update()
    return mi.load_dict({"type": "scene", "m": mesh})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rays", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--meshes", nargs="+", default=["bunny", "armadillo", "happy_buddha"])
    ap.add_argument("--resolutions", nargs="+", type=int, default=[64, 128, 256])
    ap.add_argument("--ray-sets", nargs="+", default=list(RAY_SETS))
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--out", default=str(REPORTS / "bench_queries.json"))
    ap.add_argument("--fresh", action="store_true", help="ignore earlier results")
    ap.add_argument("--markdown-only", action="store_true", help="rewrite the .md from the .json")
    args = ap.parse_args(argv)
    if args.markdown_only:
        data = json.loads(Path(args.out).read_text())
        write_markdown(Path(args.out).with_suffix(".md"), data["meta"], data["records"])
        return
    mi.set_variant(ad.mitsuba_variant())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    records = [] if args.fresh or not out.exists() else json.loads(out.read_text())["records"]
    done = {(r["mesh"], r["ray_set"], r["method"], r["resolution"]) for r in records}
    meta = dict(machine=machine(), backend=ad.backend(), variant=ad.mitsuba_variant(),
                drjit=dr.__version__, mitsuba=mi.__version__, rays=args.rays,
                repeats=args.repeats, how=__doc__.split("\n\n")[1].replace("\n", " "))

    def save():
        out.write_text(json.dumps(dict(meta=meta, records=records), indent=1))
        write_markdown(out.with_suffix(".md"), meta, records)

    for mesh, V, F, info in meshes_in_boxes(args.meshes):
        scene = (V, F, info)
        sets = {name: raysets.FAMILIES[fam](scene, args.rays, 0, 128) for name, (fam, _) in RAY_SETS.items()
                if name in args.ray_sets}
        mscene = mitsuba_scene(V, F)
        ref = EmbreeReference(V, F)
        for rs_name, (o, d, tmax) in sets.items():
            query = RAY_SETS[rs_name][1]
            tm = np.full(len(o), np.inf, np.float32) if tmax is None else tmax
            for method in ("mitsuba", "embreex"):
                key = (mesh, rs_name, method, 0)
                if key in done:
                    continue
                if method == "mitsuba":
                    first, comp, runs = timed(mitsuba_query_call(mscene, query, o, d, tm),
                                              args.repeats)
                else:
                    n_sub = min(len(o), 20_000)  # embreex is single-threaded: a subset

                    def fn():
                        (ref.occluded if query == "occluded" else ref.intersect)(o[:n_sub], d[:n_sub], tm[:n_sub])
                    first, comp, runs = timed(fn, 1)
                    runs = [r * len(o) / n_sub for r in runs]
                med = statistics.median(runs)
                records.append(dict(mesh=mesh, triangles=len(F), ray_set=rs_name, query=query,
                                    method=method, resolution=0, rays=len(o), date=_today(),
                                    mrays_per_s=len(o) / med / 1e3, run_ms_median=med,
                                    run_ms_min=min(runs), run_ms_max=max(runs), compile_ms=comp,
                                    build_ms=None, fragments=None, bytes=None))
                done.add(key)
                print(f"{mesh:13s} {rs_name:10s} {method:8s}       {records[-1]['mrays_per_s']:7.2f} Mrays/s", flush=True)
                save()
        for n in args.resolutions:
            for method in args.methods:
                todo = [s for s in sets if (mesh, s, method, n) not in done]
                if not todo:
                    continue
                ad.build(V, F, info["center"], resolution=n, method=build_method(method))  # compiles
                t0 = time.perf_counter()
                acc = ad.build(V, F, info["center"], resolution=n, method=build_method(method))
                build_ms = (time.perf_counter() - t0) * 1e3
                for rs_name in todo:
                    o, d, tmax = sets[rs_name]
                    query = RAY_SETS[rs_name][1]
                    tm = np.inf if tmax is None else tmax
                    O, D = ad.types().Array3f(o.T), ad.types().Array3f(d.T)
                    TM = tm if tmax is None else ad.types().Float(tm)

                    first, comp, runs = timed(query_call(acc, query, O, D, TM,
                                                         refill=method.endswith("+refill")),
                                              args.repeats)
                    if query == "occluded":
                        _, counted = acc.occluded_counted(O, D, TM)
                    else:
                        counted = acc.intersect(O, D, TM, counters=True).counters
                    cnt = {k: float(np.mean(np.asarray(v))) for k, v in counted.items()}
                    med = statistics.median(runs)
                    records.append(dict(mesh=mesh, triangles=len(F), ray_set=rs_name, query=query,
                                        method=method, resolution=n, rays=len(o), date=_today(),
                                        mrays_per_s=len(o) / med / 1e3, run_ms_median=med,
                                        run_ms_min=min(runs), run_ms_max=max(runs), compile_ms=comp,
                                        build_ms=build_ms, build_phases_ms=acc.stats["build_ms"],
                                        fragments=acc.stats["fragments"], nodes=acc.stats["nodes"],
                                        bytes=acc.stats["bytes"], max_height=acc.stats["max_height"],
                                        mean_height=acc.stats["mean_height"], mean_counters=cnt))
                    done.add((mesh, rs_name, method, n))
                    print(f"{mesh:13s} {rs_name:10s} {method:8s} N={n:4d} {records[-1]['mrays_per_s']:7.2f} Mrays/s "
                          f"build {build_ms:7.1f} ms  compile {comp:6.0f} ms  "
                          + " ".join(f"{k}={v:.1f}" for k, v in cnt.items()), flush=True)
                    save()
    save()
    print(f"wrote {out} and {out.with_suffix('.md')}")


def _today() -> str:
    return time.strftime("%Y-%m-%d")


def write_markdown(path: Path, meta: dict, records: list):
    lines = ["# Ray-query benchmark", "",
             f"Measured on {meta['machine']}; Dr.Jit {meta['drjit']} backend `{meta['backend']}`, "
             f"Mitsuba {meta['mitsuba']} (`{meta['variant']}`); {meta['rays']:,} rays per set; "
             f"median of {meta['repeats']} timed calls after a warm-up. {meta['how']}", "",
             "Produced by `experiments/bench_queries.py`; raw records in `bench_queries.json`.", "",
             f"Measured on {_dates(records)}. Counters are per-ray means (shadow rays: counted up to "
             "the first hit): frusta = frusta entered (`fast`: tiles leapt and pixels left), nodes = "
             "tree nodes arrived at, fragments = fragments read through the depth filter, tests = "
             "triangle tests, iterations = iterations of the walk's loop the ray was active in "
             "(`fast` only).", "",
             "| mesh | rays | method | N | Mrays/s | build ms | compile ms | fragments | MB | frusta/ray | nodes/ray | fragments examined/ray | tests/ray | iterations/ray |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in sorted(records, key=lambda r: (r["mesh"], r["ray_set"], r["resolution"], r["method"])):
        c = r.get("mean_counters") or {}
        fmt = lambda x, f="{:.1f}": "" if x is None else f.format(x)  # noqa: E731
        lines.append(f"| {r['mesh']} | {r['ray_set']} | {r['method']} | {r['resolution'] or ''} | "
                     f"{r['mrays_per_s']:.2f} | {fmt(r['build_ms'])} | {fmt(r['compile_ms'], '{:.0f}')} | "
                     f"{fmt(r['fragments'], '{:,}')} | {fmt(r['bytes'] and r['bytes'] / 1e6, '{:.1f}')} | "
                     f"{fmt(c.get('frusta'))} | {fmt(c.get('nodes'))} | {fmt(c.get('fragments'))} | "
                     f"{fmt(c.get('tests'))} | {fmt(c.get('iterations'))} |")
    # Ratios, computed from the records above (same machine, same run).
    idx = {(r["mesh"], r["ray_set"], r["method"], r["resolution"]): r["mrays_per_s"] for r in records}
    lines += ["", "## Ratios (from the records above)", "",
              "`pit / abuffer`: speed-up of the paper's tree over its A-Buffer baseline; "
              "`fast / pit`: speed-up of this project's structure over the paper's A-PIT (target "
              ">= 3 on incoherent, surface and shadow rays in the bunny box at N = 128); "
              "`x / mitsuba`: fraction of Mitsuba's Embree throughput (target for `fast` >= 0.2 "
              "on incoherent and surface rays in the bunny box at N = 128).", "",
              "`fast+refill`: `fast` with lane refill, for evaluated batches of rays.", "",
              "| mesh | rays | N | pit / abuffer | fast / pit | fast+refill / pit | pit / mitsuba | "
              "fast / mitsuba | fast+refill / mitsuba | abuffer / mitsuba |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for (mesh, rs, method, n), v in sorted(idx.items()):
        if method != "pit":
            continue
        ab, ms = idx.get((mesh, rs, "abuffer", n)), idx.get((mesh, rs, "mitsuba", 0))
        fa = idx.get((mesh, rs, "fast", n))
        fr = idx.get((mesh, rs, "fast+refill", n))
        f = lambda a, b: f"{a / b:.3g}" if a and b else ""  # noqa: E731
        lines.append(f"| {mesh} | {rs} | {n} | {f(v, ab)} | {f(fa, v)} | {f(fr, v)} | "
                     f"{f(v, ms)} | {f(fa, ms)} | {f(fr, ms)} | {f(ab, ms)} |")
    path.write_text("\n".join(lines) + "\n")


def _dates(records) -> str:
    ds = sorted({r.get("date", "an undated run") for r in records})
    return ds[0] if len(ds) == 1 else f"{ds[0]} to {ds[-1]} (ratios compare only within one date)"


if __name__ == "__main__":
    main()
