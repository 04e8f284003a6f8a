"""Accuracy study: error against run time, the knobs that trade one for the other, hit
agreement, and a side-by-side with Mitsuba's own ``path`` renderer.

Phases (``--phases``, all by default), on the paper's scenes at ``--film`` x ``--film``:

- ``reference``: the ``mitsuba`` backend (Embree) with ``apit_whitted`` at max_depth 8,
  ``--ref-spp`` samples per pixel, seed 999; rendered once and cached in
  ``reports/cache/`` (not committed).
- ``curves``: each backend (every one of the registry but the brute force,
  :func:`_study.study_backends`: ``mitsuba``, ``apit``, ``abuffer``, ``apit_fast`` at N = 128) renders frames of one
  sample per pixel with the same seeds; at 1, 2, 4, ... spp it records wall time (structure
  build + frames, compile excluded and reported apart), relMSE and FLIP against the reference
  (:mod:`apit_mitsuba.comparison.image_metrics`), until ``--max-spp`` or ``--budget`` seconds. Plots:
  ``reports/accuracy/error_vs_time_<scene>.png`` (log-log, one curve per backend) and the
  equal-time crops ``reports/accuracy/equal_time_<scene>.png`` (each backend's image after the
  same wall time, the longest time that every backend reached).
- ``knobs``: every backend at ``--knob-spp`` spp, one knob varied at a time from the default
  (N = 128, max_depth 8, split_depth 0, no cut-off): A-Buffer resolution (structures only),
  max depth, split depth and the paper's cut-off distance (relative to the scene's
  bounding-box diagonal); time per frame against error: ``reports/accuracy/knobs_<scene>.png``
  (one row per backend) and their Pareto front over every backend and setting,
  ``reports/accuracy/knobs_pareto_<scene>.png``.
- ``agreement``: one frame's rays (camera, bounce, shadow; traced by ``mitsuba``) replayed
  through ``apit`` (:mod:`apit_mitsuba.comparison.agreement`): the fraction answered differently, each
  difference classified; ``reports/accuracy/hits_<scene>.png`` marks the pixels where some hit
  differs (from hit signatures, same seed).
- ``path``: Mitsuba's ``path`` integrator (max_depth 8) against ``apit_whitted`` (``mitsuba``
  backend, exact Fresnel, as ``path`` uses), both at ``--path-spp``; the difference
  (``apit compare``) is light transport, not intersection; for contrast, ``apit`` against
  ``mitsuba`` under ``apit_whitted`` with the same seed.

Results go to ``reports/accuracy.json`` as they are measured (a rerun skips what is there;
``--fresh`` starts over) and ``reports/accuracy.md``.

    .venv/bin/python experiments/accuracy.py [--phases curves knobs] [--scenes paper_bunny]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import apit_drjit  # noqa: F401  (first: picks libLLVM)
import apit_mitsuba  # noqa: F401
import drjit as dr
import mitsuba as mi
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _study import REPORTS, Records, machine, machine_line, study_backends  # noqa: E402
from apit_mitsuba.comparison import agreement, image_metrics, images
from apit_mitsuba.intersection import backends  # noqa: E402
from apit_mitsuba.integrator.render import make_integrator  # noqa: E402
from apit_mitsuba.integrator.render import _History, _kernel_info, frame_seed, render_progressive  # noqa
from apit_mitsuba.scenes import PAPER_SCENES, load_scene  # noqa: E402

BACKENDS = study_backends()
_PALETTE = ("tab:blue", "tab:green", "tab:orange", "tab:red", "tab:purple", "tab:brown")
COLORS = {b: _PALETTE[i % len(_PALETTE)] for i, b in enumerate(BACKENDS)}
#: Knobs that only a structure has (the ``mitsuba`` backend has no A-Buffer).
STRUCTURE_KNOBS = ("resolution",)
PHASES = ("reference", "curves", "knobs", "agreement", "path")
KNOBS = {
    "resolution": [32, 64, 128, 256],
    "max_depth": [2, 3, 4, 6, 8, 12],
    "split_depth": [0, 1, 2, 3],
    "cutoff": [0.0, 2.0, 1.0, 0.5, 0.25],     # times the bbox diagonal; 0 = off
}
DEFAULT = {"resolution": 128, "max_depth": 8, "split_depth": 0, "cutoff": 0.0}


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def diagonal(scene) -> float:
    bb = scene.bbox()
    return float(dr.norm(bb.max - bb.min))


# --------------------------------------------------------------------------------------
# reference
# --------------------------------------------------------------------------------------

def reference(scene, name, args, cache: Path) -> np.ndarray:
    path = cache / f"accuracy_ref_{name}_{args.film}_{args.ref_spp}.npy"
    if path.is_file():
        return np.load(path)
    t0 = time.perf_counter()
    integ = make_integrator("mitsuba", max_depth=8)
    per = min(16, args.ref_spp)
    res = render_progressive(scene, integ, args.ref_spp, per, seed=999)
    cache.mkdir(parents=True, exist_ok=True)
    np.save(path, res.image)
    print(f"{name}: reference {args.ref_spp} spp in {time.perf_counter() - t0:.1f} s",
          flush=True)
    return res.image


def errors(img, ref) -> dict:
    r = image_metrics.compare_images(img, ref)
    return {k: r[k] for k in ("relmse", "rmse", "psnr", "flip_mean", "deltae2000_mean")}


# --------------------------------------------------------------------------------------
# curves
# --------------------------------------------------------------------------------------

def frames(scene, integ, seed, max_spp, budget_s, checkpoints, on_point):
    """Render 1-spp frames; call ``on_point(spp, time_s, image, compile_ms)`` at checkpoints.
    Time = structure build + frame wall times, the first frame's compile time removed."""
    builds = getattr(integ.backend, "builds", 0)
    integ.prepare(scene)
    build_ms = float(integ.backend.build_ms) if getattr(integ.backend, "builds", 0) != builds \
        else 0.0
    acc, t_ms, compile_ms = None, build_ms, 0.0
    for f in range(max_spp):
        t0 = time.perf_counter()
        if f == 0:
            with _History() as h:
                img = mi.render(scene, integrator=integ, seed=frame_seed(seed, f), spp=1)
                dr.eval(img)
            compile_ms = _kernel_info(h.history).compile_ms
        else:
            img = mi.render(scene, integrator=integ, seed=frame_seed(seed, f), spp=1)
            dr.eval(img)
        dr.sync_thread()
        dt = (time.perf_counter() - t0) * 1e3
        t_ms += dt - (compile_ms if f == 0 else 0.0)
        arr = np.array(img, np.float64)[:, :, :3]
        acc = arr if acc is None else acc + arr
        spp = f + 1
        last = spp == max_spp or t_ms / 1e3 > budget_s
        if spp in checkpoints or last:
            on_point(spp, t_ms / 1e3, (acc / spp).astype(np.float32), compile_ms, build_ms)
        if last:
            break


