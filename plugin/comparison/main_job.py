"""The main job: the built-in default scene rendered with every backend, and a report.

``apit main`` (or ``python experiments/main_job.py``) renders the ``default`` scene (a closed
box with checkerboard-textured walls, a mirror, a glass icosphere, a diffuse cube and a point
light; generated in code, no data needed) with the ``mitsuba`` (Embree), ``apit``,
``apit_fast`` and ``abuffer`` backends, same seed and samples, then writes

- ``reports/main_job/<backend>.{exr,png,json}`` (see :func:`.cli.render_to_files`),
- ``reports/main_job/diff_<backend>.png`` (difference from ``mitsuba``; red = differing pixel),
- ``reports/main_job.json`` (everything in the tables) and ``reports/main_job.md``,
- ``reports/compare_main_job.md`` (+ ``reports/compare_main_job/<backend>/``): every metric of
  :mod:`.image_metrics` for each custom backend against ``mitsuba``, error maps and strips
  (one comparison per pair: the tables of both reports come from it),

and at the end assembles the whole report (:mod:`.report`): ``reports/index.html`` and
``reports/README.md``, from every section measured so far.

Every pixel in which a custom backend differs from ``mitsuba`` is explained from its rays
(:func:`.agreement.explain_differing_pixels`: the rays of its samples replayed through both
backends, each differing ray classified); the report counts the classes found, and
``apit main`` exits with status 1 when any differing pixel is left unexplained.

It also measures what trace-time specialisation leaves out: the kernel's operation count on
the ``default`` and the all-diffuse ``diffuse`` scene, against the full kernel.
"""
from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path


import mitsuba as mi

from . import agreement, image_metrics, images
from apit_mitsuba import scenes
from apit_mitsuba.integrator.render import make_integrator, render_to_files
from apit_mitsuba.integrator.render import full_kernel_ops, render_progressive

BACKEND_ORDER = ("mitsuba", "apit", "apit_fast", "abuffer")

#: The issue's bound on the fraction of pixels in which a custom backend may differ from
#: ``mitsuba`` (ties at shared edges); the report says whether it is met. Whatever the
#: fraction, a differing pixel that its rays do not explain makes the backend broken.
MAX_DIFFERING_FRACTION = 1e-4


def _kernel_rows(resolution: int, film, backend: str = "apit") -> list[dict]:
    rows = []
    for name in ("default", "diffuse"):
        sc = scenes.load_scene(name, *film)
        integ = make_integrator(backend, resolution)
        res = render_progressive(sc, integ, spp=1)
        full = full_kernel_ops(sc, integ)
        rows.append({"scene": name, "backend": backend, "left_out": res.left_out,
                     "ops": res.kernel.ops, "ops_full": full.ops,
                     "saved": 1.0 - res.kernel.ops / full.ops if full.ops else None})
    return rows


