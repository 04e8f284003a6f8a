"""Where a frame's time goes, by ray kind, measured inside the integrator.

For each scene (the built-in ``default`` and the paper's three) and backend, one frame of
``apit_whitted`` is rendered in its wavefront form (``loop='wavefront'``: each bounce's
queries are evaluated on their own), with the backend wrapped by :class:`Profiler`, which
evaluates each query's rays first, then times the query alone (``dr.eval`` +
``dr.sync_thread`` around it) and labels it by the integrator's own bounce count: camera
rays (bounce 0), specular rays (reflection / refraction, bounce k >= 1), shadow rays of
bounce k, BSDF samples (MIS). Per kind: rays, milliseconds, Mrays/s and, for the structure
backends, the per-ray means of the walk's counters (frusta, nodes, fragments examined,
triangle tests, loop iterations), taken in a second, untimed pass over the same rays.
The frame's own time (the megakernel, ``loop='symbolic'``, the median of 3 frames after a
warm-up) is recorded beside, as Table 1 measures it.

Configurations: ``mitsuba`` (Embree), ``apit`` (the paper's A-PIT), ``apit_fast (before)``
(method ``fast`` with the direct path and packed records off and no light-centred or
mirror structures: the code before issue 15) and ``apit_fast`` (as shipped).

    .venv/bin/python experiments/frame_profile.py [--film 256] [--fresh]

writes ``reports/frame_profile.json`` after each cell (resumes) and ``reports/frame_profile.md``.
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

from _study import REPORTS, Records, kernel_timed, machine, machine_line  # noqa: E402
from apit_drjit.accel import FastOptions  # noqa: E402
from apit_mitsuba import scenes  # noqa: E402
from apit_mitsuba.intersection import backends as B  # noqa: E402

SCENES = ("default", "paper_bunny", "paper_armadillo", "paper_buddha")
CONFIGS = ("mitsuba", "apit", "apit_fast (before)", "apit_fast")
COUNTERS = ("frusta", "nodes", "fragments", "tests", "iterations")


def make_backend(config: str, resolution: int) -> B.IntersectionBackend:
    if config == "apit_fast (before)":
        # (the fast method as it was before issue 15: no direct path, no packed records, no
        # light structures)
        before = FastOptions(direct=False, packets=False)
        return B.StructureBackend("apit_fast", B._core_build("fast", fast=before),
                                  resolution, None, light_resolution=None)
    return B.make_backend(config, resolution=resolution)


class Profiler(B.IntersectionBackend):
    """Times each query of ``inner`` alone and labels it by the integrator's bounce."""

    def __init__(self, inner, integrator):
        self.inner, self.integ, self.name = inner, integrator, inner.name
        self.calls = []          # (kind, query, rays, ms, kernel_ms, ray, active, light)
        self._bounce_seen = -1
        self.recording = False

    @property
    def evaluated_queries(self):
        return self.inner.evaluated_queries

    @evaluated_queries.setter
    def evaluated_queries(self, value):
        self.inner.evaluated_queries = value

    def prepare(self, scene, parts=None, sensor=None):
        self.inner.prepare(scene, parts, sensor)

    def _bounce(self) -> int:
        return len(getattr(self.integ, "wavefront_sizes", [None])) - 1

    def _timed(self, kind, query, fn, ray, active, light=None):
        ray, active = mi.Ray3f(ray), mi.Bool(active)
        dr.eval(ray.o, ray.d, ray.maxt, active)
        dr.sync_thread()

        def query_once():
            out = fn(ray, active)
            dr.eval(out.t, out.prim_index, out.shape, out.valid) if query == "closest" else dr.eval(out)
            dr.sync_thread()
            return out

        out, ms, kernel_ms = kernel_timed(query_once)
        if self.recording:
            self.calls.append((kind, query, int(dr.count(active)[0]), ms, kernel_ms, ray,
                               active, light))
        return out

    def intersect(self, scene, ray, active, coherent=False):
        k = self._bounce()
        first = k != self._bounce_seen
        self._bounce_seen = k
        kind = (("camera" if k == 0 else f"specular, bounce {k}") if first
                else f"BSDF sample, bounce {k}")
        return self._timed(kind, "closest", lambda r, a: self.inner.intersect(scene, r, a, coherent),
                           ray, active)

    def occluded(self, scene, ray, active, light=None):
        kind = f"shadow, bounce {self._bounce()}"
        return self._timed(kind, "shadow", lambda r, a: self.inner.occluded(scene, r, a, light),
                           ray, active, light)

    @property
    def stats(self):
        return self.inner.stats

    @property
    def build_ms(self):
        return self.inner.build_ms


