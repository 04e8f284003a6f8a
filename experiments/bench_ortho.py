"""An orthographic camera: its rays through the camera buffer against the walk and Embree.

An orthographic camera's rays are all parallel, so ``apit_fast`` answers them from a parallel
buffer built towards the camera (:mod:`apit_drjit.parallel`'s closest-hit scan: one or two
cells each) instead of walking them through the observer's cube, where they are not centre
rays. Per scene (the paper's three and the built-in ``default``), the scene is rendered
through an orthographic sensor made here (``mi.render(scene, sensor=...)``, the scene's own
sensor left alone): the scene sensor's position and orientation, a view ``--half`` times the
scene's largest extent wide on each side of its axis, ``--film`` pixels square. Two
measurements, every variant in one process, interleaved (every call compiled and run twice,
then ``--rounds`` rounds each call every variant ``--calls`` times in turn; a cell is the
median):

- **camera rays**: one ray per pixel centre in raster order, through the backend interface
  (``intersect(scene, ray, active, coherent=True)``, evaluated and synchronised); kernel
  time (Dr.Jit's kernel history) and wall time; answers compared with Embree's on every ray
  (hit or not, and the primitive);
- **frames**: one traced ``mi.render`` of ``apit_whitted`` (max depth 8, 1 spp; frozen frames
  cannot be used: Mitsuba 3.9.1 cannot freeze a frame through an orthographic sensor), wall
  time; the largest pixel difference from Embree's image.

Variants: ``mitsuba`` (Embree), ``apit_fast walk`` (``apit_fast`` with its camera buffer
off: the observer's structure at N = ``--resolution`` walks the camera rays, as before
2026-12-20) and ``apit_fast``. Results: ``reports/bench_ortho.json`` (one record per scene,
written as measured; a rerun skips scenes already there, ``--fresh`` starts over) and
``reports/bench_ortho.md``. Never asserts a timing.

    .venv/bin/python experiments/bench_ortho.py [--scenes default paper_bunny ...]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import apit_mitsuba  # noqa: E402,F401  (first: libLLVM, variant, plugin)
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402
import numpy as np  # noqa: E402

from _study import (REPORTS, Records, kernel_timed, machine, machine_line,  # noqa: E402
                    measure_scenes)
from apit_mitsuba import scenes  # noqa: E402
from apit_mitsuba.intersection import backends as B  # noqa: E402

SCENES = ("paper_bunny", "paper_armadillo", "paper_buddha", "default")
VARIANTS = ("mitsuba", "apit_fast walk", "apit_fast")


def ortho_sensor(scene, film: int, half: float):
    """An orthographic sensor at the scene sensor's place and orientation, ``half`` times the
    scene's largest extent on each side of its axis, ``film`` x ``film`` pixels."""
    bbox = scene.bbox()
    s = half * float(np.max(np.array(bbox.max) - np.array(bbox.min)))
    tw = mi.ScalarTransform4f(np.array(scene.sensors()[0].world_transform().matrix,
                                       np.float64).reshape(4, 4)) @ \
        mi.ScalarTransform4f().scale([s, s, 1.0])
    return mi.load_dict({"type": "orthographic", "to_world": tw,
                         "film": {"type": "hdrfilm", "width": film, "height": film,
                                  "pixel_format": "rgb", "rfilter": {"type": "box"}}})


def backend(variant: str, resolution: int):
    if variant == "apit_fast walk":
        be = B.make_backend("apit_fast", resolution=resolution)
        be.camera_buffer = False
        return be
    return B.make_backend(variant, resolution=resolution)


def pixel_rays(sensor, side: int):
    """The sensor's rays through the centres of a ``side`` x ``side`` grid, raster order."""
    y, x = np.mgrid[0:side, 0:side]
    pos = mi.Point2f(*((np.stack([x.ravel(), y.ravel()]) + 0.5) / side).astype(np.float32))
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
    o, d, tmax, _ = B._rays(ray, mi.Bool(True))
    out = mi.Ray3f(o, d, tmax)
    dr.eval(out)
    return out


