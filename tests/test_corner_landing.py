"""Rays through tile corners near the centre: the landing pixel after a tile leap (``fast``)
or a face crossing (``pit``) must not skip the pixel the ray really enters.

After such a step the walk takes its next row / column from the exit point's face
coordinate. For a far origin evaluated near the centre that coordinate carries an error of
about ulp(|q0|) / z (the issue's float32 emulation: from 0.9 away passing 1e-4 of the scene
from the centre, a median 1.3e-4 and up to 2.4e-3 in face coordinates, 0.6 pixel at N = 512),
while the pixel bounds are padded by only ``pad_uv`` = 2e-5. A wrong landing pixel skips a
sliver of the true one, and a triangle seen only there is missed.

The scene: at corners of 2^k x 2^k pixel tiles (k = 0..8 at N = 512), at the cube's face
corners and at tile corners along its face edges, one triangle filling the pixel on one side of
the corner (inside it: a wrong landing pixel can skip it), in the plane of constant depth w,
w from 1e-4 to 1e-3 of the scene's size. Two large far triangles make the scene's extent ~1.
Rays from origins 0.9 of the scene away on the far side (|q0| ~ 0.9), at points of the
triangle at least 2 float32 spacings of the origins' coordinates (``MARGIN``) from its edges,
half of them near the corner; every other ray comes in the plane of the centre and the corner
direction, so that it enters the pixel through the corner itself. The margin puts every ray
beyond the reach of the float32 triangle test's own rounding (measured at up to 4e-8 on such
rays; nearer the edges the same rays are missed at N = 1 as at N = 512), so a miss is the
walk's. Near w = 1e-4 a pixel is only 4e-7 wide, so few targets there clear the margin.
Judged against the float64 brute force with no allowance for misses; rays whose line passes
near another triangle's edge on the way are left out (none are, here).

What it detects (checked by hand in a copy, 2026-12-18): ``fast``'s landing column shifted by
0.3 pixel (``+ 0.6 / n`` in the exit point's face coordinate) misses 6 rays; a shift of
0.1 pixel is not seen (why was not examined).
"""
from __future__ import annotations

import numpy as np
import pytest

import apit_drjit
from apit_ref import brute, hit_compare

N = 512
CENTER = np.array([0.0123, -0.0371, 0.0217])
SIZE = 1.0
RAYS_PER_TRIANGLE = 24
#: Targets keep this far from their triangle's edges (world units): 2 float32 spacings at the
#: rays' origins (|o| < 1), so that the float32 triangle test's own rounding, measured at up to
#: 4e-8 on these rays (misses at N = 1 as at N = 512), cannot decide a ray.
MARGIN = 2 * float(np.spacing(np.float32(1.0)))


def _face_point(face, w, u, v):
    """The point at depth ``w`` and face coordinates (u, v) of cube face ``face``, relative to
    the centre (apit_drjit.cube's conventions: major axis k = face // 2, sign + for even
    faces, minor axes (k+1)%3 and (k+2)%3, u = q[s] / w, v = q[t] / w)."""
    k, sigma = face // 2, 1.0 if face % 2 == 0 else -1.0
    q = np.zeros(np.broadcast(w, u, v).shape + (3,))
    q[..., k] = sigma * w
    q[..., (k + 1) % 3] = u * w
    q[..., (k + 2) % 3] = v * w
    return q


