"""The stability case library of the A-Buffer / A-PIT core (issue 6): stiff, extreme and bad
inputs, each judged against an independent reference (Embree, the float64 brute force, or an
analytic answer).

By theme:

- :mod:`.geometry` -- geometry robustness: watertight closed meshes, scale and offset,
  degenerate and nonfinite triangles, self-intersection of spawned rays;
- :mod:`.cube_structure` -- the cube itself: origins at and near the centre, seams, pixel-
  and depth-boundary planes, small geometry around the centre, deep pixels;
- :mod:`.runtime` -- resolution extremes, tiny scenes, the memory budget;
- :mod:`.common` -- the record format, the standard hit judgement (``judge``), helpers.

``CASES`` lists every case in report order; ``tests/test_stability.py`` runs each one with
``fast=True``, ``experiments/stability.py`` runs them all at full size into
``reports/stability.md``. The shading cases of the Mitsuba side are in
:mod:`.shading` (same record format).

Meshes come from ``$APIT_DATA_DIR``; a case that needs a missing one raises
:class:`apit_ref.MeshNotFoundError` (the tests skip on it).
"""
from __future__ import annotations

import apit_drjit as ad  # noqa: F401  (first: chooses libLLVM)

from .common import (CUBE_CENTER, METHODS, RAY_EPSILON, SHADOW_EPSILON, STD, judge,  # noqa: F401
                     record, sliver_sphere)
from .cube_structure import (cube, deep_pixels, depth_boundary_plate,  # noqa: F401
                             pixel_boundary_plate, small_sphere_around_center)
from .geometry import (SCALES, SELF_CASES, degenerate, nonfinite, scale_offset,  # noqa: F401
                       self_intersection, spawn_origin, watertight)
from .runtime import budget_refusal, resolution_extremes, tiny_scenes  # noqa: F401

CASES = ([watertight(m) for m in ("armadillo", "fine_sphere", "sliver_sphere")]
         + [scale_offset(*s) for s in SCALES]
         + [cube, pixel_boundary_plate, depth_boundary_plate, small_sphere_around_center, degenerate,
            nonfinite]
         + [deep_pixels(k) for k in ("edge_on_stack", "shells_sorted", "shells_shuffled")]
         + [self_intersection(s) for s in SELF_CASES]
         + [resolution_extremes, tiny_scenes, budget_refusal])
