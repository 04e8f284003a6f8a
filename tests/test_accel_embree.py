"""The core (``apit_drjit.build``) against Embree on the paper's meshes, each in a closed box.

Bunny (4,968 triangles), Armadillo (69,188) and Happy Buddha (100,000), normalized to size 1
inside a closed box of 12 wall triangles (:func:`apit_ref.meshes.mesh_in_box`), the cube centred
at a camera-like point inside the box. Every ray family x both methods x N in {1, 7, 64, 256}.

Criteria (``_accel_harness`` / :mod:`apit_ref.hit_compare`), per family of ``N_RAYS`` rays (2,000;
1,000 for Armadillo and Happy Buddha at N <= 7, where each ray tests thousands of triangles):

- hit / miss as Embree for >= 99.99 % of the rays (edge-grazing marginal cases: <= 0.1 %);
- zero leaks: no ray from inside the closed box that Embree sees hitting and ours misses;
- ``|t - t_embree| * |d| <= 1e-4 * box diagonal`` (plus the float32 grazing-angle term
  ``16 eps32 S / sin(theta)``, which only matters within a few degrees of a triangle's plane);
- ``prim`` equal unless the ray hits both triangles at the same distance (shared edges);
- ``occluded(o, d, tmax) == (t < tmax)``, and ``intersect(o, d, tmax)`` is the cut hit (on the
  first 500 rays of each family).

Armadillo, Happy Buddha and N = 256 are marked ``slow`` (they still run in CI). A mesh that is
not in the data folder skips its cases with :class:`apit_ref.meshes.MeshNotFoundError`'s text.
"""
from __future__ import annotations

import os

import pytest

import apit_drjit
from apit_ref import meshes, raysets
from apit_ref.embree import EmbreeReference

from _accel_harness import N_RAYS, SEED, LastBuild, check_intersect, check_occluded

SCENES = ["bunny", "armadillo", "happy_buddha"]
#: Rays per family for Armadillo and Happy Buddha at N <= 7 (``APIT_TEST_RAYS_COSTLY``).
N_RAYS_COSTLY = int(os.environ.get("APIT_TEST_RAYS_COSTLY", 1000))
METHODS = ["pit", "abuffer", "fast"]
RESOLUTIONS = [1, 7, 64, 256]

_SCENES: dict = {}
_EMBREE: dict = {}
_REFS: dict = {}
_BUILDS = LastBuild()


def scene_of(name):
    """The mesh in its box (cached); skips with the loader's message if the mesh is missing."""
    if name not in _SCENES:
        try:
            _SCENES[name] = meshes.mesh_in_box(name)
        except meshes.MeshNotFoundError as e:
            _SCENES[name] = e
    s = _SCENES[name]
    if isinstance(s, Exception):
        pytest.skip(str(s))
    return s


def embree_of(name):
    if name not in _EMBREE:
        v, f, _ = scene_of(name)
        _EMBREE[name] = EmbreeReference(v, f)
    return _EMBREE[name]


def n_rays_for(name, resolution):
    """Rays per family: :data:`N_RAYS`, but :data:`N_RAYS_COSTLY` for the big meshes at
    N <= 7, where every frustum holds thousands of triangles and each ray tests them all."""
    if name == "bunny" or resolution >= 64:
        return N_RAYS
    return min(N_RAYS, N_RAYS_COSTLY)


def rays_and_reference(name, family, resolution):
    n = n_rays_for(name, resolution)
    key = (name, family, n, resolution if family == "pixel_boundaries" else None)
    if key not in _REFS:
        scene = scene_of(name)
        o, d, tmax = raysets.FAMILIES[family](scene, n, SEED, resolution)
        _REFS[key] = (o, d, tmax, embree_of(name).intersect(o, d, tmax))
    return _REFS[key]


def _build_param(scene, method, resolution):
    slow = scene != "bunny" or resolution >= 256
    return pytest.param((scene, method, resolution), id=f"{scene}-{method}-N{resolution}",
                        marks=[pytest.mark.slow] if slow else [])


@pytest.fixture(scope="module", params=[_build_param(s, m, r) for s in SCENES for m in METHODS
                                        for r in RESOLUTIONS])
def built(request):
    """(scene name, method, resolution, scene, accel); pytest groups the tests by it, and
    only the current build is kept alive."""
    name, method, resolution = request.param
    scene = scene_of(name)
    v, f, info = scene
    accel = _BUILDS.get(request.param, lambda: apit_drjit.build(
        v, f, info["center"], resolution=resolution, method=method))
    return name, method, resolution, scene, accel


@pytest.mark.parametrize("family", list(raysets.FAMILIES))
def test_intersect_matches_embree(built, family):
    """Closest hits agree with Embree ray by ray; no leaks out of the closed box."""
    name, method, resolution, scene, accel = built
    o, d, tmax, ref = rays_and_reference(name, family, resolution)
    _BUILDS.hits[family] = check_intersect(
        f"{name} {method} N={resolution} {family}", accel, scene, o, d, tmax, ref)


def test_occluded_agrees_with_intersect(built):
    """occluded(o, d, tmax) == (t < tmax) and intersect with tmax is the cut closest hit, for
    every family, and both agree with Embree (tmax chosen away from Embree's hit)."""
    name, method, resolution, scene, accel = built
    rays = [(fam, *rays_and_reference(name, fam, resolution)) for fam in raysets.FAMILIES]
    check_occluded(f"{name} {method} N={resolution}", accel, scene, rays,
                   core_hits=_BUILDS.hits)