def measure(name, args) -> dict:
    scene = scenes.load_scene(name, 64, 64)
    sensor = ortho_sensor(scene, args.film, args.half)
    ray = pixel_rays(sensor, args.film)
    active = dr.full(mi.Bool, True, dr.width(ray.maxt))
    bes, integs, build_ms = {}, {}, {}
    for v in VARIANTS:
        bes[v] = backend(v, args.resolution)
        t0 = time.perf_counter()
        bes[v].prepare(scene, sensor=sensor)
        build_ms[v] = (time.perf_counter() - t0) * 1e3
        integ = mi.load_dict({"type": "apit_whitted", "backend": "mitsuba",
                              "resolution": args.resolution})
        integ.backend = backend(v, args.resolution)
        integ.prepare(scene, sensor)
        integs[v] = integ
    calls = {}
    for v, be in bes.items():
        def query(be=be):
            pi = be.intersect(scene, ray, active, coherent=True)
            r = (pi.is_valid(), pi.prim_index, pi.shape_index)
            dr.eval(r)
            dr.sync_thread()
            return r

        def frame(integ=integs[v]):
            img = mi.render(scene, integrator=integ, sensor=sensor, spp=1, seed=3)
            dr.eval(img)
            dr.sync_thread()
            return img
        calls[("camera", v)], calls[("frame", v)] = query, frame
    answers = {}
    for key, c in calls.items():
        c()
        answers[key] = c()
    wall = {k: [] for k in calls}
    kern = {k: [] for k in calls}
    for _ in range(args.rounds):
        for key, c in calls.items():
            for _ in range(args.calls):
                _, w, k = kernel_timed(c)
                wall[key].append(w)
                kern[key].append(k)
    ref = [np.asarray(a) for a in answers[("camera", "mitsuba")]]
    ref_img = np.asarray(answers[("frame", "mitsuba")])
    cells = {}
    for v in VARIANTS:
        got = [np.asarray(a) for a in answers[("camera", v)]]
        differ = int(((ref[0] != got[0]) | (ref[0] & ((ref[1] != got[1]) | (ref[2] != got[2]))))
                     .sum())
        img = np.asarray(answers[("frame", v)])
        cells[v] = dict(camera_kernel_ms=statistics.median(kern[("camera", v)]),
                        camera_wall_ms=statistics.median(wall[("camera", v)]),
                        frame_ms=statistics.median(wall[("frame", v)]),
                        camera_differ=differ, build_ms=build_ms[v],
                        image_max_abs_diff=float(np.abs(img - ref_img).max()),
                        differing_pixels=float(np.mean(np.any(
                            np.abs(img - ref_img) > 1e-4 + 1e-3 * np.abs(ref_img), axis=-1))))
        c = cells[v]
        print(f"{name} {v}: camera rays {c['camera_kernel_ms']:.2f} ms kernel, "
              f"{c['camera_wall_ms']:.2f} wall, differ {differ}; frame {c['frame_ms']:.1f} ms",
              flush=True)
    st = bes["apit_fast"].stats
    return dict(scene=name, film=args.film, resolution=args.resolution, half=args.half,
                rounds=args.rounds, calls=args.calls, rays=int(dr.width(ray.o)),
                hit_fraction=float(ref[0].mean()), variants=cells,
                camera_buffer=st.get("camera_buffer"),
                date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))


def markdown(rec: Records, meta: dict) -> str:
    L = ["# An orthographic camera: the camera buffer", "",
         f"{machine_line(meta)}. Produced by `experiments/bench_ortho.py`; raw records in "
         "`bench_ortho.json`. " + " ".join(__doc__.split("\n\n")[1].split()), "",
         "Ratios are Embree's time over the variant's (above 1: faster than Embree), from the "
         "same run.", "",
         "| scene | rays (hit) | variant | camera rays ms (kernel) | / Embree | camera rays ms "
         "(wall) | differing answers | frame ms | frame / Embree | pixels differing | "
         "max abs image diff | build ms |",
         "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rec.items:
        m = r["variants"]["mitsuba"]
        for v in VARIANTS:
            c = r["variants"][v]
            L.append(f"| {r['scene']} ({r['film']}^2, N = {r['resolution']}, {r['date']}) | "
                     f"{r['rays']:,} ({r['hit_fraction']:.1%}) | {v} | "
                     f"{c['camera_kernel_ms']:.2f} | "
                     f"{m['camera_kernel_ms'] / c['camera_kernel_ms']:.2f} | "
                     f"{c['camera_wall_ms']:.2f} | {c['camera_differ']} | {c['frame_ms']:.1f} | "
                     f"{c['frame_ms'] / m['frame_ms']:.2f} | {c['differing_pixels']:.2e} | "
                     f"{c['image_max_abs_diff']:.2e} | "
                     f"{c['build_ms']:.0f} |")
    L += ["", "Frame / Embree: the frame's wall time over Embree's (above 1: slower). Pixels "
          "differing: the fraction of the frame's pixels with a channel off Embree's image by "
          "more than 1e-4 + 1e-3 |ref| (glass paths amplify float rounding: "
          "`reports/scenes.md`). Differing "
          "answers: camera rays whose hit / miss or primitive differs from Embree's (ties "
          "between triangles sharing an edge count here too). Build ms: every structure the "
          "variant's backend builds for the scene (the observer's, the light's, the mirror "
          "images', the camera buffer).", ""]
    return "\n".join(L) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES))
    ap.add_argument("--film", type=int, default=512)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--half", type=float, default=0.45)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--calls", type=int, default=2)
    ap.add_argument("--fresh", action="store_true")
    args = ap.parse_args(argv)
    rec = Records(REPORTS / "bench_ortho.json", ("scene", "film", "resolution"), fresh=args.fresh)
    meta = machine(mi.variant())
    measure_scenes(rec, args.scenes, lambda name: measure(name, args),
                   lambda: (REPORTS / "bench_ortho.md").write_text(markdown(rec, meta)),
                   film=args.film, resolution=args.resolution)


if __name__ == "__main__":
    main()
