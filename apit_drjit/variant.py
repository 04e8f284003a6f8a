"""The one place that decides which Dr.Jit backend apit runs on.

``APIT_VARIANT`` (environment) or :func:`set_backend` chooses ``"llvm"`` (default,
CPU) or ``"cuda"`` (GPU, when present). All kernels in :mod:`apit_drjit` are written
once against the array types returned by :func:`types`, so the same code runs on both.
The AD array flavour is used so that arrays pass to and from Mitsuba without copies
(``mi.Float`` is ``drjit.llvm.ad.Float`` in ``llvm_ad_rgb``).

``APIT_LLVM_VECTOR_WIDTH`` (environment, read once at import): the LLVM backend's packet width
(4, 8 or 16 lanes), what Mitsuba's ``mitsuba -V`` sets; unset, Dr.Jit's own choice (the
host's widest vector registers: 8 on AVX2, 16 on AVX-512). Dr.Jit 1.5 has no Python call for
it, so it is set through Dr.Jit-core's ``jit_llvm_set_target`` (CPU and features kept as
detected). :func:`packet_width` reports the width in use, read back from Dr.Jit.
"""
from __future__ import annotations

import ctypes
import glob
import os
import types as _types
import warnings

from .llvm_select import ensure_libllvm

ensure_libllvm()

import drjit as dr  # noqa: E402  (must come after ensure_libllvm)

_BACKEND: str | None = None
_MODULES = {"llvm": "drjit.llvm.ad", "cuda": "drjit.cuda.ad"}


def cuda_status() -> tuple[bool, str]:
    """``(available, why)``: whether Dr.Jit can reach a CUDA device, and in words why not:
    no CUDA backend here (no driver or no device: Dr.Jit says so itself), or the error Dr.Jit
    raised while looking (a broken driver, say), which is not the same thing."""
    try:
        ok = bool(dr.has_backend(dr.JitBackend.CUDA))
    except Exception as e:  # noqa: BLE001  (reported, with its type, never swallowed)
        return False, f"error while initialising Dr.Jit's CUDA backend: {type(e).__name__}: {e}"
    return ok, "available" if ok else "no CUDA backend (Dr.Jit finds no CUDA driver or device)"


def cuda_available() -> bool:
    """True when Dr.Jit can reach a CUDA device (False on machines without a GPU). Where
    looking raised an error (not merely found nothing), that error is given as a warning."""
    ok, why = cuda_status()
    if not ok and why.startswith("error"):
        warnings.warn(why, RuntimeWarning, stacklevel=2)
    return ok


def set_backend(name: str) -> None:
    """Choose ``"llvm"`` or ``"cuda"``; ``"cuda"`` without a GPU is a clear error."""
    global _BACKEND
    if name not in _MODULES:
        raise ValueError(f"apit backend {name!r}: expected one of {sorted(_MODULES)}")
    if name == "cuda":
        ok, why = cuda_status()
        if not ok:
            raise RuntimeError(f"APIT_VARIANT=cuda asked for, but {why}")
    _BACKEND = name


def backend() -> str:
    """The chosen backend name, ``"llvm"`` unless ``APIT_VARIANT`` or :func:`set_backend` says otherwise."""
    global _BACKEND
    if _BACKEND is None:
        set_backend(os.environ.get("APIT_VARIANT", "llvm").lower())
    return _BACKEND  # type: ignore[return-value]


def mitsuba_variant() -> str:
    """The Mitsuba variant matching the backend (RGB, AD-capable)."""
    return f"{backend()}_ad_rgb"


def types() -> _types.ModuleType:
    """The Dr.Jit array module of the chosen backend (``drjit.llvm.ad`` or ``drjit.cuda.ad``)."""
    import importlib

    return importlib.import_module(_MODULES[backend()])


# --- The LLVM backend's packet width ------------------------------------------------------

#: Widths ``APIT_LLVM_VECTOR_WIDTH`` accepts: the ray packets Embree offers (rtcIntersect4/8/16),
#: which Mitsuba's LLVM ray tracing calls at Dr.Jit's width.
LLVM_VECTOR_WIDTHS = (4, 8, 16)


def _drjit_core():
    """Dr.Jit-core's shared library (already loaded by ``import drjit``), for the calls Dr.Jit
    1.5 does not bind in Python. Its functions have C++ names (Itanium ABI: Linux, macOS)."""
    here = os.path.dirname(dr.__file__)
    found = sorted(glob.glob(os.path.join(here, "libdrjit-core.*")))
    if not found:
        raise RuntimeError(f"libdrjit-core not found beside drjit ({here})")
    return ctypes.CDLL(found[0])


def _llvm_fn(name, restype, argtypes=()):
    f = getattr(_drjit_core(), name)
    f.restype, f.argtypes = restype, list(argtypes)
    return f


def set_llvm_vector_width(width: int) -> None:
    """Make the LLVM backend compile kernels for ``width``-lane packets (CPU and features as
    detected); kernels compiled before keep theirs, so call it before any work."""
    if int(width) not in LLVM_VECTOR_WIDTHS:
        raise ValueError(f"APIT_LLVM_VECTOR_WIDTH={width!r}: expected one of {LLVM_VECTOR_WIDTHS}")
    if not dr.has_backend(dr.JitBackend.LLVM):
        raise RuntimeError("a vector width was asked for, but Dr.Jit's LLVM backend is not available")
    cpu = _llvm_fn("_Z19jit_llvm_target_cpuv", ctypes.c_char_p)()
    features = _llvm_fn("_Z24jit_llvm_target_featuresv", ctypes.c_char_p)()
    _llvm_fn("_Z19jit_llvm_set_targetPKcS0_j", None,
             (ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32))(cpu, features, int(width))
    got = packet_width("llvm")
    if got != int(width):
        raise RuntimeError(f"asked Dr.Jit's LLVM backend for {width} lanes, it reports {got}")


def packet_width(name: str | None = None) -> int:
    """Lanes per SIMD packet that the backend ``name`` (default: the chosen one) runs kernels
    with, as Dr.Jit reports it (LLVM: ``jit_llvm_vector_width``, set by
    ``APIT_LLVM_VECTOR_WIDTH`` or detected from the CPU); CUDA: a warp, 32 threads."""
    name = name or backend()
    if name == "cuda":
        return 32
    dr.has_backend(dr.JitBackend.LLVM)          # initialises the backend (its width with it)
    return int(_llvm_fn("_Z21jit_llvm_vector_widthv", ctypes.c_uint32)())


#: ``APIT_LLVM_VECTOR_WIDTH`` as read at import (None: not set).
LLVM_VECTOR_WIDTH = int(os.environ["APIT_LLVM_VECTOR_WIDTH"]) if os.environ.get(
    "APIT_LLVM_VECTOR_WIDTH") else None
if LLVM_VECTOR_WIDTH is not None:
    set_llvm_vector_width(LLVM_VECTOR_WIDTH)
