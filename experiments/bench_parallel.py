"""Shadow rays to a directional light: the parallel light buffer against the walk and Embree.

Issue 15's last centre-ray candidate: a directional light's shadow rays are parallel, so one
orthographic grid answers each from the cells its segment projects into
(:mod:`apit_drjit.parallel`). Per mesh: the paper's mesh standing on the floor of its box
(the box's other walls removed, so that sunlight reaches it), a sun from an oblique
direction, receivers at the hits of about ``--rays`` camera rays in raster order (a
pinhole camera at the box's centre looking at the mesh; ``--order random``: rays from there
in random directions), kept where the surface faces the sun; each receiver's shadow ray made by
Mitsuba's ``spawn_ray_to`` the sun's sample, as the Whitted integrator makes it. Timed
through the backend interface (``occluded(scene, ray, active, light)``, evaluated and
synchronised), interleaved: every variant compiled and run twice, then ``--rounds`` rounds
each call every variant ``--calls`` times in turn; a cell is the median of its ``rounds x
calls`` times. Variants: ``mitsuba`` (Embree's ``ray_test``), ``apit_fast walk`` (the
observer's ``fast`` structure at N = ``--resolution``, what ``apit_fast`` did before the
buffer), ``buffer G`` (the light buffer with G cells per side; rays it does not take go to
the observer's structure, as in ``apit_fast``). The answers are compared with Embree's on
every ray. Results: ``reports/bench_parallel.json`` (one record per mesh, written as
measured; a rerun skips meshes already there, ``--fresh`` starts over) and
``reports/bench_parallel.md``. Never asserts a timing.

    .venv/bin/python experiments/bench_parallel.py [--meshes bunny armadillo happy_buddha]
"""
from __future__ import annotations

import argparse
import statistics
import time

import apit_drjit as ad  # first: chooses libLLVM
import drjit as dr
import mitsuba as mi
import numpy as np

from _study import REPORTS, Records, kernel_timed, machine, machine_line
from bench_queries import meshes_in_boxes

#: Direction of the sun's light (travelling), world units: from above, oblique.
SUN = (-0.35, -1.0, -0.25)
GRIDS = (128, 256, 512, 1024)


def open_box(V, F):
    """The mesh and its box's floor only: every box wall but the one at the lowest y is
    removed (a wall: a triangle whose corners all lie on one face of the bounding box)."""
    lo, hi = V.min(0), V.max(0)
    tri = V[F]
    keep = np.ones(len(F), bool)
    for axis in range(3):
        for side, bound in ((0, lo), (1, hi)):
            on = np.all(tri[:, :, axis] == bound[axis], axis=1)
            if not (axis == 1 and side == 0):
                keep &= ~on
    return F[keep]


def scene_of(V, F, center, film: int = 256):
    """The open box as a Mitsuba scene: the mesh (diffuse), the sun, and a pinhole camera at
    ``center`` looking at the mesh's centroid (45 degrees, ``film`` pixels square)."""
    mesh = mi.Mesh("bench", len(V), len(F))
    p = mi.traverse(mesh)
    p["vertex_positions"] = mi.Float(V.ravel())
    p["faces"] = mi.UInt32(F.ravel().astype(np.uint32))
    p.update()
    target = V[np.unique(F[:-2])].mean(0) if len(F) > 2 else V.mean(0)
    return mi.load_dict({"type": "scene", "m": mesh, "sun": {
        "type": "directional", "direction": list(SUN),
        "irradiance": {"type": "rgb", "value": 1.0}},
        "sensor": {"type": "perspective", "fov": 45.0,
                   "to_world": mi.ScalarTransform4f().look_at(
                       origin=[float(x) for x in center], target=[float(x) for x in target],
                       up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": film, "height": film,
                            "rfilter": {"type": "box"}}}})


