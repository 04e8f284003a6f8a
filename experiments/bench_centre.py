"""Centre rays as issue 15 measures them: a frame's camera rays and first-bounce shadow rays.

Per scene (the paper's three and the built-in ``default``; ``--film`` pixels square, one
ray per pixel centre in raster order, as the sensor makes them): the camera rays, then from
every hit a shadow ray to each point / spot light by Mitsuba's ``spawn_ray_to`` the light's
sample (receivers kept where the light is on the side the camera sees). Both sets are timed
through the backend interface, as the integrator calls it (``intersect(scene, ray, active,
coherent=True)`` for camera rays, ``occluded(scene, ray, active, light)`` for shadow rays),
evaluated and synchronised: ``mitsuba`` (Embree, closest hit / ``ray_test``) against
``apit_fast`` at N = ``--resolution`` (its structure around the observer for camera rays,
its light-centred structure for shadow rays). Interleaved: every query compiled and run
twice, then ``--rounds`` rounds each call every query ``--calls`` times in turn; a cell is
the median over the rounds of its wall time (Python tracing of the query included, about
1-2 ms per ``apit_fast`` call) and, apart, of its kernels' execution time (Dr.Jit's kernel
history: what a megakernel frame pays, tracing once per frame). Answers are compared with
Embree's on every ray (hit or not, and the primitive). Results: ``reports/bench_centre.json``
(one record per scene and N, written as measured; a rerun skips what is there, ``--fresh``
starts over) and ``reports/bench_centre.md``. Never asserts a timing.

    .venv/bin/python experiments/bench_centre.py [--scenes paper_bunny ...] [--film 512]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import apit_mitsuba  # noqa: E402,F401  (first: libLLVM, variant, plugin)
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

from _study import (REPORTS, Records, kernel_timed, machine, machine_line,  # noqa: E402
                    measure_scenes)
from apit_mitsuba import scenes  # noqa: E402
from apit_mitsuba.comparison import agreement  # noqa: E402
from apit_mitsuba.intersection import backends as B  # noqa: E402

SCENES = ("paper_bunny", "paper_armadillo", "paper_buddha", "default")
TARGETS = {"camera": 2.0, "shadow": 1.0}


def camera_rays(scene, side: int):
    """The sensor's rays through the centres of a ``side`` x ``side`` grid, raster order."""
    y, x = np.mgrid[0:side, 0:side]
    pos = mi.Point2f(*((np.stack([x.ravel(), y.ravel()]) + 0.5) / side).astype(np.float32))
    ray, _ = scene.sensors()[0].sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
    dr.eval(ray)
    return ray


def shadow_rays(scene, cam, light):
    """Shadow rays from the camera rays' hits to ``light`` (``spawn_ray_to`` its sample),
    where the light is on the side the camera sees; a compacted ``Ray3f``."""
    si = scene.ray_intersect(cam)
    ds, _ = light.sample_direction(si, mi.Point2f(0.5, 0.5), si.is_valid())
    facing = si.is_valid() & (ds.pdf > 0) & (dr.dot(si.n, ds.d) * dr.dot(si.n, -cam.d) > 0)
    ray = si.spawn_ray_to(ds.p)
    keep = mi.UInt32(np.nonzero(np.asarray(facing))[0].astype(np.uint32))
    out = mi.Ray3f(dr.gather(mi.Point3f, ray.o, keep), dr.gather(mi.Vector3f, ray.d, keep))
    out.maxt = dr.gather(mi.Float, ray.maxt, keep)
    dr.eval(out)
    return out


def measure(name, args) -> dict:
    scene = scenes.load_scene(name, args.film, args.film)
    cam = camera_rays(scene, args.film)
    lights = [e for e in scene.emitters() if mi.has_flag(e.flags(), mi.EmitterFlags.DeltaPosition)]
    sets = {"camera": (cam, None)}
    for k, light in enumerate(lights):
        sets["shadow" if k == 0 else f"shadow {k}"] = (shadow_rays(scene, cam, light), light)
    bes = {"mitsuba": B.make_backend("mitsuba"),
           "apit_fast": B.make_backend("apit_fast", resolution=args.resolution)}
    t0 = time.perf_counter()
    bes["apit_fast"].prepare(scene)
    build_ms = (time.perf_counter() - t0) * 1e3
    calls, answers = {}, {}
    for bname, be in bes.items():
        for sname, (ray, light) in sets.items():
            active = dr.full(mi.Bool, True, dr.width(ray.maxt))
            if light is None:
                def call(be=be, ray=ray, active=active):
                    pi = be.intersect(scene, ray, active, coherent=True)
                    r = (pi.is_valid(), pi.prim_index, pi.shape_index)
                    dr.eval(r)
                    dr.sync_thread()
                    return r
            else:
                def call(be=be, ray=ray, active=active, light=light):
                    r = be.occluded(scene, ray, active, light)
                    dr.eval(r)
                    dr.sync_thread()
                    return (r,)
            calls[(bname, sname)] = call
    for key, c in calls.items():
        c()
        answers[key] = [np.asarray(a) for a in c()]
    wall = {k: [] for k in calls}
    kern = {k: [] for k in calls}
    for _ in range(args.rounds):
        for key, c in calls.items():
            for _ in range(args.calls):
                _, w, k = kernel_timed(c)
                wall[key].append(w)
                kern[key].append(k)
    cells = {}
    for sname, (ray, light) in sets.items():
        n = int(dr.width(ray.maxt))
        ref = answers[("mitsuba", sname)]
        got = answers[("apit_fast", sname)]
        # shadow rays: blocked or free; camera rays: hit or miss, and the primitive hit
        bad = ref[0] != got[0]
        if len(ref) > 1:
            bad |= ref[0] & ((ref[1] != got[1]) | (ref[2] != got[2]))
        bad = np.nonzero(bad)[0]
        cells[sname] = dict(rays=n, hit_fraction=float(ref[0].mean()), differ=len(bad),
                            differ_classes=_classes(scene, bes, ray, light, bad),
                            **{
            f"{b}_{m}_ms": statistics.median(src[(b, sname)])
            for b in bes for m, src in (("wall", wall), ("kernel", kern))})
        c = cells[sname]
        print(f"{name} {sname}: {n:,} rays; Embree {c['mitsuba_kernel_ms']:.2f} ms, apit_fast "
              f"{c['apit_fast_kernel_ms']:.2f} ms kernel ({c['mitsuba_kernel_ms'] / c['apit_fast_kernel_ms']:.2f}x); "
              f"wall {c['mitsuba_wall_ms']:.2f} / {c['apit_fast_wall_ms']:.2f}; differ {c['differ']}",
              flush=True)
    st = bes["apit_fast"].stats
    return dict(scene=name, film=args.film, resolution=args.resolution, rounds=args.rounds,
                calls=args.calls, sets=cells, build_ms=build_ms,
                light_structures=st.get("lights", []),
                date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))


