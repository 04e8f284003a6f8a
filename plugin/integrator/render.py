"""Progressive rendering with timings and kernel statistics.

:func:`render_progressive` renders ``spp`` samples per pixel as ``spp / spp_per_frame`` frames
(one ``mi.render`` call each, with its own seed) and averages them, as an interactive
accumulative renderer would. Frame ``f`` of a render with seed ``s`` uses the Mitsuba seed
:func:`frame_seed` ``(s, f)``, so two renders with the same seed and sample count trace the
same camera rays and draw the same random numbers, whatever their backend.

Timings (milliseconds, wall clock, after ``dr.sync_thread()``):

- ``build_ms``: the backend's structure build (0 for ``mitsuba``, whose Embree BVH is built
  by ``mi.load_*``);
- ``compile_ms``: Dr.Jit code generation + LLVM/OptiX compilation of the first frame's
  kernels, from ``dr.kernel_history()`` (near 0 when the kernel came from Dr.Jit's cache);
- ``render_ms``: all frames, compile included;
- ``ms_per_frame``: the mean of the frames after the first (the first one compiles).

Kernel size is the operation count Dr.Jit reports for the largest kernel of the first frame
(the render kernel: camera rays, the whole path loop and the film write).
"""
from __future__ import annotations

import json
import platform
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

import drjit as dr
import mitsuba as mi

from apit_mitsuba.comparison import images
from apit_mitsuba import scenes


def frame_seed(seed: int, frame: int) -> int:
    """Mitsuba seed of frame ``frame`` of a render seeded ``seed`` (32-bit, distinct per pair
    for ``seed < 65536`` and ``frame < 65537``)."""
    return (int(seed) * 65537 + int(frame)) & 0xFFFFFFFF


@dataclass
class KernelInfo:
    """What Dr.Jit reported about the kernels one frame launched."""
    ops: int = 0               # operation count of the largest kernel
    kernels: int = 0           # JIT kernels launched
    compile_ms: float = 0.0    # code generation + backend compilation
    cache: str = "none"        # "compiled", "memory" or "disk" (where the largest came from)

    def as_dict(self) -> dict:
        return {"ops": self.ops, "kernels": self.kernels, "compile_ms": self.compile_ms,
                "cache": self.cache}


def _kernel_info(history) -> KernelInfo:
    jit = [k for k in history if k.get("type") == dr.KernelType.JIT]
    if not jit:
        return KernelInfo()
    big = max(jit, key=lambda k: k.get("operation_count", 0))
    cache = ("disk" if big.get("cache_disk") else "memory" if big.get("cache_hit")
             else "compiled")
    compile_ms = sum(float(k.get("codegen_time", 0.0)) + float(k.get("backend_time", 0.0))
                     for k in jit)
    return KernelInfo(ops=int(big.get("operation_count", 0)), kernels=len(jit),
                      compile_ms=compile_ms, cache=cache)


class _History:
    """Context manager that records Dr.Jit's kernel history while it is open."""

    def __enter__(self):
        dr.sync_thread()
        self._was = dr.flag(dr.JitFlag.KernelHistory)
        dr.kernel_history_clear()
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        return self

    def __exit__(self, *exc):
        dr.sync_thread()
        self.history = dr.kernel_history()
        dr.set_flag(dr.JitFlag.KernelHistory, self._was)
        return False


@dataclass
class RenderResult:
    """An accumulated image and how it was made."""
    image: np.ndarray            # (H, W, 3) float32, linear RGB (mono variants: grey)
    spp: int
    frames: int
    spp_per_frame: int
    seed: int
    build_ms: float
    compile_ms: float
    render_ms: float
    ms_per_frame: float
    frame_ms: list
    kernel: KernelInfo
    left_out: list
    stats: dict = field(default_factory=dict)
    #: (H, W) uint64 per-pixel combination of every frame's hit signature (the film's mean
    #: over that frame's samples), equal between two renders exactly where all hits agreed
    #: (``hit_signature=true``), else None
    signature: np.ndarray | None = None
    #: (H, W) per-pixel mean over samples of the paper's cost measure (``complexity=true``)
    complexity: np.ndarray | None = None
    #: closest-hit rays of this render that stopped at the A-PIT walk's step cap (their
    #: answer may be wrong; 0 for backends without a cap)
    capped: int = 0
    #: with ``freeze``: how many times the frame was traced and recorded (1 when every
    #: later frame was a replay); 0 without
    recordings: int = 0


