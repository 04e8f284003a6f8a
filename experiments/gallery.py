"""The stock-style gallery (:mod:`apit_mitsuba.scenes.stock`) rendered by every backend.

For each gallery scene (Mitsuba's Cornell box, an environment map lighting rough / plastic /
glass / thin-dielectric materials, the same map on diffuse surfaces, 25 instances of a shape
group) and backend (every one of the registry but the brute force,
:func:`_study.study_backends`), one progressive render of ``--spp``
frames of 1 spp with the same seed, ``apit_whitted`` at ``--max-depth`` with Mitsuba's exact
Fresnel and per-sample hit signatures. Against the ``mitsuba`` image it reports the pixels
that differ (:func:`apit_mitsuba.comparison.image_metrics.differing_mask`, the one image
comparison: beyond ``1e-4 + 1e-3 |ref|`` in a channel), the pixels where some hit differs
(signatures), the differing pixels whose hits all agreed (rounding), the time per frame
(mean of the frames after the first), the build and compile times, capped rays, what the
kernel left out, and every ray of one frame replayed through both backends with each
difference classified (:mod:`apit_mitsuba.comparison.agreement`); and, as a reference no one here
wrote, Mitsuba's ``path`` integrator
with the same ``max_depth`` (full global illumination: brighter than Whitted's where
diffuse surfaces light each other) beside them.

Writes ``reports/gallery/<scene>_<backend>.png`` (the raw images and signatures, for a
resumed run, in the git-ignored ``reports/gallery/raw/``), ``reports/gallery.json`` (saved after each
render; a rerun resumes, ``--fresh`` starts over) and ``reports/gallery.md``.

    .venv/bin/python experiments/gallery.py [--spp 16] [--film 128] [--resolution 128]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import apit_drjit  # noqa: F401  (first: picks libLLVM)
import apit_mitsuba  # noqa: F401
import numpy as np

import mitsuba as mi  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _study import REPORTS, Records, machine, machine_line, study_backends  # noqa: E402
from apit_mitsuba.comparison import agreement, image_metrics, images
from apit_mitsuba.intersection import backends
from apit_mitsuba.scenes import stock as gallery  # noqa: E402
from apit_mitsuba.integrator.render import make_integrator, render_progressive  # noqa: E402
from apit_mitsuba.scenes import load_scene  # noqa: E402

BACKENDS = study_backends()
#: The backends compared with the ``mitsuba`` (Embree) reference: every other one.
COMPARED = tuple(b for b in BACKENDS if b != "mitsuba")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", nargs="+", default=list(gallery.GALLERY))
    p.add_argument("--spp", type=int, default=16)
    p.add_argument("--film", type=int, default=128)
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--max-depth", type=int, default=8)
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--out", default=None)
    p.add_argument("--fresh", action="store_true")
    args = p.parse_args(argv)
    out = Path(args.out) if args.out else REPORTS
    img_dir = out / "gallery"
    raw = img_dir / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    recs = Records(out / "gallery.json", ("scene", "backend"), fresh=args.fresh)
    m = machine(apit_drjit.mitsuba_variant())
    print(machine_line(m), flush=True)
    for name in args.scenes:
        scene = load_scene(name, args.film)
        ref = sig_ref = None
        for backend in BACKENDS + ("path",):
            rec = recs.done(scene=name, backend=backend)
            npy = raw / f"{name}_{backend}.npy"
            if rec is not None and npy.is_file():
                if backend == "mitsuba":
                    ref = np.load(npy)
                    sig_ref = np.load(raw / f"{name}_{backend}_sig.npy")
                print(f"{name}/{backend}: done before", flush=True)
                continue
            t0 = time.perf_counter()
            if backend == "path":
                integ = mi.load_dict({"type": "path", "max_depth": args.max_depth})
                img = np.array(mi.render(scene, integrator=integ, spp=args.spp,
                                         seed=args.seed), np.float32)[..., :3]
                rec = {"ms_per_frame": None, "build_ms": 0.0, "compile_ms": None,
                       "capped": 0, "left_out": [], "sig": None}
            else:
                integ = make_integrator(backend, resolution=args.resolution,
                                        max_depth=args.max_depth, fresnel="exact",
                                        hit_signature=True)
                res = render_progressive(scene, integ, args.spp, 1, seed=args.seed,
                                         progress=lambda n, c: print(
                                             f"\r{name}/{backend}: frame {n}/{args.spp}, "
                                             f"capped rays {c}", end="", file=sys.stderr,
                                             flush=True))
                print(file=sys.stderr)
                img = res.image
                rec = {"ms_per_frame": res.ms_per_frame, "build_ms": res.build_ms,
                       "compile_ms": res.compile_ms, "capped": res.capped,
                       "left_out": res.left_out, "kernel_ops": res.kernel.ops,
                       "triangles": res.stats.get("triangles"),
                       "instanced_meshes": res.stats.get("instanced_meshes")}
                np.save(raw / f"{name}_{backend}_sig.npy", res.signature)
                if backend == "mitsuba":
                    ref, sig_ref = img, res.signature
            np.save(npy, img)
            images.write_png(img_dir / f"{name}_{backend}.png", img)
            rec.update({"scene": name, "backend": backend, "film": list(img.shape[1::-1]),
                        "spp": args.spp, "max_depth": args.max_depth, "seed": args.seed,
                        "resolution": args.resolution if backend in COMPARED else None, "mean": float(img.mean()),
                        "nan": int(np.isnan(img).sum()),
                        "wall_s": time.perf_counter() - t0, "machine": m})
            if ref is not None and backend in COMPARED:
                sig = np.load(raw / f"{name}_{backend}_sig.npy")
                diff = image_metrics.differing_mask(img, ref)
                hits = sig != sig_ref
                rec.update({"differing_pixels": int(diff.sum()),
                            "hits_differ_pixels": int(hits.sum()),
                            "rounding_pixels": int((diff & ~hits).sum()),
                            "pixels": int(diff.size)})
            recs.add(rec)
            print(f"{name}/{backend}: mean {rec['mean']:.4f}, "
                  f"{rec.get('differing_pixels', '-')} differing pixels, "
                  f"{rec['ms_per_frame'] or 0:.1f} ms/frame", flush=True)
        # --- Every ray of one frame replayed through both backends, differences classified ---
        rays = None
        for backend in COMPARED:
            rec = recs.done(scene=name, backend=backend)
            if rec is None or "replay" in rec:
                continue
            if rays is None:
                rays = agreement.record_rays(scene, "mitsuba", max_depth=args.max_depth,
                                             seed=args.seed)
            rep = agreement.hit_agreement(scene, rays, backends.MitsubaBackend(),
                                          backends.make_backend(backend,
                                                                resolution=args.resolution))
            rec["replay"] = {"rays": rep["rays"], "differ": rep["differ"],
                             "classes": {k: v for k, v in rep["classes"].items() if v}}
            recs.add(rec)
            print(f"{name}/{backend}: replayed {rep['rays']} rays, {rep['differ']} answered "
                  f"differently {rec['replay']['classes']}", flush=True)
    write_markdown(recs.items, out, m, args)


def write_markdown(items, out: Path, m: dict, args) -> None:
    by = {(r["scene"], r["backend"]): r for r in items}
    lines = [
        "# Gallery: stock-style Mitsuba scenes, every backend",
        "",
        f"Measured on {machine_line(m)}; `experiments/gallery.py --spp {args.spp} --film "
        f"{args.film} --resolution {args.resolution} --max-depth {args.max_depth}`. Each "
        f"scene (built in code, `apit_mitsuba/scenes/stock.py`) is rendered by `apit_whitted` "
        f"(Mitsuba's exact Fresnel, {args.spp} frames of 1 spp, seed {args.seed}, the same "
        f"samples for every backend) and, for reference, by Mitsuba's own `path` integrator "
        f"(same max_depth, {args.spp} spp: full global illumination, so brighter where "
        f"diffuse surfaces light each other; Whitted's rule ends a path at a diffuse or "
        f"glossy surface after its direct light). *differing* = pixels whose value differs "
        f"from the `mitsuba` backend's beyond {image_metrics.TOLERANCE:g} + "
        f"{image_metrics.RTOL:g} |ref| in a channel (`image_metrics.differing_mask`); *hits differ* "
        f"= pixels where some sample's hit signature differs; *rounding* = differing pixels "
        f"whose hits all agreed. ms/frame is the mean wall time of the frames after the first "
        f"(on the machine above); *capped* counts rays that reached the A-PIT walk's step cap.",
        "",
        "*replayed*: the rays of one frame (camera, bounce, shadow and MIS rays of the "
        "`mitsuba` render, 1 spp) replayed through the backend and Embree: how many answer "
        "differently, by class (`apit_mitsuba/comparison/agreement.py`: a tie on a shared edge, a graze "
        "of an edge, ...; *unexplained* would be a bug).",
        "",
        "| scene | backend | ms/frame | build ms | compile ms | differing | hits differ | "
        "rounding | replayed: differ / rays (classes) | capped | mean | NaN | left out of "
        "the kernel |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---|",
    ]
    for name in gallery.GALLERY:
        for b in BACKENDS + ("path",):
            r = by.get((name, b))
            if r is None:
                continue
            ms = "-" if r["ms_per_frame"] is None else f"{r['ms_per_frame']:.1f}"
            comp = "-" if r.get("compile_ms") is None else f"{r['compile_ms']:.0f}"
            diff = (f"{r['differing_pixels']} / {r['pixels']}" if "differing_pixels" in r
                    else "ref." if b == "mitsuba" else "-")
            rp = r.get("replay")
            replay = "-" if rp is None else (
                f"{rp['differ']} / {rp['rays']}"
                + (f" ({', '.join(f'{k} {v}' for k, v in rp['classes'].items())})"
                   if rp["classes"] else ""))
            lines.append(
                f"| `{name}` | `{b}` | {ms} | {r['build_ms']:.0f} | {comp} | {diff} | "
                f"{r.get('hits_differ_pixels', '-')} | {r.get('rounding_pixels', '-')} | "
                f"{replay} | {r['capped']} | {r['mean']:.4f} | {r['nan']} | "
                f"{'; '.join(r['left_out']) or ('nothing' if b != 'path' else '-')} |")
    lines += ["", "Images (left to right: " + ", ".join(f"`{b}`" for b in BACKENDS)
              + " backends, Mitsuba's `path`):", ""]
    for name in gallery.GALLERY:
        doc = (gallery.GALLERY[name].__doc__ or "").strip().splitlines()[0]
        cells = " ".join(f"![{name} {b}](gallery/{name}_{b}.png)" for b in BACKENDS + ("path",)
                         if (name, b) in by)
        lines += [f"**`{name}`**: {doc}", "", cells, ""]
    (out / "gallery.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'gallery.md'}")


if __name__ == "__main__":
    main()
