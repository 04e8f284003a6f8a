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

``--variant`` renders in another Mitsuba variant (``llvm_ad_spectral``, ``llvm_ad_mono``):
its rows join the table beside the RGB ones (records are keyed by scene, backend and
variant; each row states its own film, spp and date).

Writes ``reports/gallery/<scene>_<backend>.png`` (``<scene>_<backend>_<variant>.png`` for
a variant other than RGB; the raw images and signatures, for a resumed run, in the
git-ignored ``reports/gallery/raw/``), ``reports/gallery.json`` (saved after each render;
a rerun resumes, ``--fresh`` starts over) and ``reports/gallery.md``.

    .venv/bin/python experiments/gallery.py [--spp 16] [--film 128] [--resolution 128]
    .venv/bin/python experiments/gallery.py --variant llvm_ad_spectral [--film 64 --spp 8]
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
RGB = "llvm_ad_rgb"


def suffix(variant: str) -> str:
    """File name part of a variant's images: nothing for RGB (the older files' names)."""
    return "" if variant == RGB else f"_{variant}"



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
    p.add_argument("--variant", default=RGB,
                   help="Mitsuba variant of these rows (a JIT one; default llvm_ad_rgb)")
    args = p.parse_args(argv)
    mi.set_variant(args.variant)
    out = Path(args.out) if args.out else REPORTS
    img_dir = out / "gallery"
    raw = img_dir / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    recs = Records(out / "gallery.json", ("scene", "backend", "variant"), fresh=args.fresh)
    for r in recs.items:     # rows written before variants were recorded: RGB
        r.setdefault("variant", r.get("machine", {}).get("variant", RGB))
    m = machine(args.variant)
    sfx = suffix(args.variant)
    print(machine_line(m), flush=True)
    for name in args.scenes:
        scene = load_scene(name, args.film)
        ref = sig_ref = None
        for backend in BACKENDS + ("path",):
            rec = recs.done(scene=name, backend=backend, variant=args.variant)
            npy = raw / f"{name}_{backend}{sfx}.npy"
            if rec is not None and npy.is_file():
                if backend == "mitsuba":
                    ref = np.load(npy)
                    sig_ref = np.load(raw / f"{name}_{backend}{sfx}_sig.npy")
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
                np.save(raw / f"{name}_{backend}{sfx}_sig.npy", res.signature)
                if backend == "mitsuba":
                    ref, sig_ref = img, res.signature
            np.save(npy, img)
            images.write_png(img_dir / f"{name}_{backend}{sfx}.png", img)
            rec.update({"scene": name, "backend": backend, "variant": args.variant,
                        "film": list(img.shape[1::-1]),
                        "spp": args.spp, "max_depth": args.max_depth, "seed": args.seed,
                        "resolution": args.resolution if backend in COMPARED else None, "mean": float(img.mean()),
                        "nan": int(np.isnan(img).sum()),
                        "wall_s": time.perf_counter() - t0, "machine": m})
            if ref is not None and backend in COMPARED:
                sig = np.load(raw / f"{name}_{backend}{sfx}_sig.npy")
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
            rec = recs.done(scene=name, backend=backend, variant=args.variant)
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
    by = {(r["scene"], r["backend"], r["variant"]): r for r in items}
    variants = [RGB] + sorted({r["variant"] for r in items} - {RGB})
    runs = []
    for v in variants:
        rows = [r for r in items if r["variant"] == v]
        if not rows:
            continue
        r0 = rows[0]
        dates = sorted({r["machine"]["date"] for r in rows})
        runs.append(f"`{v}`: on {r0['machine']['cpu']} ({r0['machine']['threads']} "
                    f"threads), film {r0['film'][0]}x{r0['film'][1]}, {r0['spp']} spp, "
                    f"resolution {r0.get('resolution') or args.resolution}, max depth "
                    f"{r0['max_depth']}, seed {r0['seed']}, measured {dates[0]}"
                    + (f" to {dates[-1]}" if len(dates) > 1 else "")
                    + ("" if v == RGB else " (a reduced run: a smaller film and fewer "
                       "samples than the RGB rows, to fit the shared machine's time)"))
    lines = [
        "# Gallery: stock-style Mitsuba scenes, every backend",
        "",
        f"Last run on {machine_line(m)}. The rows per Mitsuba variant (frame times compare "
        f"only within one variant's rows, measured on one machine): "
        + "; ".join(runs) + ". `experiments/gallery.py [--variant V] --spp S --film F "
        f"--resolution R --max-depth D`. Each "
        f"scene (built in code, `apit_mitsuba/scenes/stock.py`) is rendered by `apit_whitted` "
        f"(Mitsuba's exact Fresnel, frames of 1 spp, the same samples for every backend) "
        f"and, for reference, by Mitsuba's own `path` integrator "
        f"(same max_depth and spp: full global illumination, so brighter where "
        f"diffuse surfaces light each other; Whitted's rule ends a path at a diffuse or "
        f"glossy surface after its direct light). Spectral rows: Mitsuba's spectral variant "
        f"(4 wavelengths per ray, the film converts to RGB); the integrator is the same code, "
        f"its radiance `mi.Spectrum`. *differing* = pixels whose value differs "
        f"from the `mitsuba` backend's beyond {image_metrics.TOLERANCE:g} + "
        f"{image_metrics.RTOL:g} |ref| in a channel (`image_metrics.differing_mask`); *hits differ* "
        f"= pixels where some sample's hit signature differs; *rounding* = differing pixels "
        f"whose hits all agreed. ms/frame is the mean wall time of the frames after the first "
        f"(2-core CPU shared with other work, LLVM); *capped* counts rays that reached the "
        f"A-PIT walk's step cap.",
        "",
        "*replayed*: the rays of one frame (camera, bounce, shadow and MIS rays of the "
        "`mitsuba` render, 1 spp) replayed through the backend and Embree: how many answer "
        "differently, by class (`apit_mitsuba/comparison/agreement.py`: a tie on a shared "
        "edge, a graze of an edge, ...; *unexplained* would be a bug).",
        "",
        "| scene | variant | backend | ms/frame | build ms | compile ms | differing | "
        "hits differ | rounding | replayed: differ / rays (classes) | capped | mean | NaN | "
        "left out of the kernel |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---|",
    ]
    for name in gallery.GALLERY:
        for v in variants:
            for b in BACKENDS + ("path",):
                r = by.get((name, b, v))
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
                    f"| `{name}` | `{v}` | `{b}` | {ms} | {r['build_ms']:.0f} | {comp} | "
                    f"{diff} | {r.get('hits_differ_pixels', '-')} | "
                    f"{r.get('rounding_pixels', '-')} | {replay} | {r['capped']} | "
                    f"{r['mean']:.4f} | {r['nan']} | "
                    f"{'; '.join(r['left_out']) or ('nothing' if b != 'path' else '-')} |")
    lines += ["", "Images (left to right: " + ", ".join(f"`{b}`" for b in BACKENDS)
              + " backends, Mitsuba's `path`; one line per variant):", ""]
    for name in gallery.GALLERY:
        doc = (gallery.GALLERY[name].__doc__ or "").strip().splitlines()[0]
        lines += [f"**`{name}`**: {doc}", ""]
        for v in variants:
            cells = " ".join(f"![{name} {b} {v}](gallery/{name}_{b}{suffix(v)}.png)"
                             for b in BACKENDS + ("path",) if (name, b, v) in by)
            if cells:
                lines += [(f"`{v}`: " if v != RGB else "") + cells, ""]
    lines += ["## What of Mitsuba is supported", "", SUPPORT, ""]
    (out / "gallery.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'gallery.md'}")