def curves(scene, name, args, recs, ref, cache):
    checkpoints = {2 ** k for k in range(20)}
    for b in BACKENDS:
        if recs.done(phase="curves", scene=name, backend=b, setting="default"):
            continue
        integ = make_integrator(b, resolution=128, max_depth=8)
        points = []

        def on_point(spp, t, img, compile_ms, build_ms):
            e = errors(img, ref)
            np.save(cache / f"accuracy_{name}_{b}_{spp}.npy", img)
            points.append({"spp": spp, "time_s": t, **e})
            print(f"  {name} {b}: {spp} spp at {t:.2f} s: relMSE {e['relmse']:.3e}, "
                  f"FLIP {e['flip_mean']:.4f}", flush=True)
            points[-1]["compile_ms"], points[-1]["build_ms"] = compile_ms, build_ms

        frames(scene, integ, 1, args.max_spp, args.budget, checkpoints, on_point)
        recs.add({"phase": "curves", "scene": name, "backend": b, "setting": "default",
                  "points": points, "film": args.film, "ref_spp": args.ref_spp,
                  "compile_ms": points[0]["compile_ms"], "build_ms": points[0]["build_ms"],
                  "machine": recs_machine(recs)})
    plot_curves(name, recs, args, cache)


def plot_curves(name, recs, args, cache):
    plt = _pyplot()
    rows = {b: recs.done(phase="curves", scene=name, backend=b, setting="default")
            for b in BACKENDS}
    rows = {b: r for b, r in rows.items() if r}
    if not rows:
        return
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for ax, key, label in ((axes[0], "relmse", "relMSE"), (axes[1], "flip_mean", "mean FLIP")):
        for b, r in rows.items():
            t = [p["time_s"] for p in r["points"]]
            e = [p[key] for p in r["points"]]
            ax.loglog(t, e, "o-", color=COLORS[b], label=b, ms=3)
            for p in r["points"][::2]:
                ax.annotate(str(p["spp"]), (p["time_s"], p[key]), fontsize=6,
                            textcoords="offset points", xytext=(2, 3))
        ax.set_xlabel("wall time, s (build + frames; compile excluded)")
        ax.set_ylabel(f"{label} against the reference")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    m = next(iter(rows.values()))["machine"]
    fig.suptitle(f"{name}: error against time ({args.film}x{args.film}, 1 spp per frame, labels: "
                 f"spp; reference: mitsuba {args.ref_spp} spp)", fontsize=9)
    fig.supxlabel(f"{m['variant']} on {m['cpu']}, {m['threads']} threads", fontsize=7)
    out = OUT["dir"] / "accuracy"
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / f"error_vs_time_{name}.png", dpi=90)
    plt.close(fig)

    # Equal-time crops: the longest time every backend reached.
    # T: the time by which every backend has an image, but no later than the first backend
    # to stop (each shows its last image within T; a backend that stopped earlier because
    # it reached --max-spp shows its last image).
    T = max(min(r["points"][-1]["time_s"] for r in rows.values()),
            max(r["points"][0]["time_s"] for r in rows.values()))
    fig, axes = plt.subplots(1, len(rows), figsize=(3.3 * len(rows), 3.6),
                             constrained_layout=True)
    h = w = args.film
    crop = (slice(h // 4, 3 * h // 4), slice(w // 4, 3 * w // 4))
    for ax, (b, r) in zip(np.atleast_1d(axes), rows.items()):
        p = ([q for q in r["points"] if q["time_s"] <= T + 1e-9] or r["points"][:1])[-1]
        f = cache / f"accuracy_{name}_{b}_{p['spp']}.npy"
        if f.is_file():
            img = np.load(f)[crop]
            ax.imshow(images.to_srgb8(img))
        ax.set_title(f"{b}: {p['spp']} spp in {p['time_s']:.1f} s\nrelMSE {p['relmse']:.2e}",
                     fontsize=8)
        ax.set_axis_off()
    fig.suptitle(f"{name}: equal time ({T:.1f} s), centre crop", fontsize=9)
    fig.savefig(out / f"equal_time_{name}.png", dpi=90)
    plt.close(fig)


# --------------------------------------------------------------------------------------
# knobs
# --------------------------------------------------------------------------------------

def knobs(scene, name, args, recs, ref, cache):
    diag = diagonal(scene)
    for b in BACKENDS:
        for knob, values in KNOBS.items():
            if b == "mitsuba" and knob in STRUCTURE_KNOBS:
                continue
            for v in values:
                setting = f"{knob}={v}"
                if recs.done(phase="knobs", scene=name, backend=b, setting=setting):
                    continue
                s = dict(DEFAULT)
                s[knob] = v
                integ = make_integrator(b, resolution=s["resolution"],
                                        max_depth=s["max_depth"], split_depth=s["split_depth"],
                                        cutoff=s["cutoff"] * diag)
                res = render_progressive(scene, integ, args.knob_spp + 1, 1, seed=1)
                # frame 0 compiles: the image uses all frames, the time the later ones.
                ms = float(np.median(res.frame_ms[1:]))
                e = errors(res.image, ref)
                recs.add({"phase": "knobs", "scene": name, "backend": b, "setting": setting,
                          "knob": knob, "value": v, "spp": args.knob_spp + 1,
                          "ms_per_frame": ms, "build_ms": res.build_ms,
                          "compile_ms": res.compile_ms, **e, "machine": recs_machine(recs)})
                print(f"  {name} {b} {setting}: {ms:.0f} ms/frame, relMSE {e['relmse']:.3e}, "
                      f"FLIP {e['flip_mean']:.4f}", flush=True)
    plot_knobs(name, recs, args)


def pareto_front(rows, key="relmse"):
    """The rows no other row beats on both time per frame and error (``key``), by time."""
    rows = sorted(rows, key=lambda r: (r["ms_per_frame"], r[key]))
    front, best = [], float("inf")
    for r in rows:
        if r[key] < best:
            front.append(r)
            best = r[key]
    return front


def plot_knobs(name, recs, args):
    plt = _pyplot()
    rows = [r for r in recs.items if r["phase"] == "knobs" and r["scene"] == name]
    if not rows:
        return
    present = [b for b in BACKENDS if any(r["backend"] == b for r in rows)]
    fig, axes = plt.subplots(len(present), 2, figsize=(10, 3.6 * len(present)),
                             constrained_layout=True, squeeze=False)
    marks = {"resolution": "o", "max_depth": "s", "split_depth": "^", "cutoff": "D"}
    for row, b in zip(axes, present):
        for ax, key, label in ((row[0], "relmse", "relMSE"), (row[1], "flip_mean", "mean FLIP")):
            for knob in KNOBS:
                rr = [r for r in rows if r["knob"] == knob and r["backend"] == b]
                if not rr:
                    continue
                ax.plot([r["ms_per_frame"] for r in rr], [r[key] for r in rr],
                        marks[knob] + "-", label=knob, ms=4, alpha=0.8)
                for r in rr:
                    ax.annotate(str(r["value"]), (r["ms_per_frame"], r[key]), fontsize=6,
                                textcoords="offset points", xytext=(3, 2))
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_title(f"`{b}`", fontsize=8)
            ax.set_xlabel("ms per frame (1 spp, median)")
            ax.set_ylabel(f"{label} at {rows[0]['spp']} spp")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
    fig.suptitle(f"{name}: knobs of every backend, one at a time from N=128, max_depth 8, "
                 f"split 0, no cut-off (cut-off in bbox diagonals)", fontsize=9)
    m = rows[0]["machine"]
    fig.supxlabel(machine_line(m), fontsize=7)
    out = OUT["dir"] / "accuracy"
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / f"knobs_{name}.png", dpi=90)
    plt.close(fig)

    # The Pareto front over every backend and setting: the least error for the time.
    fig, ax = plt.subplots(figsize=(6.5, 4.2), constrained_layout=True)
    for b in present:
        rr = [r for r in rows if r["backend"] == b]
        ax.scatter([r["ms_per_frame"] for r in rr], [r["relmse"] for r in rr], s=12,
                   color=COLORS[b], label=b, alpha=0.7)
    front = pareto_front(rows)
    ax.plot([r["ms_per_frame"] for r in front], [r["relmse"] for r in front], "k--", lw=1,
            label="Pareto front")
    for r in front:
        ax.annotate(f"{r['backend']} {r['setting']}", (r["ms_per_frame"], r["relmse"]),
                    fontsize=6, textcoords="offset points", xytext=(3, 2))
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("ms per frame (1 spp, median)")
    ax.set_ylabel(f"relMSE at {rows[0]['spp']} spp")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"{name}: every backend and knob setting", fontsize=9)
    fig.supxlabel(machine_line(m), fontsize=6)
    fig.savefig(out / f"knobs_pareto_{name}.png", dpi=90)
    plt.close(fig)