def run(out_dir="reports", spp: int = 32, resolution: int = 128, film=(256, 256),
        max_depth: int = 8, split_depth: int = 2, seed: int = 0, progress: bool = True,
        backends=BACKEND_ORDER) -> dict:
    """Run the main job; returns what ``reports/main_job.json`` holds. ``backends`` starts
    with the reference (``mitsuba``); ``broken`` lists the others that differ from it in a
    pixel its rays do not explain."""
    t_start = time.perf_counter()
    load_start = os.getloadavg()[0]
    date = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    out_dir = Path(out_dir)
    img_dir = out_dir / "main_job"
    img_dir.mkdir(parents=True, exist_ok=True)

    sc = scenes.load_scene("default", *film)
    runs = {}
    for backend in backends:
        info = render_to_files("default", img_dir / f"{backend}.exr", backend=backend,
                               resolution=resolution, spp=spp, max_depth=max_depth, seed=seed,
                               split_depth=split_depth, film=film, compare_full_kernel=False,
                               progress=progress,
                               loaded_scene=sc)
        runs[backend] = info
        if progress:
            print(f"  {backend:8s} build {info['build_ms']:8.1f} ms  compile "
                  f"{info['compile_ms']:8.1f} ms  {info['ms_per_frame']:8.1f} ms/frame")

    reference, custom = backends[0], list(backends[1:])
    ref = runs[reference].pop("_image")
    comparisons = []
    for backend in custom:
        img = runs[backend].pop("_image")
        cmp = image_metrics.compare_images(img, ref, out_dir=out_dir / "compare_main_job" / backend,
                                           label_a=backend, label_b=reference)
        cmp["a"], cmp["b"] = str(img_dir / f"{backend}.exr"), str(img_dir / f"{reference}.exr")
        comparisons.append(cmp)
        runs[backend]["vs_mitsuba"] = image_metrics.to_json(
            {k: v for k, v in cmp.items() if k != "files"})
        images.write_png(img_dir / f"diff_{backend}.png", image_metrics.difference_image(img, ref))
        t0 = time.perf_counter()
        runs[backend]["explanation"] = agreement.explain_differing_pixels(
            sc, image_metrics.differing_mask(img, ref), backend, reference, frames=spp,
            seed=seed, spp_per_frame=1, max_depth=max_depth, split_depth=split_depth,
            resolution=resolution)
        runs[backend]["explanation"]["seconds"] = time.perf_counter() - t0
        if progress:
            e = runs[backend]["explanation"]
            print(f"  {backend:8s} {e['pixels']} differing pixels: {e['explained_pixels']} "
                  f"explained by their rays, {e['unexplained_pixels']} unexplained")

    kernel_rows = _kernel_rows(resolution, film)
    failed = [b for b in custom
              if runs[b]["vs_mitsuba"]["differing_fraction"] > MAX_DIFFERING_FRACTION]
    broken = [b for b in custom if runs[b]["explanation"]["unexplained_pixels"]]
    total_s = time.perf_counter() - t_start
    report = {
        "scene": "default", "film": list(film), "spp": spp, "resolution": resolution,
        "max_depth": max_depth, "split_depth": split_depth, "seed": seed,
        "variant": mi.variant(),
        "machine": {"cpu": platform.processor() or platform.machine(),
                    "cores": os.cpu_count(), "python": platform.python_version(),
                    "date": date, "load_average_1min": [load_start, os.getloadavg()[0]]},
        "runs": runs, "kernels": kernel_rows, "total_s": total_s,
        "max_differing_fraction": MAX_DIFFERING_FRACTION, "agreement_failed": failed,
        "broken": broken,
    }
    (out_dir / "main_job.json").write_text(json.dumps(report, indent=2) + "\n")
    (out_dir / "main_job.md").write_text(_markdown(report))
    _compare_section(out_dir, comparisons)
    from .report import build_report

    built = build_report(out_dir)
    report["report"] = {k: built[k] for k in ("html", "markdown", "sections", "missing_files")}
    if progress:
        print(f"main job: {total_s:.1f} s; report in {out_dir / 'main_job.md'}, all "
              f"sections in {built['html']}")
    if failed:
        print(f"main job: {', '.join(failed)} differ from mitsuba in more than "
              f"{MAX_DIFFERING_FRACTION:g} of the pixels (see the report)")
    if broken:
        print(f"main job: {', '.join(broken)} differ from {reference} in pixels that their "
              f"rays do not explain: that backend is broken (see the report)")
    return report


def _compare_section(out_dir: Path, results: list[dict]) -> None:
    """``reports/compare_main_job.md``: the custom backends against ``mitsuba`` with every
    metric of :mod:`.image_metrics`, error maps and A/B/difference strips."""
    image_metrics.write_markdown(
        results, out_dir / "compare_main_job.md",
        title="Main job: the custom backends against `mitsuba` (Embree), every metric",
        intro="The main job's renders (`reports/main_job/*.exr`, same seed and samples; "
              "settings in `reports/main_job.json`) compared by `apit compare` with the "
              "`mitsuba` render as the reference.")


def _fmt(x, nd=1):
    return "-" if x is None else f"{x:.{nd}f}"


