"""The one place that decides which Dr.Jit backend apit runs on.

``APIT_VARIANT`` (environment) or :func:`set_backend` chooses ``"llvm"`` (default,
CPU) or ``"cuda"`` (GPU, when present). All kernels in :mod:`apit_drjit` are written
once against the array types returned by :func:`types`, so the same code runs on both.
The AD array flavour is used so that arrays pass to and from Mitsuba without copies
(``mi.Float`` is ``drjit.llvm.ad.Float`` in ``llvm_ad_rgb``).
"""
from __future__ import annotations

import os
import types as _types

from .llvm_select import ensure_libllvm

ensure_libllvm()

import drjit as dr  # noqa: E402  (must come after ensure_libllvm)

_BACKEND: str | None = None
_MODULES = {"llvm": "drjit.llvm.ad", "cuda": "drjit.cuda.ad"}


def cuda_available() -> bool:
    """True when Dr.Jit can reach a CUDA device (False on machines without a GPU)."""
    try:
        return bool(dr.has_backend(dr.JitBackend.CUDA))
    except Exception:
        return False


def set_backend(name: str) -> None:
    """Choose ``"llvm"`` or ``"cuda"``; ``"cuda"`` without a GPU is a clear error."""
    global _BACKEND
    if name not in _MODULES:
        raise ValueError(f"apit backend {name!r}: expected one of {sorted(_MODULES)}")
    if name == "cuda" and not cuda_available():
        raise RuntimeError("APIT_VARIANT=cuda asked for, but Dr.Jit finds no CUDA device here")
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
