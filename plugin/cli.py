"""The ``apit`` command.

``apit render SCENE [--backend {mitsuba,abuffer,apit,apit_fast}] [--resolution N] [--spp S]
[--max-depth K] [--seed S] [--tessellate EPS] [-D key=value ...] [-m VARIANT] [-t THREADS]
[-s SENSOR] [-o OUT.exr]`` renders SCENE (a built-in scene name, see ``apit scenes``, or a
Mitsuba XML file, whose own integrator is replaced by ``apit_whitted``: its ``max_depth``
and ``rr_depth``, or every parameter of a file's own ``apit_whitted``, are kept where no
option sets them, and ``spp`` is its sampler's unless ``--spp`` says) and writes
``OUT.exr``, ``OUT.png`` (sRGB preview) and ``OUT.json`` (settings, timings, kernel sizes,
structure statistics). ``N`` is the A-Buffer's pixels per cube-face side (ignored by
``mitsuba``); the image size comes from the scene's film. ``-D``, ``-m``, ``-t``, ``-s`` and
``-o`` mean what they mean to ``mitsuba``. An error is one or two lines naming the element
and the cause (``APIT_TRACEBACK=1`` shows the traceback instead).

``apit study SCENES... [--backends ...] [--out DIR] [--cluster ADDRESS]`` renders every
scene of a corpus (XML files or folders of them) on every backend, compares each with
``mitsuba`` and writes one corpus report (:mod:`apit_mitsuba.comparison.study`).

``apit main`` runs the main job (:mod:`apit_mitsuba.comparison.main_job`): the built-in default scene with every
backend, and a comparison report in ``reports/``.

``apit compare A B [-o DIR] [--json]`` compares render A with the reference B (EXR or PNG;
:mod:`apit_mitsuba.comparison.image_metrics`): relMSE, RMSE, PSNR, CIEDE2000 mean / 95th percentile, FLIP, the fraction of
differing pixels; with ``-o`` also an error map and an A/B/difference strip.

``apit report [--reports DIR]`` gathers the experiments' Markdown in ``reports/`` into
``reports/index.html`` and ``reports/README.md`` (:mod:`apit_mitsuba.comparison.report`).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import apit_mitsuba  # noqa: F401  (libLLVM, variant, plugin registration)

from apit_mitsuba import scenes  # noqa: E402
from apit_mitsuba.scenes.errors import error_line  # noqa: E402,F401  (also apit_mitsuba.cli's)
from apit_mitsuba.intersection.backends import BACKENDS  # noqa: E402
from apit_mitsuba.integrator.render import render_to_files  # noqa: E402
from apit_mitsuba.integrator.whitted import DEFAULT_BACKEND, LOOP_MODES  # noqa: E402

#: Backends offered on the command line: every registered one except ``bruteforce``
#: (every ray against every triangle: a reference for tests on tiny scenes).
TEST_ONLY_BACKENDS = ("bruteforce",)


def cli_backends() -> list:
    return sorted(b for b in BACKENDS if b not in TEST_ONLY_BACKENDS)


class _Parser(argparse.ArgumentParser):
    """argparse, but a bad option is one line (``apit: argument --x: ...``), exit status 2."""

    def error(self, message):
        self.exit(2, f"apit: {message}\n")


def _int_at_least(low: int, name_extra: str = ""):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}{name_extra}, "
                                             f"got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}{name_extra}, got {value}")
        return value
    return parse


def _max_depth(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1 or -1 (unbounded), got "
                                         f"{text!r}") from None
    if value == 0 or value < -1:
        raise argparse.ArgumentTypeError(f"must be >= 1, or -1 for unbounded paths, got {value}")
    return value


def _accuracy(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1) (relative to the radius), got "
                                         f"{value}")
    return value


def _define(text: str):
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, value


def _center(text: str):
    parts = [float(x) for x in text.replace(" ", "").split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("--center takes x,y,z")
    return parts


def _film(text: str):
    w, _, h = text.lower().partition("x")
    try:
        size = int(w), int(h or w)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH (e.g. 256x256), got {text!r}") from None
    if min(size) < 1:
        raise argparse.ArgumentTypeError(f"width and height must be >= 1, got {text!r}")
    return size


def parser() -> argparse.ArgumentParser:
    p = _Parser(prog="apit", description=__doc__.split("\n\n")[0])
    p.add_argument("--data-dir", default=None,
                   help=f"folder holding the paper's .ply meshes (sets ${scenes.DATA_DIR_ENV}; "
                        f"default: ${scenes.DATA_DIR_ENV}, else ../shared/data/meshes)")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("render", help="render a built-in scene or an XML file")
    r.add_argument("scene", help=f"built-in scene ({', '.join(scenes.SCENES)}), paper scene "
                   f"({', '.join(scenes.PAPER_SCENES)}) or XML file")
    r.add_argument("--backend", choices=cli_backends(), default=None,
                   help=f"intersection backend (default: the file's apit_whitted's, else "
                        f"{DEFAULT_BACKEND})")
    r.add_argument("--resolution", type=_int_at_least(1), default=None,
                   help="A-Buffer pixels per cube-face side, >= 1 (ignored by mitsuba; "
                        "default 128)")
    r.add_argument("--spp", type=_int_at_least(1), default=None,
                   help="samples per pixel in all, >= 1 (default: an XML file's sampler's "
                        "sample_count, as mitsuba renders it; 16 for built-in scenes)")
    r.add_argument("--spp-per-frame", type=_int_at_least(1), default=1,
                   help="samples per pixel of one frame, >= 1 (spp must be a multiple)")
    r.add_argument("--max-depth", type=_max_depth, default=None,
                   help="path segments incl. the shadow segment (2 = direct light only; "
                        "-1 = unbounded, with Russian roulette; default: the file's "
                        "integrator's max_depth, -D max_depth=K included, else 8)")
    r.add_argument("--rr-depth", type=_int_at_least(1), default=None,
                   help="unbounded paths play Russian roulette from this depth, >= 1 "
                        "(default: the file's integrator's, else 5)")
    r.add_argument("--no-mis", dest="mis", action="store_false", default=None,
                   help="area / environment lights by light sampling only (no MIS)")
    r.add_argument("--seed", type=_int_at_least(0), default=0)
    r.add_argument("--fresnel", choices=("schlick", "exact"), default=None,
                   help="Fresnel term of the smooth dielectric (default schlick)")
    r.add_argument("--split-depth", type=_int_at_least(0), default=None,
                   help="take both branches at the first K vertices, >= 0 (default 0)")
    r.add_argument("--tessellate", type=_accuracy, default=None, metavar="EPS",
                   help="turn analytic shapes (sphere, disk, cylinder) into meshes whose "
                        "circles lie within EPS x radius of the true ones, for every backend")
    r.add_argument("-D", dest="defines", type=_define, action="append", default=[],
                   metavar="KEY=VALUE",
                   help="set a parameter the XML scene or its includes declare, as "
                        "Mitsuba's -D (any name: width, spp, max_depth, ...); one the "
                        "file's integrator uses reaches apit_whitted")
    r.add_argument("-m", "--variant", default=None,
                   help="Mitsuba variant, as mitsuba -m (a JIT one: llvm_ad_rgb (default), "
                        "llvm_ad_spectral, llvm_ad_mono, cuda_...)")
    r.add_argument("-t", "--threads", type=_int_at_least(1), default=None,
                   help="CPU threads of Dr.Jit's LLVM backend while rendering, as mitsuba "
                        "-t (default: all)")
    r.add_argument("-s", "--sensor", type=_int_at_least(0), default=0,
                   help="index of the scene's sensor to render, as mitsuba -s (default 0)")
    r.add_argument("--center", type=_center, default=None,
                   help="A-PIT cube centre x,y,z (default: the camera position)")
    r.add_argument("--film", type=_film, default=None,
                   help="film size WxH for built-in scenes and XML files with resx/resy "
                        "parameters (default: the scene's)")
    r.add_argument("--loop", choices=LOOP_MODES, default=None,
                   help="form of the bounce loop: symbolic (one kernel, default), evaluated, "
                        "or wavefront (one bounce at a time, finished paths compacted; the "
                        "same image)")
    r.add_argument("--no-specialize", dest="specialize", action="store_false", default=None,
                   help="trace the full kernel (nothing left out)")
    r.add_argument("--no-full-kernel", action="store_true",
                   help="skip measuring the full kernel's size for comparison")
    r.add_argument("--freeze", action="store_true",
                   help="record the frame once (dr.freeze) and replay it for every later "
                        "frame: no Python tracing per frame, the same image")
    r.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    r.add_argument("-o", "--output", default=None,
                   help="OUT.exr (OUT.png, OUT.json beside); default: beside an XML scene, "
                        "with its name (as Mitsuba does), or NAME.exr here for a built-in")

    st = sub.add_parser("study", help="many scenes: each on every backend against Embree, "
                                      "one corpus report")
    st.add_argument("scenes", nargs="+", help="Mitsuba XML files or folders of them")
    st.add_argument("--backends", nargs="+", default=None, choices=cli_backends(),
                    help="backends to study (default: all; mitsuba is always the reference)")
    st.add_argument("--out", default="reports",
                    help="folder of study.json / study.md (default: reports); a rerun with "
                         "the same settings skips the scenes done")
    st.add_argument("--spp", type=_int_at_least(1), default=4,
                    help="samples per pixel, one per frame (default 4)")
    st.add_argument("--max-depth", type=_max_depth, default=None,
                    help="default: each file's integrator's, else 8")
    st.add_argument("--resolution", type=_int_at_least(1), default=128)
    st.add_argument("--tessellate", type=_accuracy, default=None, metavar="EPS",
                    help="analytic shapes as meshes (else they are refused, named)")
    st.add_argument("--fresnel", choices=("schlick", "exact"), default="exact")
    st.add_argument("-m", "--variant", default=None, help="Mitsuba variant (a JIT one)")
    st.add_argument("--cluster", default=None, metavar="ADDRESS",
                    help="a Dask distributed scheduler (tcp://host:8786): each scene is a "
                         "task there; default: one scene after another here")
    st.add_argument("--quiet", action="store_true", help="no progress lines")

    m = sub.add_parser("main", help="the main job: default scene, every backend, report")
    m.add_argument("--out", default="reports", help="report folder (default: reports)")
    m.add_argument("--spp", type=_int_at_least(1), default=32)
    m.add_argument("--resolution", type=_int_at_least(1), default=128)
    m.add_argument("--film", type=_film, default=(256, 256))
    m.add_argument("--split-depth", type=_int_at_least(0), default=2)
    m.add_argument("--quiet", action="store_true")

    sub.add_parser("scenes", help="list the built-in scenes")

    from apit_mitsuba.comparison.image_metrics import FORMULAS, RTOL, TOLERANCE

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
    from apit_mitsuba.comparison import image_metrics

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
        from apit_mitsuba.comparison.report import build_report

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
    if args.command == "study":
        return _study_command(args)
    if args.command == "main":
        from apit_mitsuba.comparison.main_job import run

        report = run(out_dir=args.out, spp=args.spp, resolution=args.resolution,
                     film=args.film, split_depth=args.split_depth, progress=not args.quiet)
        return 1 if report["broken"] else 0
    return _render_command(args)


def default_output(scene: str) -> Path:
    """Where ``apit render SCENE`` writes without ``-o``: beside an XML file, with its name
    (as Mitsuba's ``mitsuba scene.xml`` writes ``scene.exr``), else ``NAME.exr`` here."""
    xml = scenes.scene_path(scene)
    return Path(f"{scene}.exr") if xml is None else xml.with_suffix(".exr")


def _set_variant(name: str) -> str | None:
    """Switch Mitsuba to the variant ``name`` (the user's choice); the error text, if any."""
    import mitsuba as mi
    from apit_mitsuba.integrator.whitted import variant_problem

    if name not in mi.variants():
        return (f"variant {name!r} is not one this Mitsuba ships; it has "
                f"{', '.join(mi.variants())}")
    problem = variant_problem(name)
    if problem:
        return problem
    try:
        mi.set_variant(name)
    except Exception as e:        # e.g. a cuda_ variant on a machine without a GPU
        return f"variant {name!r} cannot be set here: {error_line(e)}"
    return None


def _study_command(args) -> int:
    from apit_mitsuba.comparison.study import DEFAULT_BACKENDS, run_study

    if args.variant is not None:
        problem = _set_variant(args.variant)
        if problem:
            print(f"apit: argument -m/--variant: {problem}", file=sys.stderr)
            return 2
    try:
        doc = run_study(args.scenes, out_dir=args.out,
                        backends=tuple(args.backends or DEFAULT_BACKENDS), spp=args.spp,
                        max_depth=args.max_depth, resolution=args.resolution,
                        tessellate=args.tessellate, fresnel=args.fresnel,
                        cluster=args.cluster, progress=None if args.quiet else print)
    except KeyboardInterrupt:
        print("apit: interrupted; the scenes done are in the study's json", file=sys.stderr)
        return 130
    except Exception as e:
        if os.environ.get("APIT_TRACEBACK"):
            raise
        print(f"apit: {error_line(e)}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"apit study: {len(doc['records'])} record(s) in {Path(args.out) / 'study.json'}, "
              f"report {Path(args.out) / 'study.md'}")
    return 0


def _render_command(args) -> int:
    if args.spp is not None and args.spp % args.spp_per_frame:
        print(f"apit: argument --spp: must be a multiple of --spp-per-frame "
              f"({args.spp_per_frame}), got {args.spp}", file=sys.stderr)
        return 2
    if args.variant is not None:
        problem = _set_variant(args.variant)
        if problem:
            print(f"apit: argument -m/--variant: {problem}", file=sys.stderr)
            return 2
    xml = scenes.scene_path(args.scene)
    resizable = args.scene in scenes.SCENES or (
        xml is not None and xml.is_file() and scenes.accepts_parameters(xml, ["resx", "resy"]))
    if args.film is not None and not resizable:
        print("apit: --film applies to built-in scenes and to XML files that declare the "
              "parameters resx and resy (the paper's scenes do); this file has its own film",
              file=sys.stderr)
        return 2
    if args.defines and xml is None:
        print(f"apit: -D sets parameters of XML scenes; the built-in scene {args.scene!r} has "
              f"none", file=sys.stderr)
        return 2
    if args.loop == "wavefront" and (args.split_depth or 0) > 0:
        print(f"apit: --loop wavefront follows one branch per vertex; --split-depth must be 0 "
              f"with it, got {args.split_depth}", file=sys.stderr)
        return 2
    out = args.output or default_output(args.scene)
    try:
        info = render_to_files(
            args.scene, out, backend=args.backend, resolution=args.resolution,
            spp=args.spp, spp_per_frame=args.spp_per_frame, max_depth=args.max_depth,
            seed=args.seed, fresnel=args.fresnel, split_depth=args.split_depth,
            center=args.center, film=args.film, specialize=args.specialize,
            compare_full_kernel=not args.no_full_kernel, progress=not args.quiet,
            rr_depth=args.rr_depth, mis=args.mis, tessellate=args.tessellate,
            defines=dict(args.defines), loop=args.loop, sensor=args.sensor,
            threads=args.threads, freeze=args.freeze)
    except KeyboardInterrupt:
        print("apit: interrupted", file=sys.stderr)
        return 130
    except Exception as e:        # a user's command: one or two lines, never a traceback
        if os.environ.get("APIT_TRACEBACK"):
            raise
        print(f"apit: {error_line(e)}", file=sys.stderr)
        return 1
    if not args.quiet:
        k = info["kernel"]
        full = f" (full kernel {k['ops_full']})" if "ops_full" in k else ""
        print(f"{info['images']['exr']}: {info['film'][0]}x{info['film'][1]}, {info['spp']} spp, "
              f"backend {info['backend']}: build {info['build_ms']:.0f} ms, compile "
              f"{info['compile_ms']:.0f} ms, {info['ms_per_frame']:.1f} ms/frame; kernel "
              f"{k['ops']} ops{full}; capped rays {info['capped_rays']}; left out: "
              f"{', '.join(info['left_out']) or 'nothing'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
