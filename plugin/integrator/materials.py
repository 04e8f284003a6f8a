"""BSDFs as the Whitted integrator sees them: classified by their flags, not their names.

Every BSDF a ray can meet (of top-level shapes and of the meshes inside shape groups) is
asked what it is through Mitsuba's interface, ``bsdf.flags()`` (``mi.BSDFFlags``):

- **delta** components (``DeltaReflection``, ``DeltaTransmission``, and ``Null``: the
  straight pass-through of ``thindielectric``'s transmission, of ``mask`` and ``null``): the
  path follows them;
- **smooth** components (``Diffuse`` / ``Glossy``, reflection or transmission): direct light
  through ``bsdf.eval``, and the path ends there.

A BSDF may have both (``plastic``; a ``blendbsdf`` of a diffuse and a conductor), and nested
BSDFs (``twosided``, ``blendbsdf``, ``bumpmap``, ``normalmap``) answer for their children, so
any BSDF works. A BSDF that chooses among its children (``blendbsdf``, ``mask``) is given a
random number for its choice, so that its delta branch is chosen in proportion to its weight.
Error (:class:`~.shapes.SceneElementError`, before rendering): a BSDF with no component.

One table row per BSDF (indexed by the BSDF's Dr.Jit registry id, so a hit on any shape, an
instanced one included, finds its row from ``si.bsdf()``) carries what the kernel cannot ask
the BSDF: whether the paper's Schlick Fresnel replaces its Fresnel term (the smooth
``dielectric``, the paper's glass, when ``fresnel='schlick'``) and then its ``eta`` and
constant specular weights.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import drjit as dr
import mitsuba as mi

from apit_mitsuba.intersection.shapes import SceneElementError, name_of, registry_id

F = mi.BSDFFlags

#: Components the path follows: delta lobes and the straight pass-through (``Null``).
DELTA = int(F.Delta) | int(F.Null)
#: The transmitted delta branch (refraction, or straight through).
DELTA_TRANSMISSION = int(F.DeltaTransmission) | int(F.Null)


def has_any(flags, mask):
    """Whether ``flags`` (an int, or a UInt32 array of ``bsdf.flags()``) has a bit of
    ``mask`` (a ``mi.BSDFFlags`` or a combination as int)."""
    return (flags & int(mask)) != 0

#: Class of the paper's glass: the one BSDF whose Fresnel term ``fresnel='schlick'``
#: replaces (a name, because Schlick is the paper's approximation of exactly this BSDF).
PAPER_DIELECTRIC = "SmoothDielectric"


@dataclass
class Material:
    """One BSDF instance and what the integrator needs to know about it."""
    bsdf: object
    row: int                         # its registry id (the table row)
    shapes: list = field(default_factory=list)   # labels of the shapes that use it
    flags: int = 0
    schlick: bool = False            # the paper's dielectric under fresnel='schlick'
    eta: float = 1.0                 # its n_inside / n_outside (schlick only)
    spec_r: tuple = (1.0, 1.0, 1.0)  # its constant specular weights (schlick only)
    spec_t: tuple = (1.0, 1.0, 1.0)

    def has(self, flag) -> bool:
        return bool(has_any(self.flags, flag))

    @property
    def delta(self) -> bool:
        return self.has(DELTA)

    @property
    def smooth(self) -> bool:
        return self.has(F.Smooth)

    @property
    def needs_choice(self) -> bool:
        """The delta branch taken depends on a random number (two delta lobes, or delta and
        smooth lobes mixed, as a blend may choose between its children)."""
        return self.has(DELTA_TRANSMISSION) or self.mixed

    @property
    def mixed(self) -> bool:
        """Delta and smooth components in one BSDF (``plastic``, a blend, a mask)."""
        return self.delta and self.smooth


def _rgb(value, what: str) -> tuple:
    a = np.asarray(value, dtype=np.float64).ravel()
    if a.size == 1:
        a = np.repeat(a, 3)
    if a.size != 3:
        raise SceneElementError(f"{what}: expected a scalar or RGB value, got {a.size} numbers")
    return tuple(float(x) for x in a)


def describe(bsdf, label: str, fresnel: str) -> Material:
    """Classify one BSDF (``label`` names the shape using it, for errors)."""
    flags = int(bsdf.flags())
    m = Material(bsdf=bsdf, row=registry_id(bsdf, mi.BSDFPtr), shapes=[label], flags=flags)
    if flags == 0:
        raise SceneElementError(
            f"shape {label}: BSDF {name_of(bsdf)} ({bsdf.class_name()}) has no component "
            f"(mi.BSDFFlags is empty), so it has no meaning for apit_whitted")
    if fresnel == "schlick" and bsdf.class_name() == PAPER_DIELECTRIC:
        params = mi.traverse(bsdf)
        keys = set(params.keys())
        m.schlick = True
        m.eta = float(np.asarray(params["eta"]).ravel()[0])
        for attr, key in (("spec_r", "specular_reflectance"),
                          ("spec_t", "specular_transmittance")):
            sub = {k for k in keys if k.startswith(key + ".")}
            if sub == {key + ".value"} and (
                    mi.is_rgb or np.asarray(params[key + ".value"]).size == 1):
                setattr(m, attr, _rgb(params[key + ".value"], f"{label}: {key}"))
            elif sub and not mi.is_rgb:
                raise SceneElementError(
                    f"shape {label}: dielectric {name_of(bsdf)} has a coloured {key} in the "
                    f"{mi.variant()} variant; the paper's Schlick Fresnel "
                    f"(fresnel='schlick') takes a uniform weight there, use fresnel='exact' "
                    f"(Mitsuba's own dielectric, any spectrum)")
            elif sub:
                raise SceneElementError(
                    f"shape {label}: dielectric {name_of(bsdf)} has a textured {key}; the "
                    f"paper's Schlick Fresnel (fresnel='schlick') is defined for constant "
                    f"weights, use fresnel='exact' (Mitsuba's own dielectric, any texture)")
    return m


def material_tables(materials: list) -> dict:
    """Dr.Jit tables indexed by BSDF registry id: ``schlick`` (Bool), ``eta`` (Float),
    ``spec_r`` / ``spec_t`` (Color3f in RGB variants; a Float, the uniform weight, in
    spectral and mono ones: see :func:`gather_weight`). At least two rows, so that Dr.Jit
    keeps each in memory rather than as a literal baked into the kernel."""
    n = max([m.row for m in materials] + [1]) + 1
    schlick = np.zeros(n, bool)
    eta = np.ones(n, np.float32)
    spec_r = np.ones((n, 3), np.float32)
    spec_t = np.ones((n, 3), np.float32)
    for m in materials:
        schlick[m.row] = m.schlick
        eta[m.row] = m.eta
        spec_r[m.row] = m.spec_r
        spec_t[m.row] = m.spec_t
    if mi.is_rgb:
        weights = {k: mi.Color3f(*[mi.Float(a[:, c]) for c in range(3)])
                   for k, a in (("spec_r", spec_r), ("spec_t", spec_t))}
    else:
        weights = {"spec_r": mi.Float(spec_r[:, 0]), "spec_t": mi.Float(spec_t[:, 0])}
    return {"schlick": mi.Bool(schlick), "eta": mi.Float(eta), **weights}


def gather_weight(table, row, active):
    """One row of a ``spec_r`` / ``spec_t`` table as ``mi.Spectrum`` (RGB: the row's colour;
    spectral and mono: its uniform weight at every wavelength)."""
    if mi.is_rgb:
        return dr.gather(mi.Color3f, table, row, active)
    return mi.Spectrum(dr.gather(mi.Float, table, row, active))
