"""The paper's three scenes rendered by all three backends, and how far the images agree.

For each scene (``scenes/*.xml``) and backend (``mitsuba``, ``abuffer``, ``apit``; the last two
at A-Buffer resolution ``--resolution``), one render of ``--spp`` samples per pixel at 512 x 512
with the same seed, ``apit_whitted`` at max_depth 8, with the per-sample hit signature (a hash
of every hit's shape and triangle, every shadow answer and every branch choice of the path).
Against the ``mitsuba`` image it reports:

- ``differing_fraction``: pixels whose value differs beyond ``1e-4 + 1e-3 |ref|`` in a channel;
- ``hits_differ_fraction``: pixels where some sample's hit signature differs (a hit differs);
- ``rounding_pixels``: pixels that differ although every hit agreed, by float rounding
  between Embree's and the watertight test's hit points, grown along glass paths;
- ``unexplained_pixels``: pixels that differ by more than ``1e-4 + 1e-2 |ref|`` although every
  hit agreed (must be 0: such a pixel would be a shading bug, not an intersection difference).

Writes ``reports/scenes/<scene>_<backend>.png`` (sRGB, clipped), the difference maps
``reports/scenes/diff_<scene>_<backend>.png`` (grey: |difference| scaled to its maximum; red:
differing pixels), ``reports/scenes.json`` (saved after each render; a rerun resumes) and
``reports/scenes.md``.

    .venv/bin/python experiments/paper_scenes.py [--spp 4] [--resolution 128]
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
from apit_mitsuba.comparison import image_metrics, images  # noqa: E402
from apit_mitsuba.integrator.render import make_integrator  # noqa: E402
from apit_mitsuba.integrator.render import render_progressive  # noqa: E402
from apit_mitsuba.scenes import PAPER_SCENES, load_scene  # noqa: E402

BACKENDS = ("mitsuba", "abuffer", "apit", "apit_fast")
UNEXPLAINED_RTOL = 1e-2
DESCRIPTION = {
    "paper_bunny": "Stanford Bunny (4,968 triangles) in Fresnel glass between two perfect "
                   "mirrors, three checkerboard-textured walls and a plain front wall, a "
                   "closed box, one point light.",
    "paper_armadillo": "Armadillo (69,188 triangles), opaque diffuse, a perfect mirror on its "
                       "right, a checkerboard floor, open to the (black) sky, one point light.",
    "paper_buddha": "Happy Buddha (100,000 triangles) in Fresnel glass, a perfect mirror on its "
                    "right, four opaque walls of different colours (the side behind the "
                    "camera open), one point light.",
}


def run_one(scene, name, backend, args):
    integ = make_integrator(backend, resolution=args.resolution, max_depth=args.max_depth,
                            hit_signature=True)
    return render_progressive(scene, integ, args.spp, 1, seed=args.seed)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", nargs="+", default=list(PAPER_SCENES))
    p.add_argument("--spp", type=int, default=4)
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--max-depth", type=int, default=8)
    p.add_argument("--film", type=int, default=512)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--out", default=None)
    p.add_argument("--fresh", action="store_true")
    p.add_argument("--tag", default="", help="suffix of the output names (scenes_<tag>.json, "
                   "scenes_<tag>/, scenes_<tag>.md), e.g. cuda for the GPU run")
    args = p.parse_args(argv)
    out = Path(args.out) if args.out else REPORTS
    stem = f"scenes_{args.tag}" if args.tag else "scenes"
    recs = Records(out / f"{stem}.json", ("scene", "backend"), fresh=args.fresh)
    m = machine(apit_drjit.mitsuba_variant())
    print(machine_line(m), flush=True)
    for name in args.scenes:
        if all(recs.done(scene=name, backend=b) for b in BACKENDS) and \
                (out / stem / f"{name}_mitsuba.png").is_file():
            print(f"{name}: already rendered", flush=True)
            continue
        scene = load_scene(name, args.film, args.film)
        ref = None
        for b in BACKENDS:
            t0 = time.perf_counter()
            res = run_one(scene, name, b, args)
            images.write_png(out / stem / f"{name}_{b}.png", res.image)
            if b == "mitsuba":
                ref = res
                cmp = {"differing_fraction": 0.0, "differing_pixels": 0}
                hits = np.zeros(res.image.shape[:2], bool)
            else:
                cmp = image_metrics.compare_images(res.image, ref.image, perceptual=False)
                hits = res.signature != ref.signature
                images.write_png(out / stem / f"diff_{name}_{b}.png",
                                 image_metrics.difference_image(res.image, ref.image))
            differ = image_metrics.differing_mask(res.image, ref.image)
            # Rounding (Embree's and the watertight test's hit points differ by ~1e-7)
            # grows along long glass paths through many tiny triangles: where all hits
            # agree, a difference beyond 1e-4 + 1e-2 |ref| would be a shading bug.
            beyond = image_metrics.differing_mask(res.image, ref.image, rtol=UNEXPLAINED_RTOL)
            rec = {"scene": name, "backend": b, "resolution": None if b == "mitsuba" else
                   args.resolution, "spp": args.spp, "seed": args.seed, "film": args.film,
                   "max_depth": args.max_depth, "variant": m["variant"],
                   "differing_pixels": int(differ.sum()),
                   "differing_fraction": float(differ.mean()),
                   "hits_differ_pixels": int(hits.sum()),
                   "hits_differ_fraction": float(hits.mean()),
                   "unexplained_pixels": int((beyond & ~hits).sum()),
                   "rounding_pixels": int((differ & ~hits).sum()),
                   "max_abs_diff_where_hits_agree": float(
                       np.abs(res.image - ref.image)[~hits].max()) if (~hits).any() else 0.0,
                   "finite": bool(np.isfinite(res.image).all()),
                   "mean_radiance": float(res.image.mean()), "machine": m,
                   "render_ms": res.render_ms}
            recs.add(rec)
            print(f"{name} {b}: {rec['differing_pixels']} differing pixels "
                  f"({rec['differing_fraction']:.2e}), hits differ in {rec['hits_differ_pixels']}, "
                  f"unexplained {rec['unexplained_pixels']} ({time.perf_counter() - t0:.1f} s)",
                  flush=True)
        write_markdown(out, recs.items, stem)
    write_markdown(out, recs.items, stem)


def write_markdown(out: Path, items: list, stem: str = "scenes"):
    if not items:
        return
    m = items[0]["machine"]
    r0 = items[0]
    lines = [f"# The paper's scenes, rendered by every backend ({m['variant']})", "",
             f"What: each scene of `scenes/` rendered at {r0['film']} x {r0['film']}, "
             f"{r0['spp']} samples per pixel, seed {r0['seed']}, `apit_whitted` max_depth "
             f"{r0['max_depth']}, by `mitsuba` (Embree), `abuffer` and `apit` (A-Buffer "
             f"resolution {next((r['resolution'] for r in items if r['resolution']), '-')}). "
             f"How: `experiments/paper_scenes.py`. Machine: {machine_line(m)}.", "",
             "A pixel *differs* when a channel differs from the `mitsuba` image by more than "
             "1e-4 + 1e-3 |ref|. A pixel's *hits differ* when some sample's hit signature "
             "(shape and triangle of every hit, every shadow answer, every branch choice) "
             "differs. *Same hits* pixels differ although every hit of every sample "
             "agreed on its triangle: the hit points of Embree's and the watertight triangle "
             "test differ by float rounding (~1e-7), which long specular paths (glass "
             "between two mirrors) amplify until the path lands elsewhere on the same large "
             "wall triangle, e.g. across a checker edge; *beyond 1 %* counts those that "
             "differ by more than 1e-4 + 1e-2 |ref|. That these are rounding and not "
             "intersection errors is shown ray by ray in the accuracy report (every ray of a "
             "frame replayed through both: the hit-agreement table), and by `apit` and "
             "`abuffer` (one triangle test, two structures) giving identical images. "
             "Difference maps: grey is |difference| scaled to its maximum, red marks "
             "differing pixels.", ""]
    for name in PAPER_SCENES:
        rows = [r for r in items if r["scene"] == name]
        if not rows:
            continue
        lines += [f"## {name}", "", DESCRIPTION.get(name, ""), "",
                  " ".join(f"![{name} {r['backend']}]({stem}/{name}_{r['backend']}.png)"
                           for r in rows), "",
                  "| backend | differing pixels | fraction | hits differ (pixels) | "
                  "same hits | beyond 1 % | max diff where hits agree | finite |",
                  "|---|---:|---:|---:|---:|---:|---:|---|"]
        for r in rows:
            lines.append(f"| {r['backend']} | {r['differing_pixels']} | "
                         f"{r['differing_fraction']:.2e} | {r['hits_differ_pixels']} | "
                         f"{r.get('rounding_pixels', '-')} | {r['unexplained_pixels']} | {r['max_abs_diff_where_hits_agree']:.1e} "
                         f"| {r['finite']} |")
        diffs = [r for r in rows if r["backend"] != "mitsuba"]
        if diffs:
            lines += ["", " ".join(f"![difference {name} {r['backend']}]"
                                   f"({stem}/diff_{name}_{r['backend']}.png)" for r in diffs)]
        lines.append("")
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