# --------------------------------------------------------------------------------------
# agreement
# --------------------------------------------------------------------------------------

#: Structures replayed against Embree in the agreement phase.
AGREEMENT_BACKENDS = tuple(b for b in BACKENDS if b != "mitsuba")


def hits(scene, name, args, recs):
    for backend in AGREEMENT_BACKENDS:
        _hits(scene, name, backend, args, recs)


def _hits(scene, name, backend, args, recs):
    if recs.done(phase="agreement", scene=name, backend=backend, setting="N=128"):
        return
    t0 = time.perf_counter()
    rays = agreement.record_rays(scene, "mitsuba", max_depth=8, seed=5)
    r = agreement.hit_agreement(scene, rays, backends.make_backend("mitsuba"),
                                backends.make_backend(backend, resolution=128))
    # Where in the image: hit signatures of one frame, same seed.
    sig = {}
    for b in ("mitsuba", backend):
        res = render_progressive(scene, make_integrator(b, resolution=128, max_depth=8,
                                                        hit_signature=True), 1, 1, seed=5)
        sig[b] = res
    mask = sig[backend].signature != sig["mitsuba"].signature
    base = np.clip(sig["mitsuba"].image, 0, 1) * 0.5
    base[mask] = (1.0, 0.0, 0.0)
    out = OUT["dir"] / "accuracy"
    out.mkdir(parents=True, exist_ok=True)
    images.write_png(out / _hits_png(name, backend), base.astype(np.float32))
    r.update({"phase": "agreement", "scene": name, "backend": backend, "setting": "N=128",
              "film": args.film, "pixels_hits_differ": int(mask.sum()),
              "pixels": int(mask.size), "machine": recs_machine(recs),
              "date": time.strftime("%Y-%m-%d")})
    recs.add(r)
    print(f"  {name} {backend}: {r['differ']} of {r['rays']} rays differ ({r['agreement']:.6f} "
          f"agree); {r['classes']}; {mask.sum()} pixels ({time.perf_counter() - t0:.0f} s)",
          flush=True)


