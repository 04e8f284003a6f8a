"""Geometry near the cube's centre, hit by rays from far away (issue 12, item 5).

Triangles reaching within ``near_radius = near_rel * extent`` of the centre are on the near
list; the walk does not project points inside the *ball* it jumps, so a triangle that reaches
into that ball but not onto the near list would be missed. The ball is smaller than the
listing radius (``BALL_FRACTION``), so float32 rounding of either distance cannot open a gap.

Each case, against the float64 brute force, every method, no slack: a hit / miss mismatch on
a ray aimed squarely at a triangle (not within float32 rounding of an edge) is a failure.
"""
import apit_drjit  # noqa: F401  (first: libLLVM)

import numpy as np
import pytest

from apit_drjit import walk
from apit_ref import brute, meshes

EXTENT_BOX = 1.0
CENTER = np.array([0.0, 0.0, 0.0])
METHODS = ("pit", "abuffer", "fast")


def _scene(small_v, small_f):
    wv, wf = meshes.box_walls((-1, -1, -1), (1, 1, 1))
    V = np.concatenate([small_v, wv]).astype(np.float32)
    F = np.concatenate([small_f, wf + len(small_v)])
    return V, F


def _far_rays_at(V, F, tris, n, rng, min_cos=0.3):
    """Rays from far origins (random points in the box, 0.5 to 0.95 from the centre) aimed at
    interior points of the given triangles (barycentrics in [0.2, 0.6], away from edges), kept
    where they meet the target's plane at ``|cos| >= min_cos`` (no grazing ray: a ray grazing
    a 1e-5-sized triangle from 0.5 away has no float32 answer)."""
    o = rng.uniform(-0.95, 0.95, (n, 3))
    o = o / np.linalg.norm(o, axis=1, keepdims=True) * rng.uniform(0.5, 0.95, (n, 1))
    k = tris[rng.integers(0, len(tris), n)]
    p = V[F[k]].astype(np.float64)
    b = rng.uniform(0.2, 0.4, (n, 2))
    target = p[:, 0] + b[:, :1] * (p[:, 1] - p[:, 0]) + b[:, 1:] * (p[:, 2] - p[:, 0])
    o = o.astype(np.float32).astype(np.float64)
    d = target - o
    nrm = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    cos = np.abs(np.einsum("ij,ij->i", nrm, d)) / (np.linalg.norm(nrm, axis=1) * np.linalg.norm(d, axis=1))
    keep = cos >= min_cos
    return o[keep].astype(np.float32), d[keep].astype(np.float32)


def _check(V, F, o, d, label):
    ref = brute.intersect(V, F, o, d)
    for method in METHODS:
        acc = apit_drjit.build(V, F, CENTER, resolution=32, method=method)
        h = acc.intersect(o, d)
        prim, t = np.asarray(h.prim), np.asarray(h.t)
        missed = np.nonzero(ref.hit & (prim < 0))[0]
        assert missed.size == 0, (f"{label} [{method}]: {missed.size} of {len(o)} rays missed "
                                  f"geometry they hit (first: {missed[:5].tolist()}, "
                                  f"near list {acc.stats['near_triangles']})")
        both = ref.hit & (prim >= 0)
        np.testing.assert_allclose(t[both], ref.t[both], rtol=1e-4, atol=1e-7,
                                   err_msg=f"{label} [{method}]")


@pytest.mark.parametrize("distance", [1e-4, 1e-3, 1e-2])
def test_far_rays_hit_small_geometry_near_the_centre(distance):
    """A small sphere (radius distance / 2) whose nearest point is ``distance`` (as a fraction
    of the box) from the centre: partly on the near list at 1e-4, wholly off it at 1e-2."""
    sv, sf = meshes.icosphere(2, radius=distance / 2)
    sv = sv + np.array([1.5 * distance, 0.3 * distance, -0.2 * distance])
    V, F = _scene(sv, sf)
    rng = np.random.default_rng(int(distance * 1e6))
    o, d = _far_rays_at(V, F, np.arange(len(sf)), 3000, rng)
    _check(V, F, o, d, f"sphere at {distance:g}")


@pytest.mark.parametrize("skim", [0.9, 0.999, 1.0, 1.001, 1.1, 2.0])
def test_triangles_skimming_the_near_ball(skim):
    """Large triangles whose plane passes at ``skim * near_radius`` from the centre (so their
    nearest point is just inside / on / just outside the listing radius), hit by rays from far
    origins aimed near the point of closest approach."""
    near_rel = 1e-4
    extent = np.sqrt(3.0)  # the box's corner distance: build()'s extent for this scene
    r = skim * near_rel * extent
    rng = np.random.default_rng(int(skim * 1000))
    tris = []
    for _ in range(8):
        nrm = rng.normal(size=3)
        nrm /= np.linalg.norm(nrm)
        a = np.cross(nrm, [1.0, 0, 0] if abs(nrm[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(nrm, a)
        c = r * nrm
        tris.append([c + 0.2 * a, c - 0.1 * a + 0.17 * b, c - 0.1 * a - 0.17 * b])
    sv = np.array(tris).reshape(-1, 3)
    sf = np.arange(len(sv)).reshape(-1, 3)
    V, F = _scene(sv, sf)
    n = 2000
    o = rng.uniform(-0.9, 0.9, (n, 3))
    k = rng.integers(0, len(sf), n)
    p = V[F[k]].astype(np.float64)
    w = rng.dirichlet([1, 1, 1], n) * 0.02 + np.array([1, 1, 1]) / 3 * 0.98  # near the centroid
    target = (w[:, :1] * p[:, 0] + w[:, 1:2] * p[:, 1] + w[:, 2:] * p[:, 2])
    _check(V, F, o.astype(np.float32), (target - o).astype(np.float32), f"skim {skim}")


def test_the_jumped_ball_is_inside_the_listing_radius():
    """The margin itself: the walk jumps a ball strictly smaller than the near-list radius."""
    assert 0 < walk.BALL_FRACTION < 1
    v, f = meshes.icosphere(1, radius=0.3)
    acc = apit_drjit.build(v, f, (0.05, 0.0, 0.0), 8, "pit")
    assert acc.stats["ball_radius"] < acc.stats["near_radius"]