def shadow_rays(scene, center, n, seed, order: str = "camera"):
    """``(ray, sun)``: the receivers' shadow rays to the sun (see the module docstring).
    ``order="camera"``: receivers at the hits of the scene camera's rays through a square
    grid of about ``n`` film positions in raster order (a frame's first-bounce shadow rays,
    coherent as a frame makes them); ``"random"``: hits of ``n`` rays from ``center`` in
    random directions (incoherent)."""
    if order == "camera":
        side = int(round(np.sqrt(n)))
        y, x = np.mgrid[0:side, 0:side]
        pos = mi.Point2f(*((np.stack([x.ravel(), y.ravel()]) + 0.5) / side).astype(np.float32))
        cam, _ = scene.sensors()[0].sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
        o, dv = cam.o, cam.d
    else:
        rng = np.random.default_rng(seed)
        d = rng.normal(size=(n, 3)).astype(np.float32)
        o = mi.Point3f(*np.repeat(np.asarray(center, np.float32)[None], n, 0).T)
        dv = mi.Vector3f(*d.T)
    si = scene.ray_intersect(mi.Ray3f(o, dv))
    sun = scene.emitters()[0]
    ds, _ = sun.sample_direction(si, mi.Point2f(0.5, 0.5), si.is_valid())
    # The sun on the side the receiver is seen from (a two-sided surface facing it).
    facing = si.is_valid() & (dr.dot(si.n, ds.d) * dr.dot(si.n, -dv) > 0)
    ray = si.spawn_ray_to(ds.p)
    keep = np.nonzero(np.asarray(facing))[0]
    idx = mi.UInt32(keep.astype(np.uint32))
    r = mi.Ray3f(dr.gather(mi.Point3f, ray.o, idx), dr.gather(mi.Vector3f, ray.d, idx))
    r.maxt = dr.gather(mi.Float, ray.maxt, idx)
    dr.eval(r)
    return r, sun


def measure(mesh, V, F, info, args) -> dict:
    from apit_mitsuba.intersection import backends
    F2 = open_box(V, F)
    scene = scene_of(V, F2, info["center"], args.film)
    ray, sun = shadow_rays(scene, info["center"], args.rays, 1, args.order)
    active = dr.full(mi.Bool, True, dr.width(ray.maxt))
    build = backends._core_build("fast")
    variants = {"mitsuba": backends.make_backend("mitsuba"),
                "apit_fast walk": backends.StructureBackend(
                    "apit_fast", build, args.resolution, info["center"])}
    for g in GRIDS:
        variants[f"buffer {g}"] = backends.StructureBackend(
            "apit_fast", build, args.resolution, info["center"], parallel_resolution=g)
    builds, answers, taken = {}, {}, {}
    for name, be in variants.items():
        be.prepare(scene)
        if name.startswith("buffer"):
            acc = be._parallel_for(sun)
            t, _ = acc.occluded(ray.o, ray.d, ray.maxt)
            taken[name] = float(np.asarray(t).mean())
            builds[name] = dict(build_ms=be.stats["directional_lights"][0]["build_ms"],
                                bytes=acc.stats["bytes"], entries=acc.stats["entries"])
    calls = {}
    for name, be in variants.items():
        def call(be=be):
            r = be.occluded(scene, ray, active, sun)
            dr.eval(r)
            dr.sync_thread()
            return r
        calls[name] = call
    for name, c in calls.items():
        c()
        answers[name] = np.asarray(c())
    runs = {k: [] for k in calls}
    kernel = {k: [] for k in calls}
    for _ in range(args.rounds):
        for k, c in calls.items():
            for _ in range(args.calls):
                _, wall, kern = kernel_timed(c)
                runs[k].append(wall)
                kernel[k].append(kern)
    n = int(dr.width(ray.maxt))
    ref = answers["mitsuba"]
    cells = {k: n / statistics.median(v) / 1e3 for k, v in runs.items()}
    kcells = {k: n / statistics.median(v) / 1e3 for k, v in kernel.items()}
    print(f"{mesh}: {n:,} shadow rays, {ref.mean():.3f} blocked; " + ", ".join(
        f"{k} {v:.3g} ({kcells[k]:.3g} kernel) Mrays/s" for k, v in cells.items()), flush=True)
    frames = frame_times(scene, info["center"], args) if args.frames else {}
    return dict(scene=mesh, rays=n, order=args.order, resolution=args.resolution, rounds=args.rounds,
                calls=args.calls, sun=list(SUN), blocked=float(ref.mean()),
                mrays_per_s=cells, kernel_mrays_per_s=kcells, builds=builds, taken=taken,
                differ={k: int((a != ref).sum()) for k, a in answers.items()},
                triangles=int(len(F2)), frames=frames, film=args.film,
                date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))


