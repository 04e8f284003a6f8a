"""Dynamic scenes: a moving camera through a static scene, and a deforming mesh.

The A-PIT structures are centred on the observer, so a camera that moves needs a new
structure every frame even when the geometry is static, where Embree's BVH is built once;
a mesh that deforms needs a rebuild for every backend. Two scenarios, every backend in one
process and one run:

* ``camera``: the paper's Happy Buddha scene (``scenes/happy_buddha.xml``), the camera on a
  path of ``--frames`` positions (a quarter orbit around the statue at the original camera's
  distance and height, looking at the original target). Per frame: the sensor's
  ``to_world`` is updated through ``mi.traverse``, then one frame is rendered.
* ``mesh``: the paper's Armadillo scene (``scenes/armadillo.xml``); per frame the Armadillo's
  vertices are bent (each vertex moved along x by ``0.08 sin(2 pi k / frames) (y - y0)^2``
  in mesh units), written through ``mi.traverse(scene)["armadillo.vertex_positions"]`` and
  ``params.update()`` (which also rebuilds Mitsuba's own BVH, for every backend alike).

A frame is one ``mi.render`` at ``--film`` square pixels, one sample per pixel,
``apit_whitted`` with ``max_depth`` 8. Per frame and backend the record holds the wall time
of the scene update (``params.update``), of the structure's rebuild (``prepare``; zero for
``mitsuba``, whose BVH is rebuilt inside the update), and of the render proper; the first
frame of each backend compiles and is excluded from the medians. Results:
``reports/bench_dynamic.json`` (one record per scenario and backend, written as measured; a
rerun skips those already there, ``--fresh`` starts over) and ``reports/bench_dynamic.md``.

Each rebuild is also broken down by the structures it made (:func:`structure_builds`, from
the backend's ``stats``): the observer's, and ``apit_fast``'s light structures, directional
light buffers, mirror images and orthographic camera buffer, each with how many were built
and their build time; a light structure that did not move is kept, not rebuilt.

    .venv/bin/python experiments/bench_dynamic.py [camera|mesh|both] [--frames 30]
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import apit_drjit  # noqa: F401  (first: libLLVM)
import apit_mitsuba  # noqa: F401
import drjit as dr
import mitsuba as mi
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _study import REPORTS, Records, machine, machine_line  # noqa: E402
from apit_mitsuba.scenes import load_scene  # noqa: E402

BACKENDS = ("mitsuba", "abuffer", "apit", "apit_fast")
SCENES = {"camera": "paper_buddha", "mesh": "paper_armadillo"}


def camera_path(k: int, frames: int):
    """The sensor's to_world at frame k: a quarter orbit around the Buddha scene's target."""
    target = np.array([0.0, -0.35, -1.0])
    origin0 = np.array([0.0, -0.05, 0.95])
    r = origin0 - target
    a = (k / max(frames - 1, 1) - 0.5) * math.pi / 2 * 0.35
    rot = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    origin = target + rot @ r
    return mi.ScalarTransform4f().look_at(origin=origin.tolist(), target=target.tolist(),
                                          up=[0, 1, 0])


def run_backend(scenario: str, backend: str, args) -> dict:
    scene = load_scene(SCENES[scenario], args.film, args.film)
    integ = mi.load_dict({"type": "apit_whitted", "backend": backend,
                          "resolution": args.resolution, "max_depth": 8})
    params = mi.traverse(scene)
    sensor_params = mi.traverse(scene.sensors()[0])
    key = "armadillo.vertex_positions"
    v0 = np.array(params[key]).reshape(-1, 3) if scenario == "mesh" else None
    y0 = float(v0[:, 1].min()) if v0 is not None else 0.0
    update_ms, build_ms, render_ms, frame_ms = [], [], [], []
    parts = []   # per frame: {kind: (structures rebuilt, ms)}
    for k in range(args.frames + 1):
        t0 = time.perf_counter()
        if scenario == "camera":
            sensor_params["to_world"] = camera_path(k, args.frames)
            sensor_params.update()
        else:
            v = v0.copy()
            v[:, 0] += 0.08 * math.sin(2 * math.pi * k / args.frames) * (v[:, 1] - y0) ** 2
            params[key] = mi.Float(v.ravel().astype(np.float32))
            params.update()
        dr.eval()
        dr.sync_thread()
        t1 = time.perf_counter()
        builds = getattr(integ.backend, "builds", 0)
        integ.prepare(scene)
        t2 = time.perf_counter()
        rebuilt = getattr(integ.backend, "builds", 0) != builds
        img = mi.render(scene, integrator=integ, spp=1, seed=k)
        dr.eval(img)
        dr.sync_thread()
        t3 = time.perf_counter()
        update_ms.append((t1 - t0) * 1e3)
        build_ms.append((t2 - t1) * 1e3 if rebuilt else 0.0)
        parts.append(structure_builds(integ.backend) if rebuilt else {})
        render_ms.append((t3 - t2) * 1e3)
        frame_ms.append((t3 - t0) * 1e3)
        print(f"{scenario:6s} {backend:9s} frame {k:3d}/{args.frames}: update {update_ms[-1]:7.1f} "
              f"rebuild {build_ms[-1]:7.1f} render {render_ms[-1]:8.1f} ms", flush=True)
    med = lambda xs: statistics.median(xs[1:])  # noqa: E731  (frame 0 compiles)
    return dict(scenario=scenario, scene=SCENES[scenario], backend=backend, frames=args.frames,
                film=args.film, resolution=None if backend == "mitsuba" else args.resolution,
                update_ms=med(update_ms), rebuild_ms=med(build_ms), render_ms=med(render_ms),
                frame_ms=med(frame_ms), frame_ms_min=min(frame_ms[1:]),
                frame_ms_max=max(frame_ms[1:]), first_frame_ms=frame_ms[0],
                rebuilds=sum(b > 0 for b in build_ms[1:]), date=time.strftime("%Y-%m-%d"),
                structures=_structure_medians(parts[1:]))


#: The kinds of structure a backend's rebuild makes, in the order the report lists them
#: (``StructureBackend.stats``: the observer's, and ``apit_fast``'s extra centres).
KINDS = ("observer", "lights", "directional_lights", "mirror_images", "camera_buffer")


def structure_builds(backend) -> dict:
    """``{kind: (structures built, ms)}`` of the backend's last rebuild, from its stats
    (a light structure kept from before reports 0 ms and is not counted)."""
    st = getattr(backend, "stats", {}) or {}
    if not st:
        return {}
    out = {"observer": (1, float(st.get("observer_build_ms", backend.build_ms)))}
    for kind in KINDS[1:]:
        items = st.get(kind) or []
        items = [items] if isinstance(items, dict) else items
        built = [float(i["build_ms"]) for i in items if float(i["build_ms"]) > 0]
        if built:
            out[kind] = (len(built), sum(built))
    return out


def _structure_medians(frames) -> dict:
    """Per kind, the median over the rebuilt frames of the structures built and their ms."""
    frames = [f for f in frames if f]
    out = {}
    for kind in KINDS:
        got = [f.get(kind, (0, 0.0)) for f in frames]
        if any(n for n, _ in got):
            out[kind] = {"built": statistics.median(n for n, _ in got),
                         "ms": statistics.median(ms for _, ms in got)}
    return out


def markdown(rec: Records, meta: dict) -> str:
    out = ["# Dynamic scenes: moving camera, deforming mesh", "",
           f"{machine_line(meta)}; records dated {', '.join(sorted({r['date'] for r in rec.items}))}. "
           "Produced by `experiments/bench_dynamic.py`; raw records in `bench_dynamic.json`. "
           + " ".join(__doc__.split("\n\n")[1:4]).replace("\n", " "), ""]
    for scenario in ("camera", "mesh"):
        rows = [r for r in rec.items if r["scenario"] == scenario]
        if not rows:
            continue
        r0 = rows[0]
        out += [f"## {scenario}: {r0['scene']}, {r0['frames']} frames, {r0['film']}^2 pixels, "
                f"N = {next((r['resolution'] for r in rows if r['resolution']), '')}", "",
                "| backend | ms per frame (median) | min - max | scene update | rebuild | render | "
                "rebuild share | rebuilds | x mitsuba |",
                "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        emb = next((r["frame_ms"] for r in rows if r["backend"] == "mitsuba"), None)
        for r in sorted(rows, key=lambda r: BACKENDS.index(r["backend"])):
            share = r["rebuild_ms"] / r["frame_ms"] if r["frame_ms"] else 0
            out.append(f"| {r['backend']} | {r['frame_ms']:.0f} | {r['frame_ms_min']:.0f} - "
                       f"{r['frame_ms_max']:.0f} | {r['update_ms']:.1f} | {r['rebuild_ms']:.1f} | "
                       f"{r['render_ms']:.0f} | {share:.0%} | {r['rebuilds']} | "
                       f"{r['frame_ms'] / emb:.2f} |" if emb else "|")
        out.append("")
        with_parts = [r for r in rows if r.get("structures")]
        if with_parts:
            out += [f"What each rebuild built ({scenario}): per kind of structure, the median "
                    "over the frames of how many were built and their build time in ms "
                    "(from the backend's `stats`; the rebuild column above is their sum plus "
                    "the backend's own bookkeeping).", "",
                    "| backend | " + " | ".join(k.replace("_", " ") for k in KINDS) + " |",
                    "|---|" + "---:|" * len(KINDS)]
            for r in sorted(with_parts, key=lambda r: BACKENDS.index(r["backend"])):
                cells = []
                for k in KINDS:
                    c = r["structures"].get(k)
                    cells.append(f"{c['built']:g} x, {c['ms']:.0f} ms" if c else "-")
                out.append(f"| {r['backend']} | " + " | ".join(cells) + " |")
            out.append("")
    out += verdict(rec.items)
    return "\n".join(out)


def verdict(items) -> list:
    """The paragraph the study asks for, computed from the records: per scenario, what a
    frame of the fastest observer-centred structure costs against Embree's, and how much of
    it the rebuild is."""
    lines = []
    for scenario, what in (("camera", "a moving camera in a static scene"),
                           ("mesh", "a deforming mesh seen from a fixed camera")):
        rows = {r["backend"]: r for r in items if r["scenario"] == scenario}
        emb = rows.get("mitsuba")
        ours = [r for b, r in rows.items() if b != "mitsuba"]
        if not emb or not ours:
            continue
        best = min(ours, key=lambda r: r["frame_ms"])
        trace_only = best["render_ms"] / emb["render_ms"]
        lines.append(
            f"- **{what}** ({best['scene']}): the fastest observer-centred structure is "
            f"`{best['backend']}` at {best['frame_ms']:.0f} ms per frame against Embree's "
            f"{emb['frame_ms']:.0f} ms ({best['frame_ms'] / emb['frame_ms']:.1f}x); its rebuild "
            f"is {best['rebuild_ms']:.0f} ms, {best['rebuild_ms'] / best['frame_ms']:.0%} of its "
            f"frame, and its tracing alone is {trace_only:.1f}x Embree's. "
            + ("Embree's BVH is built once, so every frame of ours pays a build Embree does not."
               if scenario == "camera" else
               f"Here every backend pays a rebuild (Embree's inside the scene update, "
               f"{emb['update_ms']:.0f} ms), so the gap is {best['frame_ms'] / emb['frame_ms']:.1f}x "
               f"instead of the {trace_only:.1f}x of tracing alone."))
    if not lines:
        return []
    faster = [r for r in items if r["backend"] != "mitsuba" and any(
        e["scenario"] == r["scenario"] and e["backend"] == "mitsuba" and r["frame_ms"] < e["frame_ms"]
        for e in items)]
    head = ("In this run no A-PIT structure is faster than Embree in either scenario"
            if not faster else "In this run " + ", ".join(
                f"`{r['backend']}` ({r['scenario']})" for r in faster) + " beat Embree")
    return ["## For which use the observer-centred structure pays", "",
            f"Computed from the records above (same run). {head}; the structure can only pay where its "
            "trace time per frame beats the BVH's and its build is amortised: a camera that "
            "stays put (one build, many frames: `reports/table1.md`'s per-frame ratios are "
            "then the whole cost) or geometry that changes while the observer does not "
            "(both rebuild; ours is centred on an observer that did not move).", ""] + lines + [""]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenario", nargs="?", default="both", choices=("camera", "mesh", "both"))
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--film", type=int, default=256)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--backends", nargs="+", default=list(BACKENDS))
    ap.add_argument("--fresh", action="store_true")
    args = ap.parse_args(argv)
    rec = Records(REPORTS / "bench_dynamic.json", ("scenario", "backend"), fresh=args.fresh)
    meta = machine(mi.variant())
    try:
        for scenario in (("camera", "mesh") if args.scenario == "both" else (args.scenario,)):
            for b in args.backends:
                if not rec.done(scenario=scenario, backend=b):
                    rec.add(run_backend(scenario, b, args))
    finally:
        (REPORTS / "bench_dynamic.md").write_text(markdown(rec, meta) + "\n")


if __name__ == "__main__":
    main()