def _hits_png(name, backend) -> str:
    return f"hits_{name}.png" if backend == "apit" else f"hits_{name}_{backend}.png"


# --------------------------------------------------------------------------------------
# path
# --------------------------------------------------------------------------------------

def path_side_by_side(scene, name, args, recs, cache):
    if recs.done(phase="path", scene=name, backend="mitsuba", setting="path"):
        return
    spp = args.path_spp
    out = OUT["dir"] / "accuracy" / f"path_{name}"
    t0 = time.perf_counter()
    path = np.zeros((args.film, args.film, 3))
    per = min(16, spp)
    for f in range(spp // per):
        img = mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": 8}),
                        seed=frame_seed(2, f), spp=per)
        path += np.array(img, np.float64)[:, :, :3]
    path = (path / (spp // per)).astype(np.float32)
    whitted = render_progressive(scene, make_integrator("mitsuba", max_depth=8,
                                                        fresnel="exact"), spp, per, seed=2)
    r = image_metrics.compare_images(whitted.image, path, out_dir=out, label_a="apit_whitted (mitsuba)",
                        label_b="Mitsuba path")
    images.write_png(out / "path.png", path)
    images.write_png(out / "whitted.png", whitted.image)
    brighter = float(np.mean(path.mean(-1) >= whitted.image.mean(-1) - 0.02))
    # For contrast: an intersection difference (apit vs mitsuba, same integrator and seed).
    a = render_progressive(scene, make_integrator("apit", resolution=128, max_depth=8,
                                                  fresnel="exact"), 16, 16, seed=2)
    m = render_progressive(scene, make_integrator("mitsuba", max_depth=8, fresnel="exact"),
                           16, 16, seed=2)
    ri = image_metrics.compare_images(a.image, m.image)
    keys = ("relmse", "rmse", "psnr", "flip_mean", "deltae2000_mean", "deltae2000_p95",
            "differing_fraction")
    recs.add({"phase": "path", "scene": name, "backend": "mitsuba", "setting": "path",
              "spp": spp, "film": args.film,
              "path_vs_whitted": {k: r[k] for k in keys},
              "apit_vs_mitsuba_whitted": {k: ri[k] for k in keys},
              "fraction_path_not_darker": brighter,
              "mean_path": float(path.mean()), "mean_whitted": float(whitted.image.mean()),
              "machine": recs_machine(recs)})
    print(f"  {name}: path vs whitted relMSE {r['relmse']:.3e}, FLIP {r['flip_mean']:.3f}; "
          f"apit vs mitsuba relMSE {ri['relmse']:.2e} ({time.perf_counter() - t0:.0f} s)",
          flush=True)


# --------------------------------------------------------------------------------------

_MACHINE = {}
OUT = {"dir": REPORTS}


def recs_machine(recs):
    return _MACHINE["m"]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--phases", nargs="+", default=list(PHASES), choices=PHASES)
    p.add_argument("--scenes", nargs="+", default=list(PAPER_SCENES))
    p.add_argument("--film", type=int, default=256)
    p.add_argument("--ref-spp", type=int, default=1024)
    p.add_argument("--max-spp", type=int, default=256)
    p.add_argument("--budget", type=float, default=60.0, help="seconds per curve")
    p.add_argument("--knob-spp", type=int, default=8)
    p.add_argument("--path-spp", type=int, default=256)
    p.add_argument("--fresh", action="store_true")
    p.add_argument("--out", default=None, help="reports folder (default: reports/)")
    p.add_argument("--markdown-only", action="store_true",
                   help="rewrite accuracy.md and its discussion from accuracy.json")
    args = p.parse_args(argv)
    if args.out:
        OUT["dir"] = Path(args.out)
    recs = Records(OUT["dir"] / "accuracy.json", ("phase", "scene", "backend", "setting"),
                   fresh=args.fresh)
    _MACHINE["m"] = machine(apit_drjit.mitsuba_variant())
    if args.markdown_only:
        write_markdown(recs.items, args)
        return
    print(machine_line(_MACHINE["m"]), flush=True)
    cache = OUT["dir"] / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    for name in args.scenes:
        scene = load_scene(name, args.film, args.film)
        ref = reference(scene, name, args, cache) if {"reference", "curves", "knobs"} & \
            set(args.phases) else None
        if "curves" in args.phases:
            curves(scene, name, args, recs, ref, cache)
        if "knobs" in args.phases:
            knobs(scene, name, args, recs, ref, cache)
        if "agreement" in args.phases:
            hits(scene, name, args, recs)
        if "path" in args.phases:
            path_side_by_side(scene, name, args, recs, cache)
        write_markdown(recs.items, args)
    write_markdown(recs.items, args)


def _fmt(x, f=".3g"):
    return "-" if x is None else format(x, f)


def write_markdown(items, args):
    if not items:
        return
    m = next((r["machine"] for r in items if "machine" in r), _MACHINE.get("m"))
    dates = sorted({r["machine"]["date"] for r in items if "machine" in r})
    if len(dates) > 1:   # phases measured at different times: give the span
        m = dict(m, date=f"{dates[0]} to {dates[-1]}")
    L = ["# Accuracy: error against run time, knobs, hit agreement, Mitsuba's path", "",
         f"How: `experiments/accuracy.py`. Machine: {machine_line(m)}. Film {args.film} x "
         f"{args.film}. Reference: the `mitsuba` backend (Embree) under `apit_whitted`, "
         f"max_depth 8, {args.ref_spp} spp, seed 999. Metrics: "
         "`apit_mitsuba.comparison.image_metrics` (formulas in `apit compare --help`; relMSE epsilon "
         f"{image_metrics.RELMSE_EPSILON}, FLIP on the clamped sRGB images).", ""]
    # Curves
    L += ["## Error against time", "",
          "Each backend renders 1-spp frames with the same seeds; the points are the "
          "accumulated image at 1, 2, 4, ... spp (labels), against wall time (structure "
          "build + frames; each run's first-frame compile time is excluded and listed). "
          "Because `apit` and `abuffer` find the same hits as Embree, their error at a given "
          "spp equals `mitsuba`'s; the horizontal offset between the curves is the speed "
          "difference.", "",
          "| scene | backend | spp reached | time s | relMSE | FLIP | s per spp | x mitsuba "
          "time per spp | relMSE at 8 spp vs mitsuba's | build ms | compile ms |",
          "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name in PAPER_SCENES:
        rows = {r["backend"]: r for r in items if r["phase"] == "curves" and r["scene"] == name}
        mit = rows.get("mitsuba")
        for b, r in rows.items():
            last = r["points"][-1]
            per = (last["time_s"] - r["build_ms"] / 1e3) / last["spp"]
            ratio = "-"
            if mit:
                ml = mit["points"][-1]
                ratio = f"{per / (ml['time_s'] / ml['spp']):.1f}x"
            e8 = next((p["relmse"] for p in r["points"] if p["spp"] == 8), None)
            m8 = next((p["relmse"] for p in mit["points"] if p["spp"] == 8), None) if mit \
                else None
            same = f"{e8 / m8:.4f}" if (e8 and m8) else "-"
            L.append(f"| {name} | {b} | {last['spp']} | {last['time_s']:.1f} | "
                     f"{last['relmse']:.3e} | {last['flip_mean']:.4f} | {per:.3f} | {ratio} | "
                     f"{same} | {r['build_ms']:.0f} | {r['compile_ms']:.0f} |")
    L.append("")
    for name in PAPER_SCENES:
        if (OUT["dir"] / "accuracy" / f"error_vs_time_{name}.png").is_file():
            L += [f"![error vs time {name}](accuracy/error_vs_time_{name}.png)", "",
                  f"![equal time {name}](accuracy/equal_time_{name}.png)", ""]
    # Knobs
    kn = [r for r in items if r["phase"] == "knobs"]
    if kn:
        L += ["## Knobs: error against time, one knob at a time (every backend)", "",
              f"Each setting renders {kn[0]['spp']} frames of 1 spp (the first compiles; time "
              "is the median of the others). The reference is max_depth 8 without cut-off, "
              "so lower depths and cut-offs show their bias as an error floor. *Pareto*: no "
              "other backend and setting of the scene is both faster and more accurate.", "",
              "| scene | backend | setting | ms per frame | relMSE | FLIP | Pareto |",
              "|---|---|---|---:|---:|---:|---|"]
        for name in PAPER_SCENES:
            rows = [r for r in kn if r["scene"] == name]
            front = {id(r) for r in pareto_front(rows)} if rows else set()
            for r in rows:
                L.append(f"| {r['scene']} | `{r['backend']}` | {r['setting']} | "
                         f"{r['ms_per_frame']:.0f} | {r['relmse']:.3e} | {r['flip_mean']:.4f} | "
                         f"{'yes' if id(r) in front else ''} |")
        L.append("")
        for name in PAPER_SCENES:
            if (OUT["dir"] / "accuracy" / f"knobs_{name}.png").is_file():
                L += [f"![knobs {name}](accuracy/knobs_{name}.png)", ""]
            if (OUT["dir"] / "accuracy" / f"knobs_pareto_{name}.png").is_file():
                L += [f"![knobs Pareto {name}](accuracy/knobs_pareto_{name}.png)", ""]
    # Agreement
    ag = [r for r in items if r["phase"] == "agreement"]
    if ag:
        L += ["## Hit agreement, ray by ray", "",
              "Every ray of one frame (camera, bounce and shadow rays, traced by `mitsuba` at "
              "max_depth 8, 1 spp) replayed through each structure (N = 128); closest-hit rays agree "
              "when they hit the same triangle at the same distance (within 1e-4 of the "
              "scene's diagonal), shadow rays when the answer is the same. Classes: "
              + ", ".join(f"`{c}`" for c in agreement.CLASSES) + " (see "
              "`apit_mitsuba/agreement.py`). Pictures: red where some hit of the pixel's "
              "path differs (hit signatures, same seed). That column comes from two "
              "independent renders, each backend tracing its own paths: there a hit point "
              "that differs by float rounding (the same triangle, Embree's against the "
              "watertight test's arithmetic) can send the next glass or mirror ray elsewhere, "
              "so more pixels differ than replayed rays do; given the same rays, the "
              "answers agree to the counts in the table.", "",
              "| scene | backend | rays | closest | shadow | differ | agreement | classes | pixels "
              "whose hits differ |", "|---|---|---:|---:|---:|---:|---:|---|---:|"]
        for r in ag:
            cl = ", ".join(f"{k} {v}" for k, v in r["classes"].items() if v) or "none"
            L.append(f"| {r['scene']} | `{r['backend']}` | {r['rays']:,} | {r['closest']:,} | {r['shadow']:,} | "
                     f"{r['differ']} | {100 * r['agreement']:.4f} % | {cl} | "
                     f"{r['pixels_hits_differ']} of {r['pixels']:,} |")
        L.append("")
        L.append(" ".join(f"![hits {r['scene']} {r['backend']}](accuracy/{_hits_png(r['scene'], r['backend'])})"
                          for r in ag))
        L.append("")
    # Path
    pa = [r for r in items if r["phase"] == "path"]
    if pa:
        L += ["## Side by side with Mitsuba's `path` integrator", "",
              "Mitsuba's own unidirectional path tracer (`path`, max_depth 8) against "
              "`apit_whitted` (mitsuba backend, exact Fresnel like Mitsuba's dielectric), "
              f"both at {pa[0]['spp']} spp. The difference is light transport: `path` adds "
              "the light that arrives at diffuse surfaces from other diffuse surfaces "
              "(indirect diffuse light, colour bleeding, the soft fill in the shadows), which "
              "Whitted ray tracing leaves out, so `path` is brighter almost everywhere. An "
              "intersection error looks different: isolated pixels (edges, glass silhouettes) "
              "where one sample took another path; the last columns give, for contrast, "
              "`apit` against `mitsuba` under the same integrator and seed (16 spp).", "",
              "| scene | relMSE path vs Whitted | FLIP | mean dE2000 | pixels where path is not "
              "darker | mean path / Whitted | relMSE apit vs mitsuba | FLIP apit vs mitsuba |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for r in pa:
            a, b = r["path_vs_whitted"], r["apit_vs_mitsuba_whitted"]
            L.append(f"| {r['scene']} | {a['relmse']:.3e} | {a['flip_mean']:.4f} | "
                     f"{a['deltae2000_mean']:.2f} | {100 * r['fraction_path_not_darker']:.1f} % | "
                     f"{r['mean_path']:.4f} / {r['mean_whitted']:.4f} | {b['relmse']:.2e} | "
                     f"{b['flip_mean']:.5f} |")
        L.append("")
        for r in pa:
            L += [f"![path vs whitted {r['scene']}](accuracy/path_{r['scene']}/strip.png)", "",
                  f"![error map {r['scene']}](accuracy/path_{r['scene']}/error_map.png)", ""]
    text = discussion(items, m)
    (OUT["dir"] / "accuracy_discussion.md").write_text(text)
    L += [text.rstrip(), ""]
    (OUT["dir"] / "accuracy.md").write_text("\n".join(L) + "\n")


#: A run the discussion quotes that is no longer in ``accuracy.json`` (git history of
#: ``reports/accuracy.json``), with its date.
CURVES_HISTORY = ("(Quoted from the first run of this phase, 2026-12-13, before the walk's "
                  "flat loop: `apit` 9.3x / 15.0x / 19.8x and `abuffer` 8.4x / 69.6x / 45.5x "
                  "Embree's time per sample on the bunny / Armadillo / Buddha.)")


def _per_spp(r):
    last = r["points"][-1]
    return (last["time_s"] - r["build_ms"] / 1e3) / last["spp"]


def _list(xs, f):
    return " / ".join(format(x, f) for x in xs)


def discussion(items, m) -> str:
    """The discussion of the run in ``items`` (``accuracy.json``): every number computed
    here from those records, for every backend and scene present."""
    scenes = [n for n in PAPER_SCENES if any(r["scene"] == n for r in items)]
    L = ["## Discussion", "",
         f"Generated by `experiments/accuracy.py` from `reports/accuracy.json` "
         f"({machine_line(m)}): a rerun rewrites every number below.", ""]
    # --- Error against time ---
    cv = [r for r in items if r["phase"] == "curves"]
    if cv:
        ratios, per = [], {}
        for n in scenes:
            rows = {r["backend"]: r for r in cv if r["scene"] == n}
            mit = rows.get("mitsuba")
            if not mit:
                continue
            m8 = next((p["relmse"] for p in mit["points"] if p["spp"] == 8), None)
            for b, r in rows.items():
                if b == "mitsuba":
                    continue
                e8 = next((p["relmse"] for p in r["points"] if p["spp"] == 8), None)
                if e8 and m8:
                    ratios.append(e8 / m8)
                per.setdefault(b, []).append((n, _per_spp(r) / _per_spp(mit)))
        text = "**Error against time.** "
        if ratios:
            same = max(abs(x - 1) for x in ratios) <= 1e-2
            text += (f"At 8 spp the custom backends' relMSE is {min(ratios):.4f}-"
                     f"{max(ratios):.4f} times `mitsuba`'s"
                     + (": the structures find the same hits, so the curves are one line "
                        "shifted right by the time per sample. " if same else
                        ": more than 1 % apart somewhere, so the backends' images differ "
                        "beyond the few pixels of `scenes.md`. "))
        if per:
            text += "Time per sample over Embree's: " + "; ".join(
                f"`{b}` " + ", ".join(f"{x:.1f}x ({n.replace('paper_', '')})" for n, x in v)
                for b, v in per.items()) + ". "
        L += [text + CURVES_HISTORY, ""]
    # --- Knobs ---
    kn = [r for r in items if r["phase"] == "knobs"]
    if kn:
        L += [f"**The knobs** ({kn[0]['spp']} frames of 1 spp, each knob varied alone; ms "
              "per frame, relMSE against the max_depth-8 reference):", ""]
        for n, b in [(n, b) for n in scenes for b in BACKENDS]:
            k = {(r["knob"], r["value"]): r for r in kn if r["scene"] == n and r["backend"] == b}
            if not k:
                continue
            short = f"{n.replace('paper_', '')} `{b}`"
            res = sorted((v, r) for (kk, v), r in k.items() if kk == "resolution")
            if res:
                errs = {r["relmse"] for _, r in res}
                best = min(res, key=lambda x: x[1]["ms_per_frame"])
                L.append(f"- {short}, *A-Buffer resolution* N = {_list([v for v, _ in res], 'd')}: "
                         f"{_list([r['ms_per_frame'] for _, r in res], '.0f')} ms, fastest at "
                         f"N = {best[0]}; the error "
                         + ("is the same at every N (the structure is exact)" if len(errs) == 1
                            else f"varies ({min(errs):.3e}-{max(errs):.3e})") + ".")
            dep = sorted((v, r) for (kk, v), r in k.items() if kk == "max_depth")
            if dep:
                ref8 = next((r for v, r in dep if v == 8), None)
                same = [v for v, r in dep if ref8 and r["relmse"] == ref8["relmse"]]
                L.append(f"- {short}, *max_depth* {_list([v for v, _ in dep], 'd')}: "
                         f"{_list([r['ms_per_frame'] for _, r in dep], '.0f')} ms, relMSE "
                         f"{_list([r['relmse'] for _, r in dep], '.2e')}, FLIP "
                         f"{_list([r['flip_mean'] for _, r in dep], '.3f')}"
                         + (f"; the same image as depth 8 from depth {min(same)} on" if same and
                            min(same) < 8 else "") + ".")
            spl = sorted((v, r) for (kk, v), r in k.items() if kk == "split_depth")
            if spl and spl[0][0] == 0:
                base = spl[0][1]
                eq = [(v, r["relmse"] * r["ms_per_frame"] / base["ms_per_frame"]) for v, r in spl]
                better = [v for v, x in eq[1:] if x < base["relmse"]]
                L.append(f"- {short}, *split_depth* K = {_list([v for v, _ in spl], 'd')}: "
                         f"{_list([r['ms_per_frame'] for _, r in spl], '.0f')} ms; at equal time "
                         f"(relMSE x time ratio) {_list([x for _, x in eq], '.2e')}: "
                         + (f"pays at K = {', '.join(map(str, better))}" if better
                            else "never better than K = 0") + ".")
            cut = sorted((v, r) for (kk, v), r in k.items() if kk == "cutoff")
            if cut and cut[0][0] == 0.0:
                base = cut[0][1]
                same = [v for v, r in cut[1:] if r["relmse"] == base["relmse"]]
                worse = [(v, r) for v, r in cut[1:] if r["relmse"] != base["relmse"]]
                txt = (f"- {short}, *cut-off* (scene diagonals) "
                       f"{_list([v for v, _ in cut[1:]], 'g')}: "
                       f"{_list([r['ms_per_frame'] for _, r in cut[1:]], '.0f')} ms against "
                       f"{base['ms_per_frame']:.0f} without; ")
                if same:
                    txt += f"the image unchanged at {', '.join(f'{v:g}' for v in same)}"
                if worse:
                    txt += ("; " if same else "") + "changed at " + ", ".join(
                        f"{v:g} (relMSE {r['relmse']:.2g}, time "
                        f"{100 * (r['ms_per_frame'] / base['ms_per_frame'] - 1):+.0f} %)"
                        for v, r in worse)
                L.append(txt + ".")
        for n in scenes:
            front = pareto_front([r for r in kn if r["scene"] == n])
            if front:
                L.append(f"- {n.replace('paper_', '')}, *Pareto front* over every backend and "
                         "setting (faster to more accurate): " + ", ".join(
                             f"`{r['backend']}` {r['setting']} ({r['ms_per_frame']:.0f} ms, "
                             f"{r['relmse']:.2e})" for r in front) + ".")
        L.append("")
    return "\n".join(L)


if __name__ == "__main__":
    main()