def frame_times(scene, center, args) -> dict:
    """Median ms per frame (``--frames`` frames after one warm-up, megakernel,
    ``apit_whitted`` with max_depth 2: camera rays and the sun's shadow rays) of
    ``mitsuba``, ``apit_fast`` with its light buffer and ``apit_fast`` without it, timed
    interleaved frame by frame; and the pixels where each image differs from Embree's."""
    from apit_mitsuba.integrator.render import prepare_timed
    integs = {}
    for name, backend, par in (("mitsuba", "mitsuba", None), ("apit_fast", "apit_fast", True),
                               ("apit_fast walk", "apit_fast", False)):
        integ = mi.load_dict({"type": "apit_whitted", "backend": backend,
                              "resolution": args.resolution, "max_depth": 2})
        if par is False:
            integ.backend.parallel_resolution = None
        prepare_timed(integ, scene)
        integs[name] = integ
    imgs = {k: np.asarray(mi.render(scene, integrator=v, seed=0, spp=1)) for k, v in integs.items()}
    times = {k: [] for k in integs}
    for f in range(args.frames):
        for k, integ in integs.items():
            t0 = time.perf_counter()
            img = mi.render(scene, integrator=integ, seed=f + 1, spp=1)
            dr.eval(img)
            dr.sync_thread()
            times[k].append((time.perf_counter() - t0) * 1e3)
    ref = imgs["mitsuba"]
    return {k: dict(ms=statistics.median(v),
                    differ=int((np.abs(imgs[k] - ref).max(axis=2) > 1e-4).sum()))
            for k, v in times.items()}


def markdown(rec: Records, meta: dict) -> str:
    L = ["# Shadow rays to a directional light: the parallel light buffer", "",
         f"{machine_line(meta)}. Produced by `experiments/bench_parallel.py`; raw records in "
         "`bench_parallel.json`. " + " ".join(__doc__.split("\n\n")[1].split()), ""]
    for r in rec.items:
        c = r["mrays_per_s"]
        e = c["mitsuba"]
        k = r["kernel_mrays_per_s"]
        ek = k["mitsuba"]
        L += [f"## {r['scene']} on its floor ({r['triangles']:,} triangles, {r['rays']:,} shadow "
              f"rays, receivers in {r['order']} order, {r['blocked']:.1%} blocked, N = {r['resolution']}, {r['rounds']} rounds x "
              f"{r['calls']} calls, measured {r['date']})", "",
              "Wall: the call as the integrator's wavefront form makes it (Python tracing of "
              "the query included: the observer's walk is traced for the rays a buffer hands "
              "on, about 2 ms per call whether or not a ray needs it); kernel: the execution "
              "time of the call's kernels (Dr.Jit's kernel history), what a megakernel frame "
              "pays, tracing once per frame.", "",
              "| variant | wall Mrays/s | / Embree | kernel Mrays/s | / Embree | / walk (kernel) "
              "| rays the buffer answers | answers differing from Embree | build ms | MB |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for name, v in c.items():
            b = r["builds"].get(name, {})
            tk = r["taken"].get(name)
            L.append(f"| {name} | {v:.3g} | {v / e:.3f} | {k[name]:.3g} | {k[name] / ek:.3f} | "
                     f"{k[name] / k['apit_fast walk']:.2f} | "
                     f"{'-' if tk is None else f'{tk:.2%}'} | {r['differ'][name]} | "
                     f"{b.get('build_ms', 0):.0f} | {b.get('bytes', 0) / 1e6:.1f} |")
        if r.get("frames"):
            fr = r["frames"]
            L += ["", f"A frame ({r['film']}^2, 1 spp, `apit_whitted` max_depth 2: camera rays "
                  "and the sun's shadow rays; megakernel; median of the interleaved frames), "
                  "and the pixels differing from Embree's image by more than 1e-4:", "",
                  "| backend | ms per frame | / Embree | pixels differing |", "|---|---:|---:|---:|"]
            for name, x in fr.items():
                L.append(f"| {name} | {x['ms']:.1f} | {x['ms'] / fr['mitsuba']['ms']:.2f} | "
                         f"{x['differ']} |")
        L.append("")
    return "\n".join(L) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--meshes", nargs="+", default=["bunny", "armadillo", "happy_buddha"])
    ap.add_argument("--rays", type=int, default=400_000)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--calls", type=int, default=2)
    ap.add_argument("--frames", type=int, default=5, help="timed frames per backend (0: none)")
    ap.add_argument("--film", type=int, default=256)
    ap.add_argument("--order", choices=("camera", "random"), default="camera",
                    help="receivers from the camera's rays in raster order, or from random "
                         "directions at the observer")
    ap.add_argument("--fresh", action="store_true")
    args = ap.parse_args(argv)
    mi.set_variant(ad.mitsuba_variant())
    rec = Records(REPORTS / "bench_parallel.json", ("scene", "resolution", "order"),
                  fresh=args.fresh)
    for mesh, V, F, info in meshes_in_boxes(args.meshes):
        if rec.done(scene=mesh, resolution=args.resolution, order=args.order):
            continue
        rec.add(measure(mesh, V, F, info, args))
        (REPORTS / "bench_parallel.md").write_text(markdown(rec, machine(ad.mitsuba_variant())))
    (REPORTS / "bench_parallel.md").write_text(markdown(rec, machine(ad.mitsuba_variant())))


if __name__ == "__main__":
    main()