def _classes(scene, bes, ray, light, bad) -> dict:
    """The rays ``bad`` (indices into ``ray``) that Embree and ``apit_fast`` answered
    differently, replayed through both backends and classified as
    :func:`agreement.hit_agreement` does (an edge tie, a graze, ..., or ``unexplained``):
    class -> count, the nonzero ones."""
    if not len(bad):
        return {}
    o = np.array(ray.o, np.float32).reshape(3, -1).T[bad]
    d = np.array(ray.d, np.float32).reshape(3, -1).T[bad]
    t = np.array(ray.maxt, np.float32)[bad]
    batch = agreement.RayBatch("closest" if light is None else "shadow", o, d, t, bad, light)
    res = agreement.hit_agreement(scene, [batch], bes["mitsuba"], bes["apit_fast"])
    return {k: v for k, v in res["classes"].items() if v}


def markdown(rec: Records, meta: dict) -> str:
    L = ["# Centre rays: camera rays and first-bounce shadow rays (issue 15's targets)", "",
         f"{machine_line(meta)}. Produced by `experiments/bench_centre.py`; raw records in "
         "`bench_centre.json`. " + " ".join(__doc__.split("\n\n")[1].split()), "",
         "Throughput ratio = Embree's time / `apit_fast`'s time on the same rays (above 1: "
         "`apit_fast` is faster). Targets (issue 15): camera rays at least 2x Embree's "
         "closest-hit throughput, shadow rays to a point light at least 1x Embree's any hit.", "",
         "| scene | rays | count | hit / blocked | Embree ms (kernel) | apit_fast ms (kernel) "
         "| ratio (kernel) | target | met | Embree ms (wall) | apit_fast ms (wall) | ratio (wall) "
         "| answers differing |",
         "|---|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|"]
    for r in rec.items:
        for sname, c in r["sets"].items():
            rk = c["mitsuba_kernel_ms"] / c["apit_fast_kernel_ms"]
            rw = c["mitsuba_wall_ms"] / c["apit_fast_wall_ms"]
            tgt = TARGETS.get(sname.split()[0])
            L.append(f"| {r['scene']} ({r['film']}^2, N = {r['resolution']}, {r['date']}) | "
                     f"{sname} | {c['rays']:,} | {c['hit_fraction']:.1%} | "
                     f"{c['mitsuba_kernel_ms']:.2f} | {c['apit_fast_kernel_ms']:.2f} | {rk:.2f} | "
                     f">= {tgt:g} | {'yes' if rk >= tgt else 'no'} | {c['mitsuba_wall_ms']:.2f} | "
                     f"{c['apit_fast_wall_ms']:.2f} | {rw:.2f} | {_differ(c)} |")
    L += ["", "Differing answers: camera rays whose hit / miss or primitive differs from Embree's, "
          "shadow rays whose blocked / free answer differs; each replayed through both "
          "backends and classified as `reports/accuracy.md` classifies rays "
          "(`agreement.hit_agreement`): " + "; ".join(
              f"`{k}`: {agreement.CLASS_TEXT[k]}" for k in agreement.CLASSES) + ".", ""]
    return "\n".join(L) + "\n"


def _differ(c) -> str:
    """A cell's differing answers and their classes (``0``, or ``1 (tie_shared_edge 1)``)."""
    cls = c.get("differ_classes")
    if not c["differ"] or cls is None:
        return str(c["differ"])
    return f"{c['differ']} (" + ", ".join(f"{k} {v}" for k, v in cls.items()) + ")"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES))
    ap.add_argument("--film", type=int, default=512)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--calls", type=int, default=2)
    ap.add_argument("--fresh", action="store_true")
    args = ap.parse_args(argv)
    rec = Records(REPORTS / "bench_centre.json", ("scene", "film", "resolution"), fresh=args.fresh)
    meta = machine(mi.variant())
    measure_scenes(rec, args.scenes, lambda name: measure(name, args),
                   lambda: (REPORTS / "bench_centre.md").write_text(markdown(rec, meta)),
                   film=args.film, resolution=args.resolution)


if __name__ == "__main__":
    main()