def prepare_timed(integrator, scene: mi.Scene, sensor=None) -> float:
    """``integrator.prepare(scene, sensor)``; the structure's build time in ms when this call
    built it, 0 when it kept the one it had (or the backend has none)."""
    builds_before = getattr(integrator.backend, "builds", 0)
    integrator.prepare(scene, sensor)
    built_now = getattr(integrator.backend, "builds", 0) != builds_before
    return float(integrator.backend.build_ms) if built_now else 0.0


def render_progressive(scene: mi.Scene, integrator, spp: int, spp_per_frame: int = 1,
                       seed: int = 0, progress: Callable[[int], None] | None = None,
                       sensor: int = 0, freeze: bool = False) -> RenderResult:
    """Render ``spp`` samples per pixel in frames of ``spp_per_frame`` and average them.

    ``freeze``: the frames through :class:`.frozen.FrozenFrames` (the first traced and
    recorded, the others replayed without tracing; the same image).

    ``integrator`` is an ``apit_whitted`` instance (``mi.load_dict({"type":
    "apit_whitted", ...})``); its structure is built (or reused) before the first frame so
    that the build is timed apart. ``progress(n, capped)`` is called after each frame with
    the number of frames done and the capped rays so far (see :attr:`RenderResult.capped`;
    a render with capped rays also warns).
    """
    spp, spp_per_frame = int(spp), int(spp_per_frame)
    if spp < 1 or spp_per_frame < 1:
        raise ValueError("spp and spp_per_frame must be >= 1")
    if spp % spp_per_frame:
        raise ValueError(f"spp={spp} is not a multiple of spp_per_frame={spp_per_frame}")
    frames = spp // spp_per_frame

    build_ms = prepare_timed(integrator, scene, sensor)
    integrator.backend.reset_capped()

    names = list(integrator.aov_names())
    sig_channel = sig_acc = None
    if "hit_signature" in names:
        sig_channel = -len(names) + names.index("hit_signature")
    acc = None
    frame_ms = []
    kernel = KernelInfo()
    if freeze:
        from .frozen import FrozenFrames

        frozen = FrozenFrames(integrator)

        def render(f):
            return frozen(scene, frame_seed(seed, f), spp_per_frame, sensor)
    else:
        def render(f):
            return mi.render(scene, integrator=integrator, sensor=sensor,
                             seed=frame_seed(seed, f), spp=spp_per_frame)
    t_all = time.perf_counter()
    for f in range(frames):
        t0 = time.perf_counter()
        if f == 0:
            with _History() as h:
                img = render(f)
                acc = mi.TensorXf(img)
                dr.eval(acc)
            kernel = _kernel_info(h.history)
        else:
            img = render(f)
            acc = acc + img
            dr.eval(acc)
        dr.sync_thread()
        frame_ms.append((time.perf_counter() - t0) * 1e3)
        if sig_channel is not None:
            # Combined per frame in 64-bit integers: a float32 sum of 24-bit hashes over
            # frames would round away their low bits.
            frame_sig = np.asarray(img, np.float64)[:, :, sig_channel].astype(np.uint64)
            sig_acc = frame_sig if sig_acc is None else sig_acc * np.uint64(1000003) + frame_sig
        if progress is not None:
            progress(f + 1, int(integrator.backend.capped))
    render_ms = (time.perf_counter() - t_all) * 1e3
    capped = int(integrator.backend.capped)
    if capped:
        warnings.warn(f"apit_whitted: {capped} ray(s) of this render reached the "
                      f"{integrator.backend_name} walk's frustum-step cap; their hits may be "
                      f"wrong (see RenderResult.capped)", RuntimeWarning, stacklevel=2)
    if frames > 1:
        ms_per_frame = float(np.mean(frame_ms[1:]))
    else:
        ms_per_frame = max(frame_ms[0] - kernel.compile_ms, 0.0)
    pixels = np.array(acc, dtype=np.float32)
    # The film's colour channels come first, the AOVs last; a mono variant's film has one
    # (luminance) channel, shown as grey RGB.
    colour = pixels[:, :, :pixels.shape[2] - len(names)]
    image = (colour[:, :, :3] if colour.shape[2] >= 3
             else np.repeat(colour[:, :, :1], 3, axis=2)) / frames

    def aov(name):
        if name not in names:
            return None
        return pixels[:, :, pixels.shape[2] - len(names) + names.index(name)] / frames

    signature = sig_acc
    return RenderResult(image=image, spp=spp, frames=frames, spp_per_frame=spp_per_frame,
                        seed=int(seed), build_ms=build_ms, compile_ms=kernel.compile_ms,
                        render_ms=render_ms, ms_per_frame=ms_per_frame, frame_ms=frame_ms,
                        kernel=kernel, left_out=integrator.left_out,
                        stats=dict(integrator.backend.stats), signature=signature,
                        complexity=aov("complexity"), capped=capped,
                        recordings=frozen.recordings if freeze else 0)