def _corners(rng):
    """(face, pixel-grid corner (i, j), quadrant signs, label): corners of 2^k x 2^k tiles of
    every pyramid level, of the face (the cube's corners, where three faces meet) and points
    on its edges. The quadrant picks which of the pixels at the corner holds the triangle
    (always one of this face's)."""
    out = []
    for face in range(6):
        for level in range(9):
            tile = 2 ** level
            for _ in range(5):
                i, j = rng.integers(1, N // tile, 2) * tile
                si, sj = rng.choice([-1, 1], 2)
                out.append((face, i, j, si, sj, f"face {face} tile {tile} corner ({i}, {j})"))
        for ci in (0, N):                      # the face's corners
            for cj in (0, N):
                out.append((face, ci, cj, 1 if ci == 0 else -1, 1 if cj == 0 else -1,
                            f"face {face} face corner ({ci}, {cj})"))
        for _ in range(4):                     # its edges, at tile corners along them
            j = rng.integers(1, N // 8) * 8
            ci = rng.choice([0, N])
            sj = rng.choice([-1, 1])
            if rng.uniform() < 0.5:
                out.append((face, ci, j, 1 if ci == 0 else -1, sj, f"face {face} edge i={ci} j={j}"))
            else:
                out.append((face, j, ci, sj, 1 if ci == 0 else -1, f"face {face} edge j={ci} i={j}"))
    return out


def _scene():
    """Per corner: a triangle in the quadrant pixel, within half a pixel of the corner, in the
    plane of constant depth w (a face-parallel plane: seen edge-on by no frustum), and rays at
    points of it at least 0.1 pixel from its edges."""
    rng = np.random.default_rng(20261218)
    corners = _corners(rng)
    px = 2.0 / N
    tris, targets, which, labels, corner_pts = [], [], [], [], []
    corner_uv = np.array([[0.02, 0.02], [0.98, 0.02], [0.02, 0.98]])
    for m, (face, i, j, si, sj, label) in enumerate(corners):
        w = SIZE * 10 ** rng.uniform(-4, -3)
        u0, v0 = i * px - 1, j * px - 1
        tri = _face_point(face, w, u0 + si * px * corner_uv[:, 0], v0 + sj * px * corner_uv[:, 1])
        tris.append(CENTER + tri)
        corner_pts.append(CENTER + _face_point(face, w, u0, v0))
        # targets: points of the triangle at least MARGIN from its edges (world units)
        r = rng.uniform(0, 1, (8 * RAYS_PER_TRIANGLE, 2))
        r = np.where(r.sum(1, keepdims=True) > 1, 1 - r, r)
        r[::2] *= 0.15                 # half of them close to the corner
        a = corner_uv[0] + r[:, :1] * (corner_uv[1] - corner_uv[0]) + \
            r[:, 1:] * (corner_uv[2] - corner_uv[0])
        edge = np.min(np.stack([a[:, 0] - 0.02, a[:, 1] - 0.02, 0.98 + 0.02 - a.sum(1)], 1),
                      axis=1) * px * w   # ~ distance to the nearest edge (depth w plane)
        a = a[edge >= MARGIN][:RAYS_PER_TRIANGLE]
        targets.append(CENTER + _face_point(face, w, u0 + si * px * a[:, 0], v0 + sj * px * a[:, 1]))
        which += [m] * len(a)
        labels.append(label)
    # Far geometry: two large triangles at opposite corners, extent ~1.
    far = [np.array([[0.5, 0.5, 0.3], [0.3, 0.5, 0.5], [0.5, 0.3, 0.5]]),
           -np.array([[0.5, 0.5, 0.3], [0.3, 0.5, 0.5], [0.5, 0.3, 0.5]])]
    v = np.concatenate(tris + far).astype(np.float32)
    f = np.arange(len(v)).reshape(-1, 3)
    targets = np.concatenate(targets)
    which = np.array(which)
    # Origins 0.9 away on the far side of the triangle from the centre (|q0| ~ 0.9: the
    # float32 error the issue measured), from directions at least 30 degrees off its plane.
    # Every other ray comes in the plane of the centre, the corner direction and its target,
    # from beyond the corner: it enters the target's pixel through the corner itself (a
    # straight line in face coordinates, through the corner's (u, v)).
    k = len(targets)
    axis = np.array([_face_point(corners[m][0], 1.0, 0.0, 0.0) for m in which])
    u = rng.normal(size=(k, 3))
    u -= np.einsum("ij,ij->i", u, axis)[:, None] * axis
    c = rng.uniform(0.5, 1.0, k)
    corner = np.array(corner_pts)[which]
    through = np.arange(k) % 2 == 0
    qc = corner - CENTER
    axis = np.where(through[:, None], qc, axis)
    u = np.where(through[:, None], corner - targets, u)
    c = np.where(through, rng.uniform(0.7, 1.0, k), c)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    dirs = c[:, None] * axis + np.sqrt(1 - c ** 2)[:, None] * u
    o = (targets + 0.9 * SIZE * dirs).astype(np.float32)
    d = (targets - o.astype(np.float64)).astype(np.float32)
    lo = np.minimum(v.min(0), CENTER) - 0.25
    hi = np.maximum(v.max(0), CENTER) + 0.25
    info = {"name": "corner_landing", "box_lo": lo, "box_hi": hi, "closed": False,
            "center": CENTER.astype(np.float32), "diagonal": float(np.linalg.norm(hi - lo))}
    return (v, f, info), o, d, which, labels


_CACHE = {}


def _clear_of_other_edges(scene, o, d, which):
    """Rays whose float64 line passes no other triangle's boundary closely (within 1e-2 of
    that triangle's size) before reaching its own: a ray that grazes another triangle on the
    way is decided by rounding there, not by the landing pixel."""
    v, f, _ = scene
    n_small = int(which.max()) + 1
    k = len(o)
    prims = np.tile(np.arange(n_small), k)
    ray = np.repeat(np.arange(k), n_small)
    t, _, _ = brute.intersect_one_each(v, f, prims, o[ray], d[ray], np.inf)
    dist, _, longest, _ = hit_compare.boundary_distance(v, f, prims, o[ray], d[ray])
    t_own, _, _ = brute.intersect_one_each(v, f, which, o, d, np.inf)
    near_edge = (prims != which[ray]) & (t > 0) & (t < t_own[ray]) & (dist < 1e-2 * longest)
    return ~np.bincount(ray, weights=near_edge, minlength=k).astype(bool)


def _cached():
    if not _CACHE:
        scene, o, d, which, labels = _scene()
        keep = _clear_of_other_edges(scene, o, d, which)
        o, d, which = o[keep], d[keep], which[keep]
        v, f, _ = scene
        _CACHE.update(scene=scene, o=o, d=d, which=which, labels=labels,
                      ref=brute.intersect(v, f, o, d), dropped=int((~keep).sum()))
    return _CACHE


@pytest.mark.parametrize("method, refill", [("pit", False), ("fast", False), ("fast", True)])
def test_rays_through_tile_corners_near_the_centre_hit(method, refill):
    """Every ray hits what the float64 brute force hits (no miss allowed: none grazes an
    edge), t within the suite's tolerance; the failing rays are named with their corner."""
    c = _cached()
    scene, o, d, ref = c["scene"], c["o"], c["d"], c["ref"]
    v, f, info = scene
    assert (ref.prim >= 0).mean() > 0.99, "the rays must hit the triangles they aim at"
    assert c["dropped"] < 0.05 * len(o), f"{c['dropped']} rays graze other triangles"
    assert len(o) > 1024, "enough rays for the refill loop to run"
    accel = apit_drjit.build(v, f, info["center"], resolution=N, method=method)
    got = hit_compare.as_hits(accel.intersect(o, d, refill=True) if refill
                              else accel.intersect(o, d))
    cmp = hit_compare.compare_hits(scene, o, d, got, ref)
    problems = cmp.failures(fraction=0.0, marginal_fraction=0.0)
    if problems:
        bad = sorted(set(cmp.hit_mismatch) | set(cmp.t_off) | set(cmp.wrong_prim))
        where = sorted({c["labels"][c["which"][i]] for i in bad})
        problems.append(f"{len(bad)} rays wrong, aimed at {len(where)} corners: {where[:8]}")
    assert not problems, f"{method} refill={refill}: " + "; ".join(problems) + "\n" + \
        cmp.report()
