"""The paper's Table 1 (docs/apit.md, section 7): milliseconds per frame of the three paper
scenes with the ``abuffer`` and ``apit`` backends at A-Buffer resolutions 64, 128 and 256,
and with the ``mitsuba`` backend (Embree on LLVM, OptiX on CUDA), beside the paper's numbers.

A frame is one ``mi.render`` call at 512 x 512 and one sample per pixel with the
``apit_whitted`` integrator (max_depth 8: every bounce and every shadow ray), timed wall-clock
with ``dr.sync_thread()`` after it. Each cell renders ``--warmup`` frames that are not timed
(the first compiles the kernel; its compile time is recorded apart from Dr.Jit's kernel
history) and then ``--frames`` timed frames, each with its own seed (``--baseline-frames``
for the ``mitsuba`` cell, the baseline every ratio of its scene divides by: its frames are
cheap, and one noisy cell would skew every ratio); the table gives their median, min and
max.

Writes ``reports/table1.json`` (one record per cell, saved after each cell; a rerun skips the
cells already there: ``--fresh`` starts over), ``reports/table1.md`` and its discussion
``reports/table1_discussion.md``, every number of which is computed from ``table1.json`` and
``figure6.json`` (``--markdown-only`` rewrites both from the json). Every backend present
in the json gets its columns and its lines in the discussion. The images are made by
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
                   default=["mitsuba", "abuffer", "apit", "apit_fast"])
    p.add_argument("--frames", type=int, default=5, help="timed frames per cell")
    p.add_argument("--baseline-frames", type=int, default=9,
                   help="timed frames of the mitsuba cells, which every ratio divides by "
                        "(cheap frames; at least --frames)")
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
from apit_mitsuba.integrator.render import render_progressive  # noqa: E402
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


def _frames(backend) -> int:
    """Timed frames of a cell: more for Embree / OptiX (``mitsuba``), the baseline every
    ratio of its scene divides by, whose single cell is otherwise as noisy as any."""
    return max(ARGS.frames, ARGS.baseline_frames) if backend == "mitsuba" else ARGS.frames


def measure(scene, scene_name, backend, resolution, variant):
    integ = mi.load_dict({"type": "apit_whitted", "backend": backend,
                          "resolution": int(resolution or 128), "max_depth": ARGS.max_depth})
    n = ARGS.warmup + _frames(backend)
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
    if backend in FROZEN:
        rec.update(frozen_frames(scene, integ, _frames(backend)))
    return rec, res.image


#: The backends whose frames are also timed frozen (recorded once by ``dr.freeze`` and
#: replayed: no Python tracing per frame), as ``apit render --freeze`` renders them.
FROZEN = ("mitsuba", "apit_fast")


def frozen_frames(scene, integ, n: int) -> dict:
    """``n`` replayed frames of ``integ`` after 2 recording calls (the second makes
    Dr.Jit's auto-opaque literals opaque): their wall times (a frame recorded again is
    counted, not timed as a replay)."""
    from apit_mitsuba.integrator.frozen import FrozenFrames

    frames = FrozenFrames(integ)
    seed = 5000
    for _ in range(2):
        dr.eval(frames(scene, seed))
        dr.sync_thread()
        seed += 1
    times, again = [], 0
    for _ in range(n):
        t0 = time.perf_counter()
        dr.eval(frames(scene, seed))
        dr.sync_thread()
        seed += 1
        if frames.recorded:
            again += 1
        else:
            times.append((time.perf_counter() - t0) * 1e3)
    out = {"frozen_recorded_again": again, "frozen_recordings": frames.recordings}
    if times:
        out.update(frozen_ms_median=statistics.median(times), frozen_ms_min=min(times),
                   frozen_ms_max=max(times), frozen_frame_ms=times)
    return out


def _resumed(recs) -> str:
    """A sentence naming the cells of a resumed run measured after its first sitting (""
    for one sitting)."""
    dates = {}
    for r in recs:
        d = (r.get("machine") or {}).get("date")
        if d:
            dates.setdefault(d, []).append(r)
    if len(dates) < 2:
        return ""
    first, *later = sorted(dates)

    def cell(r):
        name = TITLES.get(r["scene"], r["scene"]).split(" (")[0]
        return f"{name} {r['backend']}" + (f" N = {r['resolution']}" if r.get("resolution")
                                           else "")

    return (f" The run started {first} was resumed later (a rerun measures only the cells "
            f"not yet in the json; only ratios between cells of one sitting compare): "
            + "; ".join(
                f"{', '.join(cell(r) for r in dates[d])} from {d}" for d in later) + ".")


def frozen_table(recs, title: str) -> list:
    """Frozen frames beside traced ones, for the backends of :data:`FROZEN` present."""
    if not any("frozen_ms_median" in r for r in recs):
        return []
    mit = {r["scene"]: r for r in recs if r["backend"] == REFERENCE}
    lines = [f"### {title}", "",
             "The same frames recorded once by `dr.freeze` and replayed "
             "(`apit_mitsuba.integrator.frozen.FrozenFrames`, `apit render --freeze`): no Python "
             "tracing per frame, the same image bit for bit (`tests/test_frozen_frames.py`). "
             "Per cell, after the traced frames of the table above: 2 recording calls, then the "
             "timed replays; median (min-max). Ratios are of medians from the same run.", "",
             "| scene | N | mitsuba traced ms | mitsuba frozen ms | A-PIT fast traced ms | "
             "A-PIT fast frozen ms | A-PIT fast / mitsuba traced | A-PIT fast / mitsuba "
             "frozen | recorded again |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]

    def fz(r):
        if r is None or "frozen_ms_median" not in r:
            return "not measured"
        return f"{r['frozen_ms_median']:.0f} ({r['frozen_ms_min']:.0f}-{r['frozen_ms_max']:.0f})"

    for s in scenes_in(recs):
        m = mit.get(s)
        for n in resolutions_in(recs):
            f = _cell(recs, s, "apit_fast", n)
            if f is None:
                continue
            rt = (f"{f['ms_per_frame_median'] / m['ms_per_frame_median']:.2f}x"
                  if m else "not measured")
            rf = (f"{f['frozen_ms_median'] / m['frozen_ms_median']:.2f}x"
                  if m and "frozen_ms_median" in m and "frozen_ms_median" in f
                  else "not measured")
            again = f"{f.get('frozen_recorded_again', '-')} / {m.get('frozen_recorded_again', '-') if m else '-'}"
            lines.append(f"| {TITLES.get(s, s)} | {n} | {_ms(m)} | {fz(m)} | {_ms(f)} | {fz(f)} "
                         f"| {rt} | {rf} | {again} |")
    lines += ["", "Recorded again: frozen frames of A-PIT fast / mitsuba that Dr.Jit recorded "
              "anew instead of replaying (not timed as replays).", ""]
    return lines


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


#: Column labels of the backends the paper names; any other backend in the json shows under
#: its own name.
LABELS = {"mitsuba": "mitsuba", "abuffer": "A-Buffer", "apit": "A-PIT",
          "apit_fast": "A-PIT fast"}
#: The baseline every speed-up is taken against, and the reference of the "/ mitsuba" columns.
BASELINE, REFERENCE = "abuffer", "mitsuba"
#: The project's target: the A-PIT at least this many times faster than the A-Buffer.
TARGET = 2.0


def _label(b):
    return LABELS.get(b, f"`{b}`")


def backends_in(recs) -> list:
    """The backends present in ``recs``: the known ones in :data:`LABELS` order, then any
    other by name."""
    present = {r["backend"] for r in recs}
    return [b for b in LABELS if b in present] + sorted(present - set(LABELS))


def scenes_in(recs) -> list:
    present = {r["scene"] for r in recs}
    return [s for s in PAPER if s in present] + sorted(present - set(PAPER))


def resolutions_in(recs) -> list:
    return sorted({r["resolution"] for r in recs if r["resolution"] is not None})


def speedup(recs, scene, backend, n):
    """``BASELINE ms / backend ms`` (medians) of one cell, or None where not measured."""
    base, r = _cell(recs, scene, BASELINE, n), _cell(recs, scene, backend, n)
    return base["ms_per_frame_median"] / r["ms_per_frame_median"] if base and r else None


def table(recs, title: str) -> list:
    """The ms-per-frame table, one column group per backend present in ``recs``."""
    bs = backends_in(recs)
    custom = [b for b in bs if b != REFERENCE]
    faster = [b for b in custom if b != BASELINE]
    head = (["scene", "N"] + [f"{_label(b)} ms" for b in custom]
            + [f"{_label(b)} / {_label(BASELINE)} speed-up" for b in faster]
            + [f"{_label(REFERENCE)} ms"] + [f"{_label(b)} / {_label(REFERENCE)}" for b in custom]
            + ["paper A-Buffer / A-PIT ms", "paper speed-up"])
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |",
             "|---|" + "---:|" * (len(head) - 1)]
    for s in scenes_in(recs):
        mit = _cell(recs, s, REFERENCE, None)
        for n in resolutions_in(recs):
            cells = [_ms(_cell(recs, s, b, n)) for b in custom]
            for b in faster:
                sp = speedup(recs, s, b, n)
                cells.append("not measured" if sp is None else f"{sp:.2f}x")
            cells.append(_ms(mit))
            for b in custom:
                x = _cell(recs, s, b, n)
                cells.append(f"{x['ms_per_frame_median'] / mit['ms_per_frame_median']:.1f}x"
                             if (x and mit) else "not measured")
            pa, pp = PAPER.get(s, {}).get(n, (None, None))
            cells += ([f"{pa} / {pp}", f"{pa / pp:.2f}x"] if pa else ["-", "-"])
            lines.append(f"| {TITLES.get(s, s)} | {n} | " + " | ".join(cells) + " |")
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


#: What each scene is, without numbers (the numbers come from the json).
SCENE_NOTES = {
    "paper_bunny": "a closed box puts a wall fragment in every pixel and the bunny adds few",
    "paper_armadillo": "open to the sky; the armadillo's pixels are the deepest",
    "paper_buddha": "four walls and a glass Buddha of 100,000 small triangles",
}

#: A run this discussion quotes that is no longer in ``table1.json`` (its json is in git
#: history): quoted as it was measured, with its date.
HISTORY = """\
**Quoted from the first run of this table** (2026-12-13, git history of
`reports/table1.json`; the walk's nested loop): A-PIT / A-Buffer 0.62x / 0.76x / 0.92x on the
bunny, 5.5x / 3.9x / 2.4x on the Armadillo, 2.5x / 2.1x / 1.9x on the Buddha at N = 64 / 128 /
256; Mitsuba's Embree took 77 ms per bunny frame that day. The nested loop (an inner loop
finds each ray's next candidate, the outer loop tests it) makes the lanes of a SIMD packet
that found a candidate wait for the others; the flat loop (`apit_drjit/walk.py`;
`bench_loop_form.md`) removed that wait. Absolute times of two runs are not comparable (the
machine's speed varied between days, as Embree's time shows); ratios within one run are."""


def _join(xs, fmt):
    return " / ".join("-" if x is None else format(x, fmt) for x in xs)


def _fig6_ratio(fig6, scene, n):
    """Figure 6's mean per-pixel complexity, A-Buffer over A-PIT, or None."""
    ab = [r for r in fig6 if r["scene"] == scene and r["method"] == "abuffer" and r["resolution"] == n]
    pt = [r for r in fig6 if r["scene"] == scene and r["method"] in ("apit", "pit")
          and r["resolution"] == n]
    return ab[0]["mean"] / pt[0]["mean"] if ab and pt and pt[0]["mean"] else None


def _trend(xs):
    xs = [x for x in xs if x is not None]
    if len(xs) < 2:
        return "one cell only"
    if all(b < a for a, b in zip(xs, xs[1:])):
        return "falls as N grows"
    if all(b > a for a, b in zip(xs, xs[1:])):
        return "grows as N grows"
    return "is not monotonic in N"


def discussion(recs, fig6) -> str:
    """The discussion of the Table 1 run in ``recs`` (and Figure 6's run in ``fig6``):
    every number computed here from those records, for every backend present."""
    ns = resolutions_in(recs)
    bs = [b for b in backends_in(recs) if b not in (REFERENCE, BASELINE)]
    dates = sorted({r.get("machine", {}).get("date", "?") for r in recs})
    m = recs[0].get("machine", {})
    fdates = sorted({r.get("machine", {}).get("date", "?") for r in fig6})
    nn = " / ".join(map(str, ns))
    lines = [
        "## Discussion: does the A-PIT's advantage hold?", "",
        f"Generated by `experiments/table1.py` from `reports/table1.json` ("
        + (f"cells measured {', '.join(dates)}; " if len(dates) > 1 else "")
        + f"{machine_line(m)})"
        + (f" and `reports/figure6.json` (measured {', '.join(fdates)})" if fig6 else "")
        + ": a rerun rewrites every number below. Speed-up: A-Buffer ms / backend ms per "
        "frame (medians, the table above); complexity: Figure 6's mean per-pixel measure "
        "(frusta + fragments over the whole path), A-Buffer over A-PIT; fragments per pixel: "
        "fragments / pixels of the structure; N = " + nn + ".", ""]
    first = ns[0] if ns else None
    scenes = sorted(scenes_in(recs), key=lambda s: -((_cell(recs, s, BASELINE, first) or {})
                                                     .get("structure", {})
                                                     .get("max_fragments_per_pixel", 0)))
    for s in scenes:
        st = [(_cell(recs, s, BASELINE, n) or {}).get("structure", {}) for n in ns]
        tree = [(_cell(recs, s, "apit", n) or {}).get("structure", {}) for n in ns]
        parts = []
        for b in bs:
            sps = [speedup(recs, s, b, n) for n in ns]
            parts.append(f"{_label(b)} {_join(sps, '.2f')}x ({_trend(sps)})")
        paper = [PAPER[s][n][0] / PAPER[s][n][1] if s in PAPER and n in PAPER[s] else None
                 for n in ns]
        text = (f"- **{TITLES.get(s, s)}** ({SCENE_NOTES.get(s, 'no note')}): speed-up over "
                f"the A-Buffer " + "; ".join(parts) + f" (paper, A-PIT: {_join(paper, '.2f')}x). "
                f"Max fragments per pixel {_join([x.get('max_fragments_per_pixel') for x in st], ',')}, "
                f"mean {_join([x['fragments'] / x['pixels'] if x.get('pixels') else None for x in st], '.2f')}; "
                f"A-PIT mean tree height {_join([x.get('mean_height') for x in tree], '.2f')}")
        cx = [_fig6_ratio(fig6, s, n) for n in ns]
        if any(c is not None for c in cx):
            text += f"; complexity {_join(cx, '.2f')}x lower for the A-PIT"
            if all(c is not None and c < TARGET for c in cx):
                text += (f" (below {TARGET:g}x at every N: on the paper's own measure the "
                         f"A-PIT cannot reach {TARGET:g}x here at equal cost per step)")
        lines.append(text + ".")
    lines.append("")
    for b in bs:
        cells = [(s, n, speedup(recs, s, b, n)) for s in scenes_in(recs) for n in ns]
        cells = [c for c in cells if c[2] is not None]
        met = [c for c in cells if c[2] >= TARGET]
        miss = [c for c in cells if c[2] < TARGET]
        lines.append(f"**Target ({_label(b)} at least {TARGET:g}x the A-Buffer in every cell): "
                     + ("met in every cell" if not miss else f"met in {len(met)} of {len(cells)} cells")
                     + "**" + (("; not met in " + ", ".join(
                         f"{TITLES.get(s, s).split(' (')[0]} N = {n} ({x:.2f}x)" for s, n, x in miss))
                         if miss else "") + ".")
    lines.append("")
    slow = []
    for b in [BASELINE] + bs:
        r = [(_cell(recs, s, b, n), _cell(recs, s, REFERENCE, None))
             for s in scenes_in(recs) for n in ns]
        r = [x["ms_per_frame_median"] / y["ms_per_frame_median"] for x, y in r if x and y]
        if r:
            slow.append(f"{_label(b)} {min(r):.1f}-{max(r):.1f}x")
    if slow:
        lines += ["Against Mitsuba's Embree (the `mitsuba` backend, same integrator and rays), "
                  "per frame: " + ", ".join(slow) + " slower on this machine.", ""]
    lines += [HISTORY, ""]
    return "\n".join(lines)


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
             "`A-PIT fast` (backend `apit_fast`, method `fast`) is this project's exact "
             "structure beyond the paper: empty pixel tiles leapt over per-tile depth-slice "
             "masks, node lists sorted for early exit (`reports/bench_fast.md`).", ""]
    for recs, name, path in ((llvm, "CPU, LLVM", "table1"), (cuda, "GPU, CUDA", "table1_cuda")):
        mp = out / f"{path}_machine.json"
        if recs:
            m = json.loads(mp.read_text()) if mp.is_file() else recs[0].get("machine", {})
            frames = sorted({r["frames"] for r in recs if r["backend"] != "mitsuba"})
            base = sorted({r["frames"] for r in recs if r["backend"] == "mitsuba"})
            lines += [f"## {name}", "", f"Machine: {machine_line(m)}. Timed frames per cell: "
                      f"{', '.join(map(str, frames))}"
                      + (f" (mitsuba, the baseline of every ratio: {', '.join(map(str, base))})"
                         if base and base != frames else "") + "." + _resumed(recs), ""]
            lines += table(recs, f"{name}: ms per frame")
            lines += frozen_table(recs, f"{name}: frozen frames")
        else:
            lines += [f"## {name}", "", f"Not measured: no `{path}.json` yet. "
                      + ("Run `bash experiments/gpu_study.sh` on a machine with an NVIDIA GPU."
                         if path.endswith("cuda") else "Run `experiments/table1.py`."), ""]
    if llvm:
        lines += structure_table(llvm)
        text = discussion(llvm, _load(out / "figure6.json"))
        (out / "table1_discussion.md").write_text(text)
        lines += [text.rstrip(), ""]
    (out / "table1.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
