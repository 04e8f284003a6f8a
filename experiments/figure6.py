"""The paper's Figure 6: per-pixel complexity of the A-Buffer and the A-PIT on each scene.

The measure is the paper's: frusta visited plus fragments examined, summed over every ray of
the pixel's path (camera ray, every bounce and every shadow ray), from the walk's per-ray
counters (``apit_whitted`` with ``complexity=true``; one sample per pixel at 512 x 512, the
same seed for both methods, max_depth 8). For each scene and resolution the two methods share
one colour scale (linear, from 0 to the larger of their 99.5th percentiles; brighter values
are clipped), drawn with its colour bar.

Writes ``reports/figure6/<scene>_N<res>.png`` (A-Buffer | A-PIT side by side),
``reports/figure6/raw/<scene>_<method>_N<res>.npz`` (the per-pixel counts; not committed),
``reports/figure6.json`` (per scene, method and resolution: mean, median, 99th percentile and
max of the measure; saved after each render, a rerun resumes) and ``reports/figure6.md``.

    .venv/bin/python experiments/figure6.py [--resolutions 64 128 256]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import apit_drjit  # noqa: F401  (first: picks libLLVM)
import apit_mitsuba  # noqa: F401
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _study import REPORTS, Records, machine, machine_line  # noqa: E402
from apit_mitsuba.integrator.render import make_integrator  # noqa: E402
from apit_mitsuba.integrator.render import render_progressive  # noqa: E402
from apit_mitsuba.scenes import PAPER_SCENES, load_scene  # noqa: E402

METHODS = {"abuffer": "A-Buffer", "apit": "A-PIT"}


def complexity(scene, backend, resolution, seed, max_depth):
    integ = make_integrator(backend, resolution=resolution, max_depth=max_depth,
                            complexity=True)
    res = render_progressive(scene, integ, 1, 1, seed=seed)
    return res.complexity.astype(np.float64), res.stats


def plot(path: Path, title: str, maps: dict, vmax: float, machine_text: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(maps), figsize=(4.2 * len(maps) + 0.8, 4.4),
                             constrained_layout=True)
    for ax, (label, img) in zip(np.atleast_1d(axes), maps.items()):
        im = ax.imshow(img, cmap="inferno", vmin=0, vmax=vmax, interpolation="nearest")
        ax.set_title(f"{label}: mean {img.mean():.0f}, p99 {np.percentile(img, 99):.0f}",
                     fontsize=9)
        ax.set_axis_off()
    cb = fig.colorbar(im, ax=axes, shrink=0.85)
    cb.set_label("frusta + fragments per pixel (whole path)", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.supxlabel(machine_text, fontsize=6)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", nargs="+", default=list(PAPER_SCENES))
    p.add_argument("--resolutions", nargs="+", type=int, default=[64, 128, 256])
    p.add_argument("--film", type=int, default=512)
    p.add_argument("--max-depth", type=int, default=8)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--out", default=None)
    p.add_argument("--fresh", action="store_true")
    args = p.parse_args(argv)
    out = Path(args.out) if args.out else REPORTS
    raw = out / "figure6" / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    recs = Records(out / "figure6.json", ("scene", "method", "resolution"), fresh=args.fresh)
    m = machine(apit_drjit.mitsuba_variant())
    print(machine_line(m), flush=True)
    for name in args.scenes:
        scene = None
        for n in args.resolutions:
            maps = {}
            for b in METHODS:
                f = raw / f"{name}_{b}_N{n}.npz"
                if recs.done(scene=name, method=b, resolution=n) and f.is_file():
                    maps[b] = np.load(f)["c"]
                    continue
                if scene is None:
                    scene = load_scene(name, args.film, args.film)
                t0 = time.perf_counter()
                c, stats = complexity(scene, b, n, args.seed, args.max_depth)
                np.savez_compressed(f, c=c.astype(np.float32))
                maps[b] = c
                rec = {"scene": name, "method": b, "resolution": n, "film": args.film,
                       "spp": 1, "seed": args.seed, "max_depth": args.max_depth,
                       "mean": float(c.mean()), "median": float(np.median(c)),
                       "p99": float(np.percentile(c, 99)), "max": float(c.max()),
                       "tree_max_height": stats.get("max_height"),
                       "tree_mean_height": stats.get("mean_height"),
                       "fragments": stats.get("fragments"), "variant": m["variant"],
                       "machine": m}
                recs.add(rec)
                print(f"{name} {b} N={n}: mean {rec['mean']:.0f}, p99 {rec['p99']:.0f} "
                      f"({time.perf_counter() - t0:.1f} s)", flush=True)
            vmax = max(np.percentile(v, 99.5) for v in maps.values())
            plot(out / "figure6" / f"{name}_N{n}.png",
                 f"{name}, A-Buffer resolution {n}: per-pixel complexity (shared scale)",
                 {METHODS[k]: v for k, v in maps.items()}, vmax,
                 f"apit_whitted max_depth {args.max_depth}, 1 spp, {args.film}x{args.film}, "
                 f"seed {args.seed}; {m['variant']} on {m['cpu']} (counts are "
                 f"machine-independent)")
        write_markdown(out, recs.items, args)
    write_markdown(out, recs.items, args)


def write_markdown(out: Path, items: list, args):
    if not items:
        return
    m = items[0]["machine"]
    lines = ["# Figure 6: per-pixel complexity, A-Buffer against A-PIT", "",
             "What: the paper's measure, frusta visited plus fragments examined, summed over "
             "every ray of the pixel's path (camera ray, bounces, shadow rays), from the walk's "
             f"per-ray counters; one sample per pixel at {items[0]['film']} x "
             f"{items[0]['film']}, the same seed for both methods, max_depth "
             f"{items[0]['max_depth']}. Each picture shares one linear colour scale between its "
             "two panels (0 to the larger 99.5th percentile, brighter clipped). How: "
             f"`experiments/figure6.py`. Machine: {machine_line(m)} (the counts do not depend "
             "on the machine).", "",
             "| scene | N | A-Buffer mean | A-PIT mean | mean ratio | A-Buffer p99 | A-PIT p99 "
             "| p99 ratio | A-PIT tree height max / mean |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name in PAPER_SCENES:
        for n in (64, 128, 256):
            a = next((r for r in items if (r["scene"], r["method"], r["resolution"]) ==
                      (name, "abuffer", n)), None)
            b = next((r for r in items if (r["scene"], r["method"], r["resolution"]) ==
                      (name, "apit", n)), None)
            if not (a and b):
                continue
            lines.append(f"| {name} | {n} | {a['mean']:.0f} | {b['mean']:.0f} | "
                         f"{a['mean'] / b['mean']:.2f}x | {a['p99']:.0f} | {b['p99']:.0f} | "
                         f"{a['p99'] / b['p99']:.2f}x | {b['tree_max_height']} / "
                         f"{b['tree_mean_height']:.2f} |")
    lines.append("")
    for name in PAPER_SCENES:
        for n in (64, 128, 256):
            if (out / "figure6" / f"{name}_N{n}.png").is_file():
                lines += [f"![{name} N={n}](figure6/{name}_N{n}.png)", ""]
    (out / "figure6.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
