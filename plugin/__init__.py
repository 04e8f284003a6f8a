"""apit_mitsuba: the Mitsuba 3 side of apit (integrator, backends, scenes, CLI).

Importing this package first lets :mod:`apit_drjit` choose a working libLLVM, then selects
the Mitsuba variant that :func:`apit_drjit.mitsuba_variant` names (unless a compatible one
is already set) and registers the ``apit_whitted`` integrator, so that afterwards::

    import apit_mitsuba            # before mitsuba / drjit
    import mitsuba as mi
    scene = mi.load_dict(apit_mitsuba.scenes.scene_dict("default"))
    img = mi.render(scene, integrator=mi.load_dict({"type": "apit_whitted", "backend": "apit"}))

works, as do XML files with ``<integrator type="apit_whitted">``.
"""
from __future__ import annotations

import apit_drjit  # noqa: F401  (chooses libLLVM before Dr.Jit loads)

import mitsuba as mi  # noqa: E402

#: Mitsuba variants this package runs on: the JIT, AD-capable RGB ones (LLVM or CUDA).
SUPPORTED_VARIANTS = ("llvm_ad_rgb", "cuda_ad_rgb")


def use_variant() -> str:
    """Set the Mitsuba variant (if none is set yet) and register the integrator.

    A variant already chosen by the caller is kept when it is one of
    :data:`SUPPORTED_VARIANTS`; any other is a clear error. Returns the variant name.
    Call it again after switching variants (registration is per variant).
    """
    current = mi.variant()
    if current is None:
        mi.set_variant(apit_drjit.mitsuba_variant())
    elif current not in SUPPORTED_VARIANTS:
        raise RuntimeError(
            f"apit_mitsuba needs one of the Mitsuba variants {SUPPORTED_VARIANTS}, "
            f"but {current!r} is set")
    from .integrator import whitted

    whitted.register()
    return mi.variant()


use_variant()

from . import scenes  # noqa: E402,F401
from .intersection import backends  # noqa: E402,F401
