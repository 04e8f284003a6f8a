"""Where the direct path's time goes: gathers and memory latency (issue 15's profile of the
missed centre-ray targets).

Two measurements, both kernel times from Dr.Jit's kernel history (minimum over
``--rounds`` interleaved rounds after two warm-up calls), LLVM backend:

1. **Gather cost** (``gathers`` records): a symbolic loop of ``--iters`` steps over
   ``--lanes`` lanes, each step gathering ``Array4f`` records (4 words, one packet load)
   from a Float array of ``size`` MiB, either *independent* (each step's address known in
   advance: the next record of the lane's own list, as a pixel list's scan is) or
   *dependent* (each step's address read from the previous step's record: a fragment's
   triangle, then its corners). Per step and SIMD packet: the wall time per packet-step
   (``ms / (lanes / packet width) / iters``).
2. **Ray order** (``order`` records): the shadow rays of a paper scene's first bounce to
   its point light (as ``bench_centre.py`` makes them), traced by ``apit_fast``'s
   light-centred structure (``occluded``) and by Embree (``ray_test``) in three orders of
   the same rays: *raster* (the camera's pixel order, as the integrator traces them),
   *sorted* (by the light structure's cube pixel, :meth:`apit_drjit.accel.Accel.ray_order`,
   sorting not timed) and *random*. The same answers in every order (checked).

Results: ``reports/bench_memory.json`` (one record per cell, written as measured; a rerun
skips what is there, ``--fresh`` starts over) and ``reports/bench_memory.md``. Never asserts
a timing.

    .venv/bin/python experiments/bench_memory.py [--scenes paper_armadillo ...] [--fresh]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import apit_mitsuba  # noqa: E402,F401  (first: libLLVM, variant, plugin)
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

import apit_drjit  # noqa: E402
from _study import REPORTS, Records, kernel_timed, machine, machine_line  # noqa: E402
from apit_drjit.variant import packet_width  # noqa: E402
from apit_mitsuba import scenes  # noqa: E402
from apit_mitsuba.intersection import backends as B  # noqa: E402
from bench_centre import camera_rays, shadow_rays  # noqa: E402

T = apit_drjit.types()
SIZES_MIB = (0.25, 4.0, 16.0, 64.0)
ORDERS = ("raster", "sorted", "random")


def kernel_ms(fn, rounds: int) -> float:
    """Minimum over ``rounds`` calls of ``fn``'s kernels' execution time (ms)."""
    fn()
    fn()
    best = float("inf")
    for _ in range(rounds):
        best = min(best, kernel_timed(fn)[2])
    return best


def gather_cell(size_mib: float, pattern: str, args) -> dict:
    """One gather-cost cell: ``pattern`` 'independent' or 'dependent'."""
    rng = np.random.default_rng(7)
    records = max(int(size_mib * 2 ** 20) // 16, 16)
    words = rng.random(4 * records).astype(np.float32)
    # word 3 of each record: the index of another record (the dependent chain's next step)
    words[3::4] = rng.integers(0, records, records).astype(np.uint32).view(np.float32)
    data = T.Float(words)
    start = T.UInt32(rng.integers(0, records, args.lanes).astype(np.uint32))
    dr.eval(data, start)

    def run():
        def body(i, acc, cur):
            r = dr.gather(T.Array4f, data, cur)
            acc = acc + r[0] * r[1] - r[2]
            nxt = (dr.reinterpret_array(T.UInt32, r[3]) if pattern == "dependent"
                   else (cur + 1) % records)
            return i + 1, acc, nxt

        _, acc, _ = dr.while_loop((T.UInt32(0), dr.zeros(T.Float, args.lanes), T.UInt32(start)),
                                  lambda i, a, c: i < args.iters, body)
        dr.eval(acc)
        dr.sync_thread()

    ms = kernel_ms(run, args.rounds)
    width = packet_width("llvm") or 1
    return dict(kind="gathers", cell=f"{size_mib:g} MiB {pattern}", size_mib=size_mib,
                pattern=pattern, lanes=args.lanes, iters=args.iters, kernel_ms=ms,
                ns_per_packet_step=ms * 1e6 / (args.lanes / width) / args.iters,
                date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))


def order_cell(name: str, args) -> dict:
    """One scene's ray-order cell: Embree and apit_fast's light structure, three orders."""
    scene = scenes.load_scene(name, args.film, args.film)
    light = next(e for e in scene.emitters()
                 if mi.has_flag(e.flags(), mi.EmitterFlags.DeltaPosition))
    ray = shadow_rays(scene, camera_rays(scene, args.film), light)
    be = B.make_backend("apit_fast", resolution=args.resolution)
    be.prepare(scene)
    acc = be._for_light(light)
    n = dr.width(ray.maxt)
    perms = {"raster": dr.arange(T.UInt32, n), "sorted": acc.ray_order(ray.o, ray.d),
             "random": T.UInt32(np.random.default_rng(1).permutation(n).astype(np.uint32))}
    out = dict(kind="order", cell=name, scene=name, rays=int(n), film=args.film,
               resolution=args.resolution,
               date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
    ref = None
    for order in ORDERS:
        p = perms[order]
        p = mi.UInt32(p)
        o, d, tm = (dr.gather(mi.Point3f, ray.o, p), dr.gather(mi.Vector3f, ray.d, p),
                    dr.gather(mi.Float, ray.maxt, p))
        dr.eval(o, d, tm)
        r = mi.Ray3f(o, d)
        r.maxt = tm
        active = dr.full(mi.Bool, True, n)
        ans_e = np.asarray(scene.ray_test(r, active))
        ans_a = np.asarray(acc.occluded(o, d, tm))
        back = np.empty(n, bool)
        back[np.asarray(p)] = ans_a
        ref = back if ref is None else ref
        out[f"{order}_differ_from_embree"] = int((ans_a != ans_e).sum())
        out[f"{order}_differ_from_raster"] = int((back != ref).sum())
        out[f"{order}_embree_ms"] = kernel_ms(
            lambda: (dr.eval(scene.ray_test(r, active)), dr.sync_thread()), args.rounds)
        out[f"{order}_apit_fast_ms"] = kernel_ms(
            lambda: (dr.eval(acc.occluded(o, d, tm)), dr.sync_thread()), args.rounds)
        print(f"{name} {order}: Embree {out[f'{order}_embree_ms']:.2f} ms, apit_fast "
              f"{out[f'{order}_apit_fast_ms']:.2f} ms", flush=True)
    return out


def markdown(rec: Records, meta: dict) -> str:
    L = ["# Where the direct path's time goes: gathers and memory latency", "",
         machine_line(meta) + ". Produced by `experiments/bench_memory.py`; raw records in "
         "`bench_memory.json`. Kernel times (Dr.Jit's kernel history), the minimum over the "
         "rounds after two warm-up calls. Never asserts a timing.", "",
         "## 1. One gather step of a symbolic loop", "",
         "Each step of a loop over many lanes gathers one `Array4f` record (16 bytes, one "
         "packet load) from an array of the given size; *independent*: the next record's "
         "address is known in advance (a pixel list scanned in order), *dependent*: it is "
         "read from the record just loaded (a fragment's triangle, then its corners). Wall "
         "time per SIMD packet and step.", "",
         "| array | pattern | lanes | steps | kernel ms | ns per packet-step |",
         "|---:|---|---:|---:|---:|---:|"]
    for r in rec.items:
        if r.get("kind") == "gathers":
            L.append(f"| {r['size_mib']:g} MiB | {r['pattern']} | {r['lanes']:,} | {r['iters']} "
                     f"| {r['kernel_ms']:.2f} | {r['ns_per_packet_step']:.1f} |")
    L += ["", "## 2. The same shadow rays in three orders", "",
          "First-bounce shadow rays to the point light (as `bench_centre.py` makes them), "
          "traced by `apit_fast`'s light-centred structure and by Embree's `ray_test` in the "
          "camera's pixel order (*raster*, how the integrator traces them), sorted by the "
          "light structure's cube pixel (*sorted*; the sort itself not timed) and in a "
          "random order. Answers differing from Embree's are counted in every order.", "",
          "| scene | rays | order | Embree ms | apit_fast ms | apit_fast / raster | "
          "ratio (Embree / apit_fast) | answers differing |",
          "|---|---:|---|---:|---:|---:|---:|---:|"]
    for r in rec.items:
        if r.get("kind") != "order":
            continue
        base = r["raster_apit_fast_ms"]
        for order in ORDERS:
            e, a = r[f"{order}_embree_ms"], r[f"{order}_apit_fast_ms"]
            L.append(f"| {r['scene']} ({r['film']}^2, N = {r['resolution']}, {r['date']}) | "
                     f"{r['rays']:,} | {order} | {e:.2f} | {a:.2f} | {a / base:.2f} | "
                     f"{e / a:.2f} | {r[f'{order}_differ_from_embree']} |")
    L += ["", "Reading: a gather step costs about the same whatever the words are used for; "
          "what changes it is where the record lies (cache or memory) and whether its "
          "address waits on the step before. The direct path's scan is a dependent chain "
          "(fragment, then its triangle's corners), and its time follows the rays' order "
          "(memory locality), not the arithmetic of the triangle test.", ""]
    return "\n".join(L) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["paper_armadillo", "paper_bunny",
                                                     "paper_buddha"])
    ap.add_argument("--film", type=int, default=512)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--lanes", type=int, default=250_000)
    ap.add_argument("--iters", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--fresh", action="store_true")
    args = ap.parse_args(argv)
    rec = Records(REPORTS / "bench_memory.json", ("kind", "cell"), fresh=args.fresh)
    meta = machine(mi.variant())
    cells = [("gathers", f"{s:g} MiB {p}", lambda s=s, p=p: gather_cell(s, p, args))
             for s in SIZES_MIB for p in ("independent", "dependent")]
    cells += [("order", name, lambda name=name: order_cell(name, args)) for name in args.scenes]
    for k, (kind, cell, fn) in enumerate(cells):
        if rec.done(kind=kind, cell=cell):
            continue
        try:
            r = fn()
        except scenes.SceneDataError as e:
            print(f"skipping {cell}: {e}")
            continue
        rec.add(r)
        if kind == "gathers":
            print(f"[{k + 1}/{len(cells)}] {cell}: {r['ns_per_packet_step']:.1f} ns per "
                  "packet-step", flush=True)
        (REPORTS / "bench_memory.md").write_text(markdown(rec, meta))
    (REPORTS / "bench_memory.md").write_text(markdown(rec, meta))


if __name__ == "__main__":
    main()
