"""Traced against frozen frames: what Python tracing costs a frame, per backend.

Per scene (the built-in ``default`` and the paper's three, ``--film`` pixels square, one
sample per pixel, ``apit_whitted`` with max_depth 8 as Table 1 renders it) and backend
(``mitsuba``: Embree; ``apit_fast`` at N = ``--resolution``), interleaved in rounds: each
round renders one traced frame (``mi.render``, as Table 1 times a frame: Python tracing,
kernel launch, kernels) and one frozen frame (:class:`apit_mitsuba.integrator.frozen.
FrozenFrames`: the frame recorded once by ``dr.freeze`` and replayed) of each backend, every
frame with its own seed, synchronised with ``dr.sync_thread()``. Before the rounds, each
form renders ``--warmup`` untimed frames (the first compiles; a frozen frame records on its
first two calls). Per cell: the median of the traced frames' wall times and of their
kernels' execution time (Dr.Jit's kernel history: wall minus kernels is tracing, code
generation and launch; Python's cycle collector runs before every timed frame, untimed),
the median of the replayed frames (frames that recorded again are
counted apart, never timed as replays), and whether a replayed frame equals the traced
frame of the same seed bit for bit. Ratios are against Embree's frame of the same form in
the same run. ``reports/bench_frozen.json`` (one record per scene, written as measured; a
rerun skips what is there, ``--fresh`` starts over) and ``reports/bench_frozen.md``.
Never asserts a timing.

    .venv/bin/python experiments/bench_frozen.py [--scenes paper_armadillo ...] [--rounds 7]
"""
from __future__ import annotations

import argparse
import gc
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
from apit_mitsuba.integrator.frozen import FrozenFrames  # noqa: E402

SCENES = ("default", "paper_bunny", "paper_armadillo", "paper_buddha")
BACKENDS = ("mitsuba", "apit_fast")


def _timed(fn):
    """``(image, wall ms, kernel execution ms)`` of one frame, Python's cycle collector
    run before it (untimed): a frozen call defers collection (``FrozenFrames``), and the
    garbage of one form's frame would otherwise be paid by the next frame of the other."""
    gc.collect()
    dr.sync_thread()

    def frame():
        img = fn()
        dr.eval(img)
        dr.sync_thread()
        return img

    return kernel_timed(frame)


def measure(name, args) -> dict:
    scene = scenes.load_scene(name, args.film, args.film)
    integs = {b: mi.load_dict({"type": "apit_whitted", "backend": b, "max_depth": 8,
                               "resolution": args.resolution}) for b in BACKENDS}
    frozen = {}
    for b, integ in integs.items():
        integ.prepare(scene)
        frozen[b] = FrozenFrames(integ)
    seed = iter(range(1000, 100000))

    def traced(b, s):
        return lambda: mi.render(scene, integrator=integs[b], seed=s, spp=1)

    for b in BACKENDS:
        for _ in range(args.warmup):
            _timed(traced(b, next(seed)))
            _timed(lambda: frozen[b](scene, next(seed)))
    cells = {b: {"traced_ms": [], "traced_kernel_ms": [], "replay_ms": [], "recorded_ms": [],
                 "equal": True} for b in BACKENDS}
    for r in range(args.rounds):
        for b in BACKENDS:
            c = cells[b]
            s = next(seed)
            img_t, wall, kern = _timed(traced(b, s))
            c["traced_ms"].append(wall)
            c["traced_kernel_ms"].append(kern)
            img_f, wall_f, _ = _timed(lambda: frozen[b](scene, s))
            (c["recorded_ms"] if frozen[b].recorded else c["replay_ms"]).append(wall_f)
            if not frozen[b].recorded:
                c["equal"] &= bool(np.array_equal(np.asarray(img_t), np.asarray(img_f)))
        print(f"{name} round {r + 1}/{args.rounds}: " + ", ".join(
            f"{b} traced {cells[b]['traced_ms'][-1]:.1f} ms, frozen "
            f"{(cells[b]['replay_ms'] or cells[b]['recorded_ms'])[-1]:.1f} ms" for b in BACKENDS),
            flush=True)
    out = {}
    for b, c in cells.items():
        med = (lambda xs: statistics.median(xs) if xs else None)
        out[b] = dict(traced_ms=med(c["traced_ms"]), traced_kernel_ms=med(c["traced_kernel_ms"]),
                      replay_ms=med(c["replay_ms"]), replays=len(c["replay_ms"]),
                      recorded_again=len(c["recorded_ms"]), recordings=frozen[b].recordings,
                      replay_equals_traced=c["equal"], raw=c)
    return dict(scene=name, film=args.film, resolution=args.resolution, rounds=args.rounds,
                cells=out, date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))


def _f(x, fmt="{:.1f}"):
    return "-" if x is None else fmt.format(x)


def markdown(rec: Records, meta: dict) -> str:
    L = ["# Traced and frozen frames", "",
         f"{machine_line(meta)}. Produced by `experiments/bench_frozen.py`; raw records in "
         "`bench_frozen.json`. " + " ".join(__doc__.split("\n\n")[1].split()), "",
         "| scene | backend | traced frame ms | its kernels ms | tracing and launch ms | "
         "frozen frame ms (replay) | replays / recorded again | replay = traced image | "
         "traced / Embree traced | frozen / Embree frozen |",
         "|---|---|---:|---:|---:|---:|---:|---|---:|---:|"]
    for r in rec.items:
        ref = r["cells"]["mitsuba"]
        for b, c in r["cells"].items():
            rt = c["traced_ms"] / ref["traced_ms"]
            rf = (c["replay_ms"] / ref["replay_ms"]
                  if c["replay_ms"] is not None and ref["replay_ms"] is not None else None)
            L.append(f"| {r['scene']} ({r['film']}^2, N = {r['resolution']}, {r['date']}) | {b} | "
                     f"{_f(c['traced_ms'])} | {_f(c['traced_kernel_ms'])} | "
                     f"{_f(c['traced_ms'] - c['traced_kernel_ms'])} | {_f(c['replay_ms'])} | "
                     f"{c['replays']} / {c['recorded_again']} | "
                     f"{'yes' if c['replay_equals_traced'] else 'NO'} | {rt:.2f} | "
                     f"{_f(rf, '{:.2f}')} |")
    L += ["", "Tracing and launch = the traced frame's wall time minus its kernels' execution "
          "time (Python tracing of the integrator and the structure's queries, code generation "
          "and cache lookup, kernel launch). A frozen frame still plans the scene and checks the "
          "structure's key in Python before the replay (`FrozenFrames.__call__`).", ""]
    return "\n".join(L) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES))
    ap.add_argument("--film", type=int, default=512)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--fresh", action="store_true")
    args = ap.parse_args(argv)
    rec = Records(REPORTS / "bench_frozen.json", ("scene", "film", "resolution"),
                  fresh=args.fresh)
    meta = machine(mi.variant())
    measure_scenes(rec, args.scenes, lambda name: measure(name, args),
                   lambda: (REPORTS / "bench_frozen.md").write_text(markdown(rec, meta)),
                   film=args.film, resolution=args.resolution)


if __name__ == "__main__":
    main()