def counters_of(inner, query, ray, active, light) -> dict:
    """Per-ray means of the walk's counters on the active rays (structure backends)."""
    accel = getattr(inner, "_for_light", None)
    accel = accel(light) if accel else None
    if accel is None or not hasattr(accel, "occluded_counted"):
        return {}
    act = np.array(active, bool)
    if not act.any():
        return {}
    o = np.array(ray.o, np.float32).reshape(3, -1).T[act]
    d = np.array(ray.d, np.float32).reshape(3, -1).T[act]
    t = np.broadcast_to(np.array(ray.maxt, np.float32), act.shape)[act]
    if query == "closest":
        ray_np = mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(*d.T))
        t_np = mi.Float(t)
        cnt = B._merge_hits(inner._routed(ray_np.o, ray_np.d, t_np, lambda a, tm: a.intersect(
            ray_np.o, ray_np.d, tm, counters=True))).counters
    else:
        cnt = accel.occluded_counted(o, d, t)[1]
    return {k: float(np.mean(np.asarray(v))) for k, v in cnt.items()}


def frame_ms(scene, integ, frames=3) -> float:
    img = mi.render(scene, integrator=integ, spp=1, seed=0)
    dr.eval(img)
    dr.sync_thread()
    ts = []
    for f in range(frames):
        t0 = time.perf_counter()
        img = mi.render(scene, integrator=integ, spp=1, seed=f + 1)
        dr.eval(img)
        dr.sync_thread()
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts)


