"""Megakernel against wavefront: ``apit_whitted``'s bounce loop in its three forms.

Forms: ``symbolic`` (the megakernel: every bounce in one kernel, finished lanes idle in
their packet) and ``wavefront`` (one bounce at a time, finished paths compacted away with
``dr.compress``: :mod:`apit_mitsuba.integrator.wavefront`).
Every form with every backend in one process and one run, so that the ratios compare.

Per scene, backend and form: the wall time of one frame (``mi.render``, one sample per
pixel, ``max_depth`` 8; median of ``--repeats`` timed frames after an untimed warm-up
frame, which compiles; the structure is built before and not timed), the live paths at
each bounce (the wavefront forms), and the largest absolute difference of the frame
against the megakernel's with the same seed (0 where the forms agree bit for bit).
Results: ``reports/bench_wavefront.json`` (written as measured; a rerun skips what is
there, ``--fresh`` starts over) and ``reports/bench_wavefront.md``.

    .venv/bin/python experiments/bench_wavefront.py [--film 256] [--scenes ...]
"""
from __future__ import annotations

import argparse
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

BACKENDS = ("mitsuba", "apit", "apit_fast")
#: The forms of the bounce loop compared (``apit_whitted``'s ``loop`` parameter).
FORMS = ("symbolic", "wavefront")
SCENES = ("default", "paper_bunny", "paper_buddha", "env_materials", "cornell")


def _frame(scene, integ, seed):
    dr.sync_thread()
    t0 = time.perf_counter()
    img = mi.render(scene, integrator=integ, spp=1, seed=seed)
    dr.eval(img)
    dr.sync_thread()
    return (time.perf_counter() - t0) * 1e3, np.array(img)


def run(scene_name: str, backend: str, args) -> list:
    """Records of every form for one scene and backend (one scene object)."""
    scene = load_scene(scene_name, args.film, args.film)
    out, ref = [], None
    for form in FORMS:
        integ = mi.load_dict({"type": "apit_whitted", "backend": backend, "loop": form,
                              "resolution": args.resolution, "max_depth": 8})
        integ.prepare(scene)
        _frame(scene, integ, 0)                      # compiles
        times, img = [], None
        for k in range(args.repeats):
            ms, img = _frame(scene, integ, 1)
            times.append(ms)
        if ref is None:
            ref = img
        rec = dict(scene=scene_name, backend=backend, form=form, film=args.film,
                   resolution=None if backend == "mitsuba" else args.resolution,
                   frame_ms=statistics.median(times), frame_ms_min=min(times),
                   live_paths=list(integ.wavefront_sizes) if form == "wavefront" else [],
                   max_abs_diff=float(np.abs(img - ref).max()),
                   mean=float(img.mean()), date=time.strftime("%Y-%m-%d"))
        print(f"{scene_name:14s} {backend:9s} {form:15s} {rec['frame_ms']:8.1f} ms/frame  "
              f"max|diff| {rec['max_abs_diff']:.3g}  live paths {rec['live_paths']}", flush=True)
        out.append(rec)
    return out


def markdown(rec: Records, meta: dict) -> str:
    dates = ", ".join(sorted({r["date"] for r in rec.items}))
    out = ["# Megakernel against wavefront", "",
           f"{machine_line(meta)}; records dated {dates}. Produced by "
           "`experiments/bench_wavefront.py`; raw records in `bench_wavefront.json`. "
           + " ".join(__doc__.split("\n\n")[1:3]).replace("\n", " "), "",
           "| scene | backend | symbolic ms | wavefront ms | wavefront / symbolic "
           "| live paths per bounce | max abs diff vs symbolic |",
           "|---|---|---:|---:|---:|---|---:|"]
    groups = {}
    for r in rec.items:
        groups.setdefault((r["scene"], r["backend"]), {})[r["form"]] = r
    for (scene, backend), g in sorted(groups.items(), key=lambda kv: (
            SCENES.index(kv[0][0]) if kv[0][0] in SCENES else 99, BACKENDS.index(kv[0][1]))):
        if len(g) < len(FORMS):
            continue
        s, w = g["symbolic"], g["wavefront"]
        out.append(f"| {scene} | {backend} | {s['frame_ms']:.0f} | {w['frame_ms']:.0f} | "
                   f"{w['frame_ms'] / s['frame_ms']:.2f} | "
                   f"{', '.join(f'{n:,}' for n in w['live_paths'])} | "
                   f"{w['max_abs_diff']:.3g} |")
    out += ["", "Ratios below 1 mean the wavefront form is faster. "] + summary(groups)
    return "\n".join(out)


def summary(groups) -> list:
    """One computed sentence per backend: the range of the wavefront's ratios."""
    lines = []
    for backend in BACKENDS:
        rows = [g for (s, b), g in groups.items() if b == backend and len(g) == len(FORMS)]
        if not rows:
            continue
        w = [g["wavefront"]["frame_ms"] / g["symbolic"]["frame_ms"] for g in rows]
        same = sum(g["wavefront"]["max_abs_diff"] == 0 for g in rows)
        lines.append(f"- `{backend}`: wavefront / megakernel {min(w):.2f}-{max(w):.2f} over "
                     f"{len(rows)} scenes; the frames equal the megakernel's bit for bit in "
                     f"{same} of {len(rows)}.")
    return lines + [""]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--film", type=int, default=256)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scenes", nargs="+", default=list(SCENES))
    ap.add_argument("--backends", nargs="+", default=list(BACKENDS))
    ap.add_argument("--fresh", action="store_true")
    ap.add_argument("--out", default=str(REPORTS / "bench_wavefront.json"),
                    help="records (the .md is written beside it)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    rec = Records(out, ("scene", "backend", "form"), fresh=args.fresh)
    meta = machine(mi.variant())
    try:
        for scene in args.scenes:
            for b in args.backends:
                if not rec.done(scene=scene, backend=b, form="wavefront"):
                    for r in run(scene, b, args):
                        rec.add(r)
    finally:
        out.with_suffix(".md").write_text(markdown(rec, meta) + "\n")


if __name__ == "__main__":
    main()