#: Which Mitsuba features apit_whitted renders, which it refuses (with an error naming the
#: element) and why; the same list as the README's.
SUPPORT = """\
- **Rendered, on every backend**: triangle meshes (`obj`, `ply`, `serialized`, `rectangle`,
  `cube`, in-memory `mi.Mesh`) and instances of shape groups of them; analytic shapes
  (`sphere`, `disk`, `cylinder`) with `tessellate` (top level and inside shape groups); any
  BSDF (asked through `bsdf.flags()`, nested ones included: `twosided`, `blendbsdf`, `mask`,
  `bumpmap`, `normalmap`, ...), any emitter (point, spot, projector, directional, area,
  constant, envmap); every sensor Mitsuba ships (`perspective`, `thinlens`, `orthographic`,
  `radiancemeter`, `distant`, `irradiancemeter`, `batch`); any film and filter; scenes
  without shapes (every ray misses); the JIT variants `llvm_ad_rgb`, `llvm_ad_spectral`,
  `llvm_ad_mono` (and their `cuda_` forms where a GPU is present).
- **Refused, with an error naming the element and why**: analytic shapes without
  `tessellate` (the A-PIT intersects triangles; every backend renders the same geometry),
  curves, SDF grids and ellipsoids (no triangles and no tessellation here), participating
  media on shapes, sensors or emitters (Whitted traces surfaces in vacuum), a BSDF with no
  component; the paper's Schlick Fresnel with a textured (or, outside RGB, coloured)
  specular weight (use `fresnel='exact'`); scalar variants (no Dr.Jit kernels) and polarized
  ones (the Whitted sums do not rotate Stokes frames).
"""


if __name__ == "__main__":
    main()