def full_kernel_ops(scene: mi.Scene, integrator, sensor: int = 0) -> KernelInfo:
    """Kernel statistics of the same integrator with ``specialize=false`` (nothing left out).

    It shares ``integrator``'s backend (no second structure build) and renders one frame at
    1 spp whose image is thrown away.
    """
    full = mi.load_dict({
        "type": "apit_whitted", "backend": integrator.backend_name,
        "resolution": integrator.resolution, "max_depth": integrator.max_depth,
        "fresnel": integrator.fresnel, "split_depth": integrator.split_depth,
        "loop": integrator.loop, "specialize": False, "rr_depth": integrator.rr_depth,
        "mis": integrator.mis, "tessellate": integrator.tessellate})
    full._proxy = integrator._proxy
    full.backend = integrator.backend
    full.prepare(scene)
    with _History() as h:
        img = mi.render(scene, integrator=full, sensor=sensor, seed=0, spp=1)
        dr.eval(img)
    return _kernel_info(h.history)


def make_integrator(backend: str = "apit", resolution: int = 128, max_depth: int = 8,
                    fresnel: str = "schlick", split_depth: int = 0, center=None,
                    specialize: bool = True, loop: str = "symbolic",
                    hit_signature: bool = False, complexity: bool = False,
                    cutoff: float = 0.0, rr_depth: int = 5, mis: bool = True,
                    tessellate: float = 0.0):
    """An ``apit_whitted`` integrator with these settings (see its parameter table)."""
    d = {"type": "apit_whitted", "backend": backend, "resolution": int(resolution),
         "max_depth": int(max_depth), "fresnel": fresnel, "split_depth": int(split_depth),
         "specialize": bool(specialize), "loop": loop, "hit_signature": bool(hit_signature),
         "complexity": bool(complexity), "cutoff": float(cutoff), "rr_depth": int(rr_depth),
         "mis": bool(mis), "tessellate": float(tessellate)}
    if center is not None:
        d["center"] = mi.ScalarPoint3f(*[float(c) for c in center])
    return mi.load_dict(d)


#: What ``apit_whitted`` takes from a scene file's own ``<integrator>`` when the caller does
#: not set it: the depth rules of any integrator (Mitsuba's ``path``, ``direct`` ...
#: share them), and every parameter of a file's own ``apit_whitted``.
FROM_ANY_INTEGRATOR = ("max_depth", "rr_depth")
FROM_APIT_WHITTED = ("backend", "resolution", "max_depth", "rr_depth", "fresnel",
                     "split_depth", "mis", "loop", "tessellate", "specialize")
#: The values used where neither the caller nor the file says.
RENDER_DEFAULTS = {"backend": "apit", "resolution": 128, "max_depth": 8, "rr_depth": 5,
                   "fresnel": "schlick", "split_depth": 0, "mis": True, "loop": "symbolic",
                   "tessellate": None, "specialize": True, "spp": 16}