def _explanation_lines(r: dict) -> list[str]:
    """The section on why pixels differ: only what this run's replay found."""
    runs = {b: i for b, i in r["runs"].items() if "explanation" in i}
    lines = ["## Why the pixels differ (computed by this run)", "",
             "For each custom backend, every differing pixel's rays were replayed "
             "(`agreement.explain_differing_pixels`): the rays of all its samples "
             f"({r['spp']} frames of 1 spp, the same seeds as the render) on `mitsuba`'s path "
             "through both backends, then, for a pixel none of whose rays differ, on the "
             "backend's own path, and last the two paths compared ray by ray. Each ray the "
             "two answer differently is classified from geometry alone (t tolerance 1e-4 of "
             "the scene's diagonal); a pixel is explained when every class it shows is one "
             "where either answer is right.", "",
             "| backend | differing pixels | explained | unexplained | pixels per class "
             "| differing rays per class | rays replayed | replay s |",
             "|---|---|---|---|---|---|---|---|"]
    seen = set()
    for b, info in runs.items():
        e = info["explanation"]
        pc = {c: n for c, n in e["pixel_classes"].items() if n}
        rc = {c: n for c, n in e["ray_classes"].items() if n}
        seen |= set(pc) | set(rc)
        fmt = lambda d: ", ".join(f"`{c}` {n}" for c, n in d.items()) or "none"  # noqa: E731
        lines.append(f"| `{b}` | {e['pixels']} | {e['explained_pixels']} | "
                     f"{e['unexplained_pixels']} | {fmt(pc)} | {fmt(rc)} | "
                     f"{e['rays_replayed']} | {_fmt(e.get('seconds'))} |")
    pixels = [(b, x) for b, info in runs.items() for x in info["explanation"]["examples"]]
    if pixels:
        lines += ["", "Where (the first examples the replay kept, per backend): pixel (x, y), "
                  "frame, class" + (" (for `rounding_flip`, the class of the pair of nearly "
                                    "equal rays)" if any("sub" in x for _, x in pixels) else "")
                  + ", the ray:", ""]
        for b, x in pixels:
            what = (f"{x['kind']} ray of `{x['path']}`'s path" if x.get("path") != "both" else
                    f"batch {x['batch']} of the two paths"
                    + (f" ({x['kind']} ray)" if "kind" in x else "")
                    + (f": {x['why']}" if "why" in x else ""))
            lines.append(f"- `{b}` ({x['pixel'][0]}, {x['pixel'][1]}), frame {x['frame']}: "
                         f"`{x['class']}`" + (f" / `{x['sub']}`" if "sub" in x else "")
                         + f", {what}")
    if seen:
        lines += ["", "Classes found:", ""]
        lines += [f"- `{c}`: {agreement.CLASS_TEXT[c]}" for c in agreement.PIXEL_CLASSES
                  if c in seen]
    broken = r.get("broken") or []
    lines += ["", ("**Unexplained differences** for " + ", ".join(f"`{b}`" for b in broken)
                   + ": `apit main` exits with status 1." if broken else
                   "Every differing pixel is explained by its rays."), ""]
    return lines


def _load_text(m: dict) -> str:
    """The machine's 1-minute load average at the start and end of the run, and what it
    means for the times (measured, not assumed idle)."""
    load = m.get("load_average_1min")
    if not load:
        return ""
    text = f"; 1-minute load average {load[0]:.1f} at the start, {load[1]:.1f} at the end"
    if max(load) > m["cores"]:
        text += (f" (above the {m['cores']} cores: other processes shared them, so every time "
                 "below is longer than on an idle machine)")
    return text


