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

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

import drjit as dr
import mitsuba as mi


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
    image: np.ndarray            # (H, W, 3) float32, linear RGB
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


def render_progressive(scene: mi.Scene, integrator, spp: int, spp_per_frame: int = 1,
                       seed: int = 0, progress: Callable[[int], None] | None = None,
                       sensor: int = 0) -> RenderResult:
    """Render ``spp`` samples per pixel in frames of ``spp_per_frame`` and average them.

    ``integrator`` is an ``apit_whitted`` instance (``mi.load_dict({"type":
    "apit_whitted", ...})``); its structure is built (or reused) before the first frame so
    that the build is timed apart. ``progress(n)`` is called after each frame with the
    number of frames done.
    """
    spp, spp_per_frame = int(spp), int(spp_per_frame)
    if spp < 1 or spp_per_frame < 1:
        raise ValueError("spp and spp_per_frame must be >= 1")
    if spp % spp_per_frame:
        raise ValueError(f"spp={spp} is not a multiple of spp_per_frame={spp_per_frame}")
    frames = spp // spp_per_frame

    builds_before = getattr(integrator.backend, "builds", 0)
    integrator.prepare(scene)
    built_now = getattr(integrator.backend, "builds", 0) != builds_before
    build_ms = float(integrator.backend.build_ms) if built_now else 0.0

    names = list(integrator.aov_names())
    sig_channel = sig_acc = None
    if "hit_signature" in names:
        sig_channel = -len(names) + names.index("hit_signature")
    acc = None
    frame_ms = []
    kernel = KernelInfo()
    t_all = time.perf_counter()
    for f in range(frames):
        t0 = time.perf_counter()
        if f == 0:
            with _History() as h:
                img = mi.render(scene, integrator=integrator, sensor=sensor,
                                seed=frame_seed(seed, f), spp=spp_per_frame)
                acc = mi.TensorXf(img)
                dr.eval(acc)
            kernel = _kernel_info(h.history)
        else:
            img = mi.render(scene, integrator=integrator, sensor=sensor,
                            seed=frame_seed(seed, f), spp=spp_per_frame)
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
            progress(f + 1)
    render_ms = (time.perf_counter() - t_all) * 1e3
    if frames > 1:
        ms_per_frame = float(np.mean(frame_ms[1:]))
    else:
        ms_per_frame = max(frame_ms[0] - kernel.compile_ms, 0.0)
    pixels = np.array(acc, dtype=np.float32)
    image = pixels[:, :, :3] / frames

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
                        complexity=aov("complexity"))


def full_kernel_ops(scene: mi.Scene, integrator, sensor: int = 0) -> KernelInfo:
    """Kernel statistics of the same integrator with ``specialize=false`` (nothing left out).

    It shares ``integrator``'s backend (no second structure build) and renders one frame at
    1 spp whose image is thrown away.
    """
    full = mi.load_dict({
        "type": "apit_whitted", "backend": integrator.backend_name,
        "resolution": integrator.resolution, "max_depth": integrator.max_depth,
        "fresnel": integrator.fresnel, "split_depth": integrator.split_depth,
        "loop": integrator.loop, "specialize": False})
    full.backend = integrator.backend
    full.prepare(scene)
    with _History() as h:
        img = mi.render(scene, integrator=full, sensor=sensor, seed=0, spp=1)
        dr.eval(img)
    return _kernel_info(h.history)