def resolve_settings(given: dict, file_integrator: dict | None, file_spp: int | None) -> dict:
    """The render settings: ``given`` (the caller's, None = not given) first, then the scene
    file's integrator (``{"type": ..., name: value}`` as Mitsuba's loader read it, after
    ``-D``), then :data:`RENDER_DEFAULTS`. ``spp`` not given is the file's sampler's
    ``sample_count`` (as ``mitsuba`` renders it), for XML scenes."""
    out = {}
    fi = dict(file_integrator or {})
    keys = FROM_APIT_WHITTED if fi.get("type") == "apit_whitted" else FROM_ANY_INTEGRATOR
    for name, default in RENDER_DEFAULTS.items():
        if given.get(name) is not None:
            out[name] = given[name]
        elif name in keys and name in fi:
            out[name] = fi[name]
        elif name == "spp" and file_spp is not None:
            out[name] = int(file_spp)
        else:
            out[name] = default
    if out["tessellate"] in (0, 0.0):
        out["tessellate"] = None
    return out


def render_to_files(scene: str, out: str | Path, backend: str | None = None,
                    resolution: int | None = None, spp: int | None = None,
                    spp_per_frame: int = 1, max_depth: int | None = None, seed: int = 0,
                    fresnel: str | None = None, split_depth: int | None = None, center=None,
                    film=None, specialize: bool | None = None,
                    compare_full_kernel: bool = True, progress: bool = True,
                    loaded_scene: mi.Scene | None = None, rr_depth: int | None = None,
                    mis: bool | None = None, tessellate: float | None = None,
                    defines: dict | None = None, loop: str | None = None,
                    sensor: int = 0, threads: int | None = None,
                    freeze: bool = False) -> dict:
    """Render and write ``OUT.exr``, ``OUT.png`` and ``OUT.json``; returns the JSON dict
    (plus the image under the key ``"_image"``, not written to the JSON).

    ``defines`` set parameters an XML scene (or its includes) declares (``apit render -D``);
    a setting left None comes from the XML file's own integrator where it has it (its
    ``max_depth``, ``-D max_depth=3`` included) and ``spp`` from its sampler
    (:func:`resolve_settings`), else from :data:`RENDER_DEFAULTS`. ``tessellate`` turns
    analytic shapes into meshes first (:mod:`apit_mitsuba.intersection.tessellate`);
    ``sensor`` is the index of the scene's sensor to render (``-s``); ``threads`` the
    number of Dr.Jit CPU threads while the structure is built and the frames render
    (``-t``; :func:`dr_threads`); ``freeze`` records the frame once and replays it
    (:mod:`.frozen`; ``--freeze``). The scene is checked
    (:func:`.plan.plan_scene`) before anything renders, so an unsupported element is one
    :class:`~.shapes.SceneElementError` naming it. Rays that reached the A-PIT walk's step
    cap are counted (``capped_rays``) and warned about."""
    out = Path(out)
    if out.suffix.lower() != ".exr":
        out = out.with_suffix(".exr")
    t_load = time.perf_counter()
    width, height = (film if film is not None else (None, None))
    file_settings: dict = {}
    if loaded_scene is not None:
        sc = loaded_scene
    elif scenes.scene_path(scene) is not None:
        path = scenes.scene_path(scene)
        sc = scenes.load_scene(scene, width, height, **(defines or {}))
        file_settings = scenes.file_integrator(path, scenes.xml_values(
            path, width, height, defines or {}))
    else:
        sc = scenes.load_scene(scene, width, height, **(defines or {}))
    sensors = sc.sensors()
    if not 0 <= int(sensor) < len(sensors):
        raise ValueError(f"sensor index {sensor} is out of range: the scene has "
                         f"{len(sensors)} sensor(s), indices 0 to {len(sensors) - 1}")
    file_spp = (sensors[sensor].sampler().sample_count() if scenes.scene_path(scene)
                is not None else None)
    st = resolve_settings({"backend": backend, "resolution": resolution, "max_depth": max_depth,
                           "rr_depth": rr_depth, "fresnel": fresnel,
                           "split_depth": split_depth, "mis": mis, "loop": loop,
                           "tessellate": tessellate, "specialize": specialize, "spp": spp},
                          file_settings, file_spp)
    backend, resolution, max_depth, rr_depth = (st["backend"], st["resolution"],
                                                st["max_depth"], st["rr_depth"])
    fresnel, split_depth, mis, loop = st["fresnel"], st["split_depth"], st["mis"], st["loop"]
    tessellate, specialize, spp = st["tessellate"], st["specialize"], st["spp"]
    if spp % spp_per_frame:
        raise ValueError(f"spp={spp} is not a multiple of spp_per_frame={spp_per_frame}")
    if tessellate:
        from apit_mitsuba.intersection.tessellate import tessellate_scene

        sc = tessellate_scene(sc, tessellate)
    load_ms = (time.perf_counter() - t_load) * 1e3
    if center is None and sensor != 0:
        from apit_mitsuba.intersection.backends import sensor_position

        center = sensor_position(sc, sensor)
    integ = make_integrator(backend, resolution, max_depth, fresnel, split_depth, center,
                            specialize, loop=loop, rr_depth=rr_depth, mis=mis)
    with dr_threads(threads):
        return _render_files(sc, integ, scene, out, st, spp_per_frame, seed, sensor, progress,
                             compare_full_kernel, load_ms, defines, file_settings, freeze)