def _markdown(r: dict) -> str:
    w, h = r["film"]
    runs = r["runs"]
    lines = [
        "# Main job: accumulative Whitted ray tracing on the built-in default scene",
        "",
        f"Written by `apit main` on {r['machine'].get('date', '?')} in {r['total_s']:.1f} s on "
        f"{r['machine']['cores']} CPU cores ({r['machine']['cpu']}), Mitsuba variant "
        f"`{r['variant']}`" + _load_text(r["machine"]) + ".",
        "",
        f"Scene `default` (generated in code, `plugin/scenes/`): a closed box with "
        f"checkerboard-textured diffuse walls, a mirror in the back-right corner, a glass "
        f"icosphere (1,280 triangles, Schlick Fresnel, eta 1.5), a diffuse cube, one point "
        f"light. Film {w}x{h}, box filter; {r['spp']} samples per pixel rendered as "
        f"{r['spp']} frames of 1 spp, the same seed ({r['seed']}) for every backend; "
        f"max_depth {r['max_depth']}; both branches (reflection and refraction) taken at the "
        f"first {r['split_depth']} vertices, one sampled after that (split_depth, the paper's "
        f"option); A-Buffer resolution {r['resolution']} pixels per cube face, centred on the "
        f"camera.",
        "",
        ("**Agreement with Embree: NOT MET** for " + ", ".join(f"`{b}`" for b in
                                                             r["agreement_failed"]) +
         f": more than {r['max_differing_fraction']:g} of the pixels differ."
         if r["agreement_failed"] else
         f"Agreement with Embree: met (at most {r['max_differing_fraction']:g} of the pixels "
         f"differ for every custom backend)."),
        "",
        "## Time and difference from the `mitsuba` (Embree) backend",
        "",
        "| backend | build ms | compile ms | ms per frame (1 spp) | render ms (all frames) "
        "| kernel ops | differing pixels | max abs diff |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for b, info in runs.items():
        cmp = info.get("vs_mitsuba")
        diff = ("reference" if cmp is None else
                f"{cmp['differing_pixels']} / {cmp['pixels']} ({cmp['differing_fraction']:.2e})")
        lines.append(
            f"| `{b}` | {_fmt(info['build_ms'])} | {_fmt(info['compile_ms'])} | "
            f"{_fmt(info['ms_per_frame'])} | {_fmt(info['render_ms'], 0)} | "
            f"{info['kernel']['ops']} | {diff} | "
            f"{'-' if cmp is None else format(cmp['max_abs_diff'], '.2e')} |")
    lines += [
        "",
        "How measured: wall clock after `dr.sync_thread()`. *build*: the structure build "
        "(Mitsuba builds Embree's BVH while loading the scene, not counted). *compile*: Dr.Jit "
        "code generation + LLVM compilation of the first frame's kernels from "
        "`dr.kernel_history()` (near 0 when Dr.Jit's kernel cache already held them). *ms per "
        "frame*: mean of frames 2..n. A pixel *differs* when a channel differs by more than "
        f"{image_metrics.TOLERANCE:g} + {image_metrics.RTOL:g} x the reference value "
        "(`image_metrics.differing_mask`).",
        "",
        *_explanation_lines(r),
        "## Images",
        "",
        "| " + " | ".join(f"`{b}`" for b in runs) + " |",
        "|" + "---|" * len(runs),
        "| " + " | ".join(f"![{b}](main_job/{b}.png)" for b in runs) + " |",
        "| difference from mitsuba: | " + " | ".join(
            f"![diff {b}](main_job/diff_{b}.png)" for b in list(runs)[1:]) + " |",
        "",
        "Difference images: grey = |difference| scaled to the largest one, red = differing pixel.",
        "",
        "## What the kernel leaves out",
        "",
        "The integrator inspects the scene before tracing and compiles only what it uses; "
        "`specialize=false` traces the full kernel. Operation counts are Dr.Jit's for the "
        "render kernel (backend `apit`, split_depth 0).",
        "",
        "| scene | left out | kernel ops | full kernel ops | saved |",
        "|---|---|---|---|---|",
    ]
    for k in r["kernels"]:
        lines.append(f"| `{k['scene']}` | {'; '.join(k['left_out']) or 'nothing'} | {k['ops']} "
                     f"| {k['ops_full']} | "
                     f"{_fmt(None if k['saved'] is None else 100 * k['saved'])} % |")
    structures = [(name, runs.get(name, {}).get("structure", {}))
                  for name in BACKEND_ORDER if name != "mitsuba"]
    if any(s for _, s in structures):
        lines += [
            "",
            "## Structures",
            "",
            "| backend | triangles | fragments | nodes | max tree height | bytes |",
            "|---|---|---|---|---|---|",
        ]
        for name, s in structures:
            if s:
                lines.append(f"| `{name}` | {s.get('triangles')} | {s.get('fragments')} | "
                             f"{s.get('nodes')} | {s.get('max_height')} | {s.get('bytes')} |")
    lines += ["", "Regenerate: `.venv/bin/apit main` (settings in `reports/main_job.json`).", ""]
    return "\n".join(lines)
