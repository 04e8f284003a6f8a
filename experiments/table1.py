"""The paper's Table 1 (docs/apit.md, section 7): milliseconds per frame of the three paper
scenes with the ``abuffer`` and ``apit`` backends at A-Buffer resolutions 64, 128 and 256,
and with the ``mitsuba`` backend (Embree on LLVM, OptiX on CUDA), beside the paper's numbers.

A frame is one ``mi.render`` call at 512 x 512 and one sample per pixel with the
``apit_whitted`` integrator (max_depth 8: every bounce and every shadow ray), timed wall-clock
with ``dr.sync_thread()`` after it. Each cell renders ``--warmup`` frames that are not timed
(the first compiles the kernel; its compile time is recorded apart from Dr.Jit's kernel
history) and then ``--frames`` timed frames, each with its own seed; the table gives their
median, min and max.

Writes ``reports/table1.json`` (one record per cell, saved after each cell; a rerun skips the
cells already there: ``--fresh`` starts over) and ``reports/table1.md`` (with
``reports/table1_discussion.md`` appended when present). The images are made by
``experiments/paper_scenes.py``. ``--variant cuda`` runs the
same study on ``cuda_ad_rgb`` (``mitsuba`` is then OptiX) into ``reports/table1_cuda.json``;
``table1.md`` shows that column as "not measured" until that file exists.

    .venv/bin/python experiments/table1.py [--scenes paper_bunny ...] [--frames 5]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path


def _args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variant", choices=("llvm", "cuda"), default="llvm")
    p.add_argument("--scenes", nargs="+", default=["paper_bunny", "paper_armadillo",
                                                   "paper_buddha"])
    p.add_argument("--resolutions", nargs="+", type=int, default=[64, 128, 256])
    p.add_argument("--backends", nargs="+",
                   default=["mitsuba", "abuffer", "apit", "apit_hybrid"])
    p.add_argument("--frames", type=int, default=5, help="timed frames per cell")
    p.add_argument("--warmup", type=int, default=1, help="untimed frames per cell")
    p.add_argument("--film", type=int, default=512, help="image width = height")
    p.add_argument("--max-depth", type=int, default=8)
    p.add_argument("--data-dir", default=None, help="folder with the .ply meshes "
                   "(default $APIT_DATA_DIR)")
    p.add_argument("--out", default=None, help="reports folder (default: reports/)")
    p.add_argument("--fresh", action="store_true", help="discard earlier results")
    p.add_argument("--markdown-only", action="store_true")
    return p.parse_args(argv)


ARGS = _args()
os.environ["APIT_VARIANT"] = ARGS.variant
if ARGS.data_dir:
    os.environ["APIT_DATA_DIR"] = ARGS.data_dir

import apit_drjit  # noqa: E402  (first: picks libLLVM and the variant)
import apit_mitsuba  # noqa: E402,F401
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _study import REPORTS, Records, machine, machine_line  # noqa: E402
from apit_mitsuba.render import render_progressive  # noqa: E402
from apit_mitsuba.scenes import load_scene  # noqa: E402

#: The paper's Table 1 (ms per frame, GeForce GTX 690, HLSL / DirectX 11): A-Buffer, A-PIT.
PAPER = {
    "paper_bunny": {64: (42, 20), 128: (40, 19), 256: (50, 23)},
    "paper_armadillo": {64: (67, 39), 128: (53, 26), 256: (60, 30)},
    "paper_buddha": {64: (178, 122), 128: (152, 81), 256: (142, 63)},
}
TITLES = {"paper_bunny": "Bunny (4,968 tris)", "paper_armadillo": "Armadillo (69,188 tris)",
          "paper_buddha": "Happy Buddha (100,000 tris)"}
STAT_KEYS = ("fragments", "nodes", "max_height", "mean_height", "max_fragments_per_pixel",
             "empty_pixels", "pixels", "bytes", "near_triangles")


def measure(scene, scene_name, backend, resolution, variant):
    integ = mi.load_dict({"type": "apit_whitted", "backend": backend,
                          "resolution": int(resolution or 128), "max_depth": ARGS.max_depth})
    n = ARGS.warmup + ARGS.frames
    res = render_progressive(scene, integ, spp=n, seed=1)
    times = res.frame_ms[ARGS.warmup:]
    st = res.stats
    rec = {
        "scene": scene_name, "backend": backend,
        "resolution": None if backend == "mitsuba" else int(resolution),
        "ms_per_frame_median": statistics.median(times), "ms_per_frame_min": min(times),
        "ms_per_frame_max": max(times), "frames": len(times), "warmup_frames": ARGS.warmup,
        "frame_ms": times, "variant": variant, "film": [ARGS.film, ARGS.film], "spp_per_frame": 1,
        "max_depth": ARGS.max_depth, "build_ms": res.build_ms, "compile_ms": res.compile_ms,
        "first_frame_ms": res.frame_ms[0], "kernel_ops": res.kernel.ops,
        "kernel_cache": res.kernel.cache, "triangles": st.get("triangles"),
        "structure": {k: st[k] for k in STAT_KEYS if k in st},
    }
    return rec, res.image


def main():
    variant = apit_drjit.mitsuba_variant()
    out = Path(ARGS.out) if ARGS.out else REPORTS
    suffix = "" if ARGS.variant == "llvm" else "_cuda"
    recs = Records(out / f"table1{suffix}.json", ("scene", "backend", "resolution"),
                   fresh=ARGS.fresh)
    meta_path = out / f"table1{suffix}_machine.json"
    if not ARGS.markdown_only:
        import json
        m = machine(variant)
        out.mkdir(parents=True, exist_ok=True)
        meta_path.write_text(json.dumps(m, indent=1) + "\n")
        print(machine_line(m), flush=True)
        cells = [(s, b, r) for s in ARGS.scenes for b in ARGS.backends
                 for r in ([None] if b == "mitsuba" else ARGS.resolutions)]
        todo = [c for c in cells if not recs.done(scene=c[0], backend=c[1], resolution=c[2])]
        print(f"{len(cells)} cells, {len(cells) - len(todo)} already measured, "
              f"{len(todo)} to go", flush=True)
        loaded = {}
        for i, (s, b, r) in enumerate(todo):
            if s not in loaded:
                loaded.clear()
                loaded[s] = load_scene(s, ARGS.film, ARGS.film)
            t0 = time.perf_counter()
            rec, image = measure(loaded[s], s, b, r, variant)
            rec["machine"] = m
            recs.add(rec)
            print(f"[{i + 1}/{len(todo)}] {s} {b} N={r}: median "
                  f"{rec['ms_per_frame_median']:.1f} ms/frame (min {rec['ms_per_frame_min']:.1f}, "
                  f"max {rec['ms_per_frame_max']:.1f}; build {rec['build_ms']:.0f} ms, compile "
                  f"{rec['compile_ms']:.0f} ms; cell took {time.perf_counter() - t0:.1f} s)",
                  flush=True)
            write_markdown(out)
    write_markdown(out)


def _load(path: Path):
    import json
    return json.loads(path.read_text()) if path.is_file() else []


def _cell(recs, scene, backend, res):
    for r in recs:
        if r["scene"] == scene and r["backend"] == backend and r["resolution"] == res:
            return r
    return None


def _ms(r):
    if r is None:
        return "not measured"
    return f"{r['ms_per_frame_median']:.0f} ({r['ms_per_frame_min']:.0f}-{r['ms_per_frame_max']:.0f})"


def table(recs, title: str) -> list:
    lines = [f"### {title}", "",
             "| scene | N | A-Buffer ms | A-PIT ms | A-PIT / A-Buffer speed-up | A-PIT saves | "
             "mitsuba ms | A-Buffer / mitsuba | A-PIT / mitsuba | paper A-Buffer / A-PIT ms | "
             "paper speed-up | A-PIT hybrid ms | hybrid / A-Buffer speed-up |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for s in PAPER:
        mit = _cell(recs, s, "mitsuba", None)
        for n in (64, 128, 256):
            ab, ap = _cell(recs, s, "abuffer", n), _cell(recs, s, "apit", n)
            pa, pp = PAPER[s][n]
            if ab and ap:
                sp = ab["ms_per_frame_median"] / ap["ms_per_frame_median"]
                speed, save = f"{sp:.2f}x", f"{100 * (1 - 1 / sp):.0f} %"
            else:
                speed = save = "not measured"
            rat = [f"{x['ms_per_frame_median'] / mit['ms_per_frame_median']:.1f}x"
                   if (x and mit) else "not measured" for x in (ab, ap)]
            hy = _cell(recs, s, "apit_hybrid", n)
            hsp = (f"{ab['ms_per_frame_median'] / hy['ms_per_frame_median']:.2f}x"
                   if (ab and hy) else "not measured")
            lines.append(f"| {TITLES[s]} | {n} | {_ms(ab)} | {_ms(ap)} | {speed} | {save} | "
                         f"{_ms(mit)} | {rat[0]} | {rat[1]} | {pa} / {pp} | {pa / pp:.2f}x | "
                         f"{_ms(hy)} | {hsp} |")
    return lines + [""]


def structure_table(recs) -> list:
    lines = ["### Structure statistics (LLVM run)", "",
             "| scene | backend | N | fragments | max / mean tree height | max fragments per "
             "pixel | empty pixels | bytes | build ms | compile ms |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in recs:
        if r["backend"] == "mitsuba":
            continue
        st = r.get("structure", {})
        h = (f"{st['max_height']} / {st['mean_height']:.2f}"
             if "max_height" in st and r["backend"] != "abuffer" else "-")
        lines.append(f"| {TITLES.get(r['scene'], r['scene'])} | {r['backend']} | "
                     f"{r['resolution']} | {st.get('fragments', '-'):,} | {h} | "
                     f"{st.get('max_fragments_per_pixel', '-')} | "
                     f"{st.get('empty_pixels', '-'):,} / {st.get('pixels', 0):,} | "
                     f"{st.get('bytes', 0):,} | {r['build_ms']:.0f} | {r['compile_ms']:.0f} |")
    return lines + [""]


def write_markdown(out: Path):
    import json
    llvm = _load(out / "table1.json")
    cuda = _load(out / "table1_cuda.json")
    lines = ["# Table 1: milliseconds per frame (the paper's scenes)", "",
             "What: wall time of one frame (one `mi.render` call, 512 x 512, 1 sample per pixel, "
             "`apit_whitted` with max_depth 8: every bounce and shadow ray, the paper's "
             "accumulative Whitted renderer) after warm-up; median of the timed frames with "
             "(min-max). How: `experiments/table1.py` (each frame synchronised with "
             "`dr.sync_thread()`; the first frame compiles and is not timed; compile and "
             "build times are in the structure table). The paper's numbers are on a GeForce "
             "GTX 690 (HLSL, DirectX 11) and are shown for their ratio, not their magnitude. "
             "`A-PIT hybrid` (backend `apit_hybrid`) is this project's variant beyond the "
             "paper: pixels of at most 16 fragments are scanned as depth-filtered lists, the "
             "rest walk their trees.", ""]
    for recs, name, path in ((llvm, "CPU, LLVM", "table1"), (cuda, "GPU, CUDA", "table1_cuda")):
        mp = out / f"{path}_machine.json"
        if recs:
            m = json.loads(mp.read_text()) if mp.is_file() else recs[0].get("machine", {})
            frames = sorted({r["frames"] for r in recs})
            lines += [f"## {name}", "", f"Machine: {machine_line(m)}. Timed frames per cell: "
                      f"{', '.join(map(str, frames))}.", ""]
            lines += table(recs, f"{name}: ms per frame")
        else:
            lines += [f"## {name}", "", f"Not measured: no `{path}.json` yet. "
                      + ("Run `bash experiments/gpu_study.sh` on a machine with an NVIDIA GPU."
                         if path.endswith("cuda") else "Run `experiments/table1.py`."), ""]
    if llvm:
        lines += structure_table(llvm)
    discussion = out / "table1_discussion.md"
    if discussion.is_file():
        lines += [discussion.read_text().rstrip(), ""]
    (out / "table1.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