class dr_threads:
    """Context: Dr.Jit's CPU thread pool has ``count`` threads inside, its old size after
    (None: unchanged). Set after the scene is loaded, not before: with a pool of one
    thread, Mitsuba 3.9.1's bitmap reading and writing (an envmap, a texture) waits
    forever, while rendering works."""

    def __init__(self, count: int | None):
        self.count = count

    def __enter__(self):
        self.old = dr.thread_count()
        if self.count is not None:
            if int(self.count) < 1:
                raise ValueError(f"threads must be >= 1, got {self.count}")
            dr.set_thread_count(int(self.count))
        return self

    def __exit__(self, *exc):
        if self.count is not None:
            dr.set_thread_count(self.old)
        return False


def _render_files(sc, integ, scene, out, st, spp_per_frame, seed, sensor, progress,
                  compare_full_kernel, load_ms, defines, file_settings,
                  freeze: bool = False) -> dict:
    """:func:`render_to_files` after loading: render, write, report."""
    backend, resolution, max_depth, rr_depth = (st["backend"], st["resolution"],
                                                st["max_depth"], st["rr_depth"])
    fresnel, split_depth, mis, loop = st["fresnel"], st["split_depth"], st["mis"], st["loop"]
    tessellate, specialize, spp = st["tessellate"], st["specialize"], st["spp"]
    # Errors about the scene here, before any render; the structure is built here too, so
    # its time is this call's (render_progressive then reuses it).
    build_ms = prepare_timed(integ, sc, sensor)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=spp // spp_per_frame, desc=f"{Path(str(scene)).stem}/{backend}",
                   unit="frame", file=sys.stderr, leave=False)
    try:
        def step(n, capped):
            bar.set_postfix_str(f"capped rays {capped}", refresh=False)
            bar.update(1)

        res = render_progressive(sc, integ, spp, spp_per_frame, seed,
                                 progress=step if bar else None, sensor=sensor,
                                 freeze=freeze)
    finally:
        if bar is not None:
            bar.close()

    kernel = res.kernel.as_dict()
    if compare_full_kernel:
        full = full_kernel_ops(sc, integ, sensor=sensor)
        kernel["ops_full"] = full.ops
        kernel["compile_ms_full"] = full.compile_ms
        kernel["ops_saved_fraction"] = (1.0 - res.kernel.ops / full.ops) if full.ops else None

    h, w = res.image.shape[:2]
    info = {
        "scene": str(scene),
        "film": [w, h],
        "backend": backend,
        "loop": loop,
        "resolution": int(resolution) if backend != "mitsuba" else None,
        "spp": res.spp,
        "spp_per_frame": res.spp_per_frame,
        "frames": res.frames,
        "seed": res.seed,
        "max_depth": int(max_depth),
        "rr_depth": int(rr_depth),
        "mis": bool(mis),
        "tessellate": tessellate,
        "defines": dict(defines or {}),
        "sensor": int(sensor),
        "from_file_integrator": {k: v for k, v in file_settings.items()},
        "capped_rays": res.capped,
        "frozen": bool(freeze), "recordings": res.recordings,
        "fresnel": fresnel,
        "split_depth": int(split_depth),
        "specialize": bool(specialize),
        "variant": mi.variant(),
        "load_ms": load_ms,
        "build_ms": build_ms + res.build_ms,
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
