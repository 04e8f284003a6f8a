"""What a scene needs from the Whitted kernel, decided in Python before the kernel is traced.

:func:`plan_scene` walks the scene once per frame: its meshes (:mod:`apit_mitsuba.intersection.shapes`), BSDFs
(:mod:`.materials`) and emitters (:mod:`.lights`), and raises
:class:`~.shapes.SceneElementError` (an :class:`UnsupportedSceneError`) naming the element's
id and type for anything the integrator cannot render, before anything is rendered. The
resulting :class:`ScenePlan` switches parts of the kernel on and off (trace-time
specialisation, as Mitsuba's ``direct_py`` does with ``dr.hint(..., mode='scalar')``); what
it left out is listed in :attr:`ScenePlan.left_out` and measured by the CLI as Dr.Jit
operation counts against the kernel traced with ``specialize=false``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import mitsuba as mi

from . import materials as mat
from .lights import LightPlan, plan_lights
from apit_mitsuba.intersection.shapes import SceneElementError, name_of, scene_parts

#: The error every unsupported scene element raises (a ``ValueError``).
UnsupportedSceneError = SceneElementError


@dataclass
class ScenePlan:
    """Everything the kernel is specialised on, computed before tracing."""
    materials: list
    lights: LightPlan
    parts: list
    refraction: bool       # some BSDF has a delta transmission (split: a second branch)
    shadow: bool           # direct light at smooth components
    bounce: bool           # the path follows delta components beyond the first hit
    split: bool            # both delta branches at the first split_depth vertices
    emission: bool         # rays may hit emitters (area lights, environment)
    choice: bool           # the delta branch taken needs a random number
    mixed: bool            # a BSDF mixes delta and smooth components (split: needs one too)
    schlick: bool          # the paper's dielectric with Schlick's Fresnel
    left_out: list = field(default_factory=list)
    tables: dict = field(default_factory=dict)

    def features(self) -> dict:
        return {"schlick_refraction": self.schlick, "shadow_rays": self.shadow,
                "bounce_loop": self.bounce, "split_branches": self.split,
                "emission": self.emission, "light_sampling": bool(self.lights.sampled)}


def _deep(max_depth: int, k: int) -> bool:
    """Paths may have more than ``k`` segments (``max_depth = -1``: unbounded)."""
    return max_depth < 0 or max_depth > k


def _sensor_media(scene):
    for s in scene.sensors():
        medium = s.get_medium() if hasattr(s, "get_medium") else None
        if medium is not None:
            raise SceneElementError(
                f"sensor {name_of(s)} sits in the medium {name_of(medium)} "
                f"({medium.class_name()}); apit_whitted renders surfaces in vacuum, without "
                f"participating media")


def plan_scene(scene: mi.Scene, max_depth: int, split_depth: int = 0,
               specialize: bool = True, fresnel: str = "schlick") -> ScenePlan:
    """Inspect ``scene`` and decide which parts of the integrator its kernel needs.

    Raises :class:`UnsupportedSceneError` (naming the element's id and type) for analytic or
    other non-mesh shapes, media, and BSDFs without a meaning here (see :mod:`.materials`).
    """
    _sensor_media(scene)
    parts = scene_parts(scene)
    materials: dict[int, mat.Material] = {}
    for part in parts:
        bsdf = part.mesh.bsdf()
        if bsdf is None:
            raise SceneElementError(f"shape {part.label} has no BSDF")
        key = id(bsdf)
        if key in materials:
            materials[key].shapes.append(part.label)
        else:
            materials[key] = mat.describe(bsdf, part.label, fresnel)
    mats = list(materials.values())
    lights = plan_lights(scene)

    delta = any(m.delta for m in mats)
    smooth = any(m.smooth for m in mats)
    emission = lights.hittable
    # The first vertex that could add anything after a bounce: with hittable emitters a
    # bounce's own hit may, else only its direct light (one segment more).
    bounce_deep = _deep(max_depth, 1 if emission else 2)
    # Refraction and reflection are the BSDFs' own code (one virtual call over the scene's
    # BSDFs), so only the Schlick replacement of the paper's dielectric can be left out.
    need = {
        "schlick": any(m.schlick for m in mats),
        "shadow": lights.any and smooth and _deep(max_depth, 1),
        "bounce": delta and bounce_deep,
        "split": split_depth > 0 and delta and bounce_deep,
    }
    why = {
        "schlick": "Schlick Fresnel and refraction of the paper's dielectric (no smooth "
                   "dielectric)",
        "shadow": ("shadow rays and direct light (no light)" if not lights.any else
                   "shadow rays and direct light (no diffuse or glossy BSDF)" if not smooth
                   else "shadow rays and direct light (max_depth < 2)"),
        "bounce": ("bounce loop beyond the first hit (no mirror, glass or other delta BSDF)"
                   if not delta else "bounce loop beyond the first hit (max_depth too small)"),
    }
    have = dict(need) if specialize else {k: True for k in need}
    if not specialize:
        # Without lights there is nothing to shadow-test, specialised or not.
        have["shadow"] = lights.any and _deep(max_depth, 1)
        have["split"] = split_depth > 0 and bounce_deep
        have["bounce"] = bounce_deep
        have["schlick"] = fresnel == "schlick"
    if fresnel != "schlick":
        why.pop("schlick")
    # split_depth is the caller's choice, not a need of the scene: never listed as left out.
    left_out = [why[k] for k in why if not have[k]]
    plan = ScenePlan(materials=mats, lights=lights, parts=parts,
                     refraction=any(m.has(mat.DELTA_TRANSMISSION) for m in mats)
                     or not specialize, shadow=have["shadow"],
                     bounce=have["bounce"], split=have["split"], emission=emission,
                     choice=any(m.needs_choice for m in mats) or not specialize,
                     mixed=any(m.mixed for m in mats),
                     schlick=have["schlick"], left_out=left_out)
    plan.tables = mat.material_tables(mats)
    return plan