def measure(scene_name, config, film, resolution) -> dict:
    scene = scenes.load_scene(scene_name, film, film)
    settings = {"type": "apit_whitted", "resolution": resolution}
    # The frame as Table 1 times it: the megakernel.
    mega = mi.load_dict({**settings, "backend": "mitsuba" if config == "mitsuba" else "apit"})
    mega.backend = make_backend(config, resolution)
    mega.prepare(scene)
    mega_ms = frame_ms(scene, mega)
    # The wavefront form, each query timed alone.
    integ = mi.load_dict({**settings, "backend": "mitsuba", "loop": "wavefront"})
    inner = make_backend(config, resolution)
    inner.evaluated_queries = True
    prof = Profiler(inner, integ)
    integ.backend = prof
    integ.prepare(scene)
    # Warm-up with the recorded frame's own seed: the same wavefront sizes, so every kernel
    # of the recorded frame is compiled already (a kernel's first launch includes its compile).
    dr.eval(mi.render(scene, integrator=integ, spp=1, seed=1))
    dr.sync_thread()
    prof.recording = True
    t0 = time.perf_counter()
    dr.eval(mi.render(scene, integrator=integ, spp=1, seed=1))
    dr.sync_thread()
    wave_ms = (time.perf_counter() - t0) * 1e3
    prof.recording = False
    kinds = {}
    for kind, query, rays, ms, kernel_ms, ray, active, light in prof.calls:
        k = kinds.setdefault(kind, {"kind": kind, "query": query, "rays": 0, "ms": 0.0,
                                    "kernel_ms": 0.0})
        k["rays"] += rays
        k["ms"] += ms
        k["kernel_ms"] += kernel_ms
        cnt = counters_of(inner, query, ray, active, light)
        for c, v in cnt.items():
            k.setdefault("_cnt", {}).setdefault(c, []).append((v, rays))
    for k in kinds.values():
        k["mrays_s"] = k["rays"] / max(k["kernel_ms"], 1e-9) / 1e3
        for c, vals in k.pop("_cnt", {}).items():
            w = sum(r for _, r in vals)
            k[c] = sum(v * r for v, r in vals) / w if w else 0.0
    return {"scene": scene_name, "config": config, "film": film, "resolution": resolution,
            "frame_ms": mega_ms, "wavefront_ms": wave_ms,
            "queries_ms": sum(k["ms"] for k in kinds.values()),
            "queries_kernel_ms": sum(k["kernel_ms"] for k in kinds.values()),
            "build_ms": inner.build_ms, "kinds": list(kinds.values()),
            "measured_at": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def _overhead_range(recs: Records, config: str = "apit_fast") -> str:
    """The range over ``config``'s ray kinds of wall minus kernel ms, from the records
    (``"not measured"`` without kernel times)."""
    extra = [k["ms"] - k["kernel_ms"] for r in recs.items if r["config"] == config
             for k in r["kinds"] if "kernel_ms" in k]
    if not extra:
        return "not measured"
    return f"{min(extra):.1f}-{max(extra):.1f} ms per ray kind of `{config}` in these records"


def write_markdown(recs: Records, mach: dict, path: Path):
    lines = ["# Frame profile by ray kind", "",
             f"Machine: {machine_line(mach)}. One frame of `apit_whitted` per cell: the frame "
             "time is the megakernel's (`loop='symbolic'`, median of 3 frames after a warm-up, "
             "as Table 1 times it); the per-kind rows come from the wavefront form "
             "(`loop='wavefront'`), each query's rays evaluated first and the query then timed "
             "alone: its kernels' execution time (Dr.Jit's kernel history; Mrays/s and shares "
             "are of it) and its wall time, which adds the query's Python tracing, code "
             f"generation and launch ({_overhead_range(recs)}: what dominates the small "
             "late-bounce sets); counters are per-ray means of the walk's counters over the same rays "
             "(a second, untimed pass). `apit_fast (before)` is method `fast` with the direct "
             "path and packed records off and no light-centred or mirror structures (the code "
             "before issue 15); `apit_fast` is the shipped backend. Generated by "
             "`experiments/frame_profile.py` from `reports/frame_profile.json`.", ""]
    for scene_name in SCENES:
        rows = [r for r in recs.items if r["scene"] == scene_name]
        if not rows:
            continue
        emb = next((r for r in rows if r["config"] == "mitsuba"), None)
        lines += [f"## {scene_name} (film {rows[0]['film']}^2, N = {rows[0]['resolution']}, "
                  f"measured {rows[0]['measured_at']})", "",
                  "| backend | frame ms (megakernel) | / Embree | structure build ms | "
                  "queries ms (wavefront, kernels) | queries ms (wavefront, wall) |",
                  "|---|---:|---:|---:|---:|---:|"]
        for r in rows:
            ratio = f"{r['frame_ms'] / emb['frame_ms']:.2f}" if emb else "-"
            qk = r.get("queries_kernel_ms")
            lines.append(f"| {r['config']} | {r['frame_ms']:.1f} | {ratio} | {r['build_ms']:.0f} | "
                         f"{'-' if qk is None else f'{qk:.1f}'} | {r['queries_ms']:.1f} |")
        lines += ["", "| backend | ray kind | rays | ms (kernels) | ms (wall) | Mrays/s | share "
                  "of queries | / Embree Mrays/s | frusta | nodes | fragments | tests | "
                  "iterations |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in rows:
            total = r.get("queries_kernel_ms", r["queries_ms"])
            for k in r["kinds"]:
                ek = next((x for x in emb["kinds"] if x["kind"] == k["kind"]), None) if emb else None
                rel = f"{k['mrays_s'] / ek['mrays_s']:.2f}" if ek and ek["mrays_s"] else "-"
                cnt = " | ".join(f"{k[c]:.1f}" if c in k else "-" for c in COUNTERS)
                km = k.get("kernel_ms", k["ms"])
                share = km / total * 100 if total else 0
                lines.append(f"| {r['config']} | {k['kind']} | {k['rays']:,} | {km:.2f} | "
                             f"{k['ms']:.2f} | {k['mrays_s']:.2f} | {share:.0f} % | {rel} | "
                             f"{cnt} |")
        lines.append("")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--film", type=int, default=256)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--scenes", nargs="*", default=list(SCENES))
    ap.add_argument("--configs", nargs="*", default=list(CONFIGS))
    ap.add_argument("--fresh", action="store_true")
    args = ap.parse_args(argv)
    recs = Records(REPORTS / "frame_profile.json", ("scene", "config", "film", "resolution"),
                   fresh=args.fresh)
    mach = machine(mi.variant())
    for scene_name in args.scenes:
        for config in args.configs:
            if recs.done(scene=scene_name, config=config, film=args.film,
                         resolution=args.resolution):
                continue
            try:
                rec = measure(scene_name, config, args.film, args.resolution)
            except scenes.MeshNotFoundError as e:
                print(f"skipping {scene_name}: {e}")
                break
            recs.add(rec)
            print(f"{scene_name:16s} {config:20s} frame {rec['frame_ms']:8.1f} ms  "
                  f"queries {rec['queries_ms']:8.1f} ms", flush=True)
            write_markdown(recs, mach, REPORTS / "frame_profile.md")
    write_markdown(recs, mach, REPORTS / "frame_profile.md")


if __name__ == "__main__":
    main()
