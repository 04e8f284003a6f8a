"""The ``apit`` command.

``apit render SCENE --backend {mitsuba,abuffer,apit} --resolution N --spp S [--max-depth K]
[--seed S] -o OUT.exr`` renders SCENE (a built-in scene name, see ``apit scenes``, or a Mitsuba
XML file, whose own integrator is replaced by ``apit_whitted``) and writes ``OUT.exr``,
``OUT.png`` (sRGB preview) and ``OUT.json`` (settings, timings, kernel sizes, structure
statistics). ``N`` is the A-Buffer's pixels per cube-face side (ignored by ``mitsuba``); the
image size comes from the scene's film.

``apit main`` runs the main job (:mod:`.main_job`): the built-in default scene with every
backend, and a comparison report in ``reports/``.

``apit compare A B [-o DIR] [--json]`` compares render A with the reference B (EXR or PNG;
:mod:`.image_metrics`): relMSE, RMSE, PSNR, CIEDE2000 mean / 95th percentile, FLIP, the fraction of
differing pixels; with ``-o`` also an error map and an A/B/difference strip.

``apit report [--reports DIR]`` gathers the experiments' Markdown in ``reports/`` into
``reports/index.html`` and ``reports/README.md`` (:mod:`.report`).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import apit_mitsuba  # noqa: F401  (libLLVM, variant, plugin registration)

import mitsuba as mi  # noqa: E402

from . import images, scenes  # noqa: E402
from .backends import BACKENDS  # noqa: E402
from .render import full_kernel_ops, render_progressive  # noqa: E402

#: Backends offered on the command line (``bruteforce`` is for tests on tiny scenes).
CLI_BACKENDS = ("mitsuba", "abuffer", "apit", "apit_hybrid")


def make_integrator(backend: str = "mitsuba", resolution: int = 128, max_depth: int = 8,
                    fresnel: str = "schlick", split_depth: int = 0, center=None,
                    specialize: bool = True, loop: str = "symbolic",
                    hit_signature: bool = False, complexity: bool = False,
                    cutoff: float = 0.0):
    """An ``apit_whitted`` integrator with these settings (see its parameter table)."""
    d = {"type": "apit_whitted", "backend": backend, "resolution": int(resolution),
         "max_depth": int(max_depth), "fresnel": fresnel, "split_depth": int(split_depth),
         "specialize": bool(specialize), "loop": loop, "hit_signature": bool(hit_signature),
         "complexity": bool(complexity), "cutoff": float(cutoff)}
    if center is not None:
        d["center"] = mi.ScalarPoint3f(*[float(c) for c in center])
    return mi.load_dict(d)


def render_to_files(scene: str, out: str | Path, backend: str = "mitsuba",
                    resolution: int = 128, spp: int = 16, spp_per_frame: int = 1,
                    max_depth: int = 8, seed: int = 0, fresnel: str = "schlick",
                    split_depth: int = 0, center=None, film=None, specialize: bool = True,
                    compare_full_kernel: bool = True, progress: bool = True,
                    loaded_scene: mi.Scene | None = None) -> dict:
    """Render and write ``OUT.exr``, ``OUT.png`` and ``OUT.json``; returns the JSON dict
    (plus the image under the key ``"_image"``, not written to the JSON)."""
    out = Path(out)
    if out.suffix.lower() != ".exr":
        out = out.with_suffix(".exr")
    t_load = time.perf_counter()
    width, height = (film if film is not None else (None, None))
    sc = loaded_scene if loaded_scene is not None else scenes.load_scene(scene, width, height)
    load_ms = (time.perf_counter() - t_load) * 1e3
    integ = make_integrator(backend, resolution, max_depth, fresnel, split_depth, center,
                            specialize)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=spp // spp_per_frame, desc=f"{Path(str(scene)).stem}/{backend}",
                   unit="frame", file=sys.stderr, leave=False)
    try:
        res = render_progressive(sc, integ, spp, spp_per_frame, seed,
                                 progress=(lambda n: bar.update(1)) if bar else None)
    finally:
        if bar is not None:
            bar.close()

    kernel = res.kernel.as_dict()
    if compare_full_kernel:
        full = full_kernel_ops(sc, integ)
        kernel["ops_full"] = full.ops
        kernel["compile_ms_full"] = full.compile_ms
        kernel["ops_saved_fraction"] = (1.0 - res.kernel.ops / full.ops) if full.ops else None

    h, w = res.image.shape[:2]
    info = {
        "scene": str(scene),
        "film": [w, h],
        "backend": backend,
        "resolution": int(resolution) if backend != "mitsuba" else None,
        "spp": res.spp,
        "spp_per_frame": res.spp_per_frame,
        "frames": res.frames,
        "seed": res.seed,
        "max_depth": int(max_depth),
        "fresnel": fresnel,
        "split_depth": int(split_depth),
        "specialize": bool(specialize),
        "variant": mi.variant(),
        "load_ms": load_ms,
        "build_ms": res.build_ms,
        "compile_ms": res.compile_ms,
        "render_ms": res.render_ms,
        "ms_per_frame": res.ms_per_frame,
        "frame_ms": res.frame_ms,
        "left_out": res.left_out,
        "kernel": kernel,
        "structure": res.stats,
        "machine": {"cpu": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
        "images": {"exr": str(out), "png": str(out.with_suffix(".png"))},
    }
    images.write_exr(out, res.image, metadata={k: info[k] for k in (
        "scene", "backend", "resolution", "spp", "max_depth", "seed", "variant")})
    images.write_png(out.with_suffix(".png"), res.image)
    out.with_suffix(".json").write_text(json.dumps(info, indent=2) + "\n")
    info["_image"] = res.image
    return info


def _center(text: str):
    parts = [float(x) for x in text.replace(" ", "").split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("--center takes x,y,z")
    return parts


def _film(text: str):
    w, _, h = text.lower().partition("x")
    return int(w), int(h or w)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="apit", description=__doc__.split("\n\n")[0])
    p.add_argument("--data-dir", default=None,
                   help=f"folder holding the paper's .ply meshes (sets ${scenes.DATA_DIR_ENV}; "
                        f"default: ${scenes.DATA_DIR_ENV}, else ../shared/data/meshes)")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("render", help="render a built-in scene or an XML file")
    r.add_argument("scene", help=f"built-in scene ({', '.join(scenes.SCENES)}), paper scene "
                   f"({', '.join(scenes.PAPER_SCENES)}) or XML file")
    r.add_argument("--backend", choices=sorted(set(CLI_BACKENDS) | set(BACKENDS)),
                   default="apit")
    r.add_argument("--resolution", type=int, default=128,
                   help="A-Buffer pixels per cube-face side (ignored by mitsuba)")
    r.add_argument("--spp", type=int, default=16, help="samples per pixel in all")
    r.add_argument("--spp-per-frame", type=int, default=1,
                   help="samples per pixel of one frame (spp must be a multiple)")
    r.add_argument("--max-depth", type=int, default=8,
                   help="path segments incl. the shadow segment (2 = direct light only)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--fresnel", choices=("schlick", "exact"), default="schlick")
    r.add_argument("--split-depth", type=int, default=0,
                   help="take both branches at the first K vertices")
    r.add_argument("--center", type=_center, default=None,
                   help="A-PIT cube centre x,y,z (default: the camera position)")
    r.add_argument("--film", type=_film, default=None,
                   help="film size WxH for built-in scenes and XML files with resx/resy "
                        "parameters (default: the scene's)")
    r.add_argument("--no-specialize", action="store_true",
                   help="trace the full kernel (nothing left out)")
    r.add_argument("--no-full-kernel", action="store_true",
                   help="skip measuring the full kernel's size for comparison")
    r.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    r.add_argument("-o", "--output", required=True, help="OUT.exr (OUT.png, OUT.json beside)")

    m = sub.add_parser("main", help="the main job: default scene, every backend, report")
    m.add_argument("--out", default="reports", help="report folder (default: reports)")
    m.add_argument("--spp", type=int, default=32)
    m.add_argument("--resolution", type=int, default=128)
    m.add_argument("--film", type=_film, default=(256, 256))
    m.add_argument("--split-depth", type=int, default=2)
    m.add_argument("--quiet", action="store_true")

    sub.add_parser("scenes", help="list the built-in scenes")

    from .image_metrics import FORMULAS, RTOL, TOLERANCE

    c = sub.add_parser("compare", help="difference of two renders: numbers and pictures",
                       description="Compare render A (under test) with B (the reference).",
                       epilog=FORMULAS, formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("a", help="image under test (EXR linear, or PNG sRGB)")
    c.add_argument("b", help="reference image (EXR linear, or PNG sRGB)")
    c.add_argument("-o", "--out", default=None,
                   help="folder for error_map.png, strip.png, the raw maps (EXR), "
                        "compare.json and compare.md")
    c.add_argument("--markdown", default=None,
                   help="also write a report section here (e.g. reports/compare_x.md; "
                        "needs --out), image links relative to it")
    c.add_argument("--title", default=None, help="heading of that section")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.add_argument("--tolerance", type=float, default=TOLERANCE,
                   help=f"absolute part of the differing-pixel test (default {TOLERANCE:g})")
    c.add_argument("--rtol", type=float, default=RTOL,
                   help=f"relative part, times |B| (default {RTOL:g})")
    c.add_argument("--label-a", default=None, help="name of A in pictures and tables")
    c.add_argument("--label-b", default=None, help="name of B in pictures and tables")

    rp = sub.add_parser("report", help="assemble reports/index.html and reports/README.md")
    rp.add_argument("--reports", default="reports", help="report folder (default: reports)")
    return p


def _compare_command(args) -> int:
    from . import image_metrics

    if args.markdown and not args.out:
        print("apit: --markdown needs --out (the folder its pictures go to)", file=sys.stderr)
        return 2
    try:
        r = image_metrics.compare_images(args.a, args.b, out_dir=args.out,
                                         tolerance=args.tolerance, rtol=args.rtol,
                                         label_a=args.label_a or Path(args.a).name,
                                         label_b=args.label_b or Path(args.b).name)
    except (ValueError, OSError) as e:
        print(f"apit: {e}", file=sys.stderr)
        return 1
    if args.markdown:
        image_metrics.write_markdown([r], args.markdown, title=args.title)
        r["files"]["section"] = args.markdown
    if args.json:
        print(json.dumps(image_metrics.to_json(r)))
    else:
        print(image_metrics.summary(r))
    return 0


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.data_dir:
        os.environ[scenes.DATA_DIR_ENV] = str(Path(args.data_dir).resolve())
    if args.command == "scenes":
        for name, fn in scenes.SCENES.items():
            print(f"{name:16s} {(fn.__doc__ or '').strip().splitlines()[0]}")
        for name, file in scenes.PAPER_SCENES.items():
            print(f"{name:16s} the paper's scene, scenes/{file} (needs its mesh in "
                  f"${scenes.DATA_DIR_ENV})")
        return 0
    if args.command == "compare":
        return _compare_command(args)
    if args.command == "report":
        from .report import build_report

        rep = build_report(args.reports)
        print(f"{rep['html']}, {rep['markdown']}: {len(rep['sections'])} sections "
              f"({', '.join(rep['sections']) or 'none'}); not measured yet: "
              f"{', '.join(rep['not_measured']) or 'nothing'}")
        if rep["missing_links"]:
            print(f"apit: warning: linked files that do not exist: "
                  f"{', '.join(rep['missing_links'])}", file=sys.stderr)
        if rep["missing_images"]:
            print(f"apit: images referenced by the report that do not exist: "
                  f"{', '.join(rep['missing_images'])}", file=sys.stderr)
            return 1
        return 0
    if args.command == "main":
        from .main_job import run

        report = run(out_dir=args.out, spp=args.spp, resolution=args.resolution,
                     film=args.film, split_depth=args.split_depth, progress=not args.quiet)
        return 1 if report["broken"] else 0
    xml = scenes.scene_path(args.scene)
    resizable = args.scene in scenes.SCENES or (
        xml is not None and xml.is_file() and {"resx", "resy"} <= scenes.xml_parameters(xml))
    if args.film is not None and not resizable:
        print("apit: --film applies to built-in scenes and to XML files that declare the "
              "parameters resx and resy (the paper's scenes do); this file has its own film",
              file=sys.stderr)
        return 2
    try:
        info = render_to_files(
            args.scene, args.output, backend=args.backend, resolution=args.resolution,
            spp=args.spp, spp_per_frame=args.spp_per_frame, max_depth=args.max_depth,
            seed=args.seed, fresnel=args.fresnel, split_depth=args.split_depth,
            center=args.center, film=args.film, specialize=not args.no_specialize,
            compare_full_kernel=not args.no_full_kernel, progress=not args.quiet)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"apit: {e}", file=sys.stderr)
        return 1
    if not args.quiet:
        k = info["kernel"]
        full = f" (full kernel {k['ops_full']})" if "ops_full" in k else ""
        print(f"{info['images']['exr']}: {info['film'][0]}x{info['film'][1]}, {info['spp']} spp, "
              f"backend {info['backend']}: build {info['build_ms']:.0f} ms, compile "
              f"{info['compile_ms']:.0f} ms, {info['ms_per_frame']:.1f} ms/frame; kernel "
              f"{k['ops']} ops{full}; left out: {', '.join(info['left_out']) or 'nothing'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
