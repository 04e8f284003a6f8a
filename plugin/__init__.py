"""apit_mitsuba: the Mitsuba 3 side of apit (integrator, backends, scenes, CLI).

Importing this package first lets :mod:`apit_drjit` choose a working libLLVM, then selects
the Mitsuba variant that :func:`apit_drjit.mitsuba_variant` names (unless one is already
set: the user's choice is kept) and registers the ``apit_whitted`` integrator in it and in
every variant set later, so that afterwards::

    import apit_mitsuba            # before mitsuba / drjit
    import mitsuba as mi
    scene = mi.load_dict(apit_mitsuba.scenes.scene_dict("default"))
    img = mi.render(scene, integrator=mi.load_dict({"type": "apit_whitted", "backend": "apit"}))

works, as do XML files with ``<integrator type="apit_whitted">``.
"""
from __future__ import annotations

import apit_drjit  # noqa: F401  (chooses libLLVM before Dr.Jit loads)

import mitsuba as mi  # noqa: E402

def use_variant() -> str:
    """Set the Mitsuba variant (only if none is set yet) and register the integrator.

    A variant the caller chose is kept, whichever it is: ``apit_whitted`` runs in every
    JIT variant (``llvm_ad_rgb``, ``llvm_ad_spectral``, ``llvm_ad_mono``, their ``cuda_``
    forms) and is registered again by Mitsuba's variant callback whenever the variant
    changes (``mi.set_variant`` after this import); in a scalar or polarized variant,
    loading it is a clear error (:func:`.integrator.whitted.variant_problem`). Returns the
    variant name.
    """
    if mi.variant() is None:
        mi.set_variant(apit_drjit.mitsuba_variant())
    from .integrator import whitted

    whitted.register()
    if not getattr(use_variant, "_hooked", False):
        mi.detail.add_variant_callback(_on_variant_change)
        use_variant._hooked = True
    return mi.variant()


def _on_variant_change(old: str | None, new: str | None) -> None:
    """Mitsuba's variant callback: ``apit_whitted`` exists in the new variant too."""
    if new is not None:
        from .integrator import whitted

        whitted.register()


use_variant()

from . import scenes  # noqa: E402,F401
from .intersection import backends  # noqa: E402,F401
