"""Lights as the Whitted integrator sees them: classified by their flags, not their names.

- **Delta lights** (``mi.EmitterFlags.DeltaPosition`` or ``DeltaDirection``: ``point``,
  ``spot``, ``directional``, ``projector``): each vertex gets one shadow ray per light, with a
  fixed sample, so the paper's point-lit scenes are rendered without light-sampling noise.
- **Sampled lights** (every other emitter: ``area`` emitters on meshes, ``constant``,
  ``envmap``): one ``emitter.sample_direction`` sample per light and vertex, its visibility
  tested through the backend's ``occluded``; with MIS (the power heuristic) against one BSDF
  sample whose ray, traced through the backend, may hit the same light.
- **Hittable lights** (area and environment emitters): a camera ray, or a ray after delta
  bounces, that hits an emitter (or escapes to the environment) adds its radiance.

Each sampled light is sampled on its own rather than one emitter drawn at random with
``scene.sample_emitter_direction``: the delta lights of the paper's scenes keep their one
deterministic shadow ray each, and every light's estimate has the variance of one sample of
that light alone (the cost grows with the number of sampled lights).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import mitsuba as mi

from apit_mitsuba.intersection.shapes import SceneElementError, name_of

E = mi.EmitterFlags


@dataclass
class LightPlan:
    delta: list = field(default_factory=list)     # emitters with a delta position/direction
    sampled: list = field(default_factory=list)   # area and environment emitters

    @property
    def hittable(self) -> bool:
        """Some emitter can be hit by a ray (an area emitter or an environment)."""
        return bool(self.sampled)

    @property
    def any(self) -> bool:
        return bool(self.delta or self.sampled)


def plan_lights(scene: mi.Scene) -> LightPlan:
    """Sort the scene's emitters (see the module docstring)."""
    plan = LightPlan()
    for e in scene.emitters():
        flags = int(e.flags())
        medium = e.get_medium() if hasattr(e, "get_medium") else None
        if medium is not None:
            raise SceneElementError(
                f"emitter {name_of(e)} ({e.class_name()}) sits in the medium {name_of(medium)}; "
                f"apit_whitted renders surfaces in vacuum, without participating media")
        if mi.has_flag(flags, E.DeltaPosition) or mi.has_flag(flags, E.DeltaDirection):
            plan.delta.append(e)
        else:
            plan.sampled.append(e)
    return plan
