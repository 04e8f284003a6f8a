"""Seeded families of rays, each aimed at one way the A-PIT walk could go wrong.

Every family is a function ``family(scene, n, seed, resolution) -> (origins, directions, tmax)``
with ``scene = (vertices, faces, info)`` as made by :mod:`.meshes` (``info`` from
:func:`~apit_ref.meshes.mesh_in_box` or :func:`~apit_ref.meshes.open_scene_info`), ``n`` rays,
an integer ``seed`` and the cube ``resolution`` N (only the pixel-boundary family uses it).
``origins`` and ``directions`` are float32 ``(n, 3)``; ``tmax`` is float32 ``(n,)`` for
shadow rays and ``None`` (unbounded) otherwise. Directions are unit length unless the family says
otherwise; none is zero. The same arguments always give the same rays.

"Relative to the centre" means relative to ``info["center"]``, where the cube goes. The cube's
seam planes are the 6 planes ``q_i = +-q_j`` (``q = p - c``), its pixel boundaries the planes
``q_minor = b * q_major`` with ``b = -1 + 2 i / N``.
"""
from __future__ import annotations

import zlib
from typing import Callable

import numpy as np

RaySet = tuple[np.ndarray, np.ndarray, "np.ndarray | None"]
Scene = tuple[np.ndarray, np.ndarray, dict]


# --- Helpers -----------------------------------------------------------------------------------

def _rng(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(name.encode())])


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _dyadic_scale(info: dict) -> float:
    """A power of two near the scene size: coordinates that are multiples of scale * 2^-12 (and
    below 2^11 scale) are exact in float32, and so are their sums with the (dyadic) centre."""
    return float(2.0 ** np.round(np.log2(info["diagonal"])))


def _quantize(x: np.ndarray, step: float) -> np.ndarray:
    return np.round(np.asarray(x) / step) * step


def _inside_points(info: dict, rng: np.random.Generator, n: int, shrink: float = 0.01):
    lo, hi = np.asarray(info["box_lo"], float), np.asarray(info["box_hi"], float)
    pad = shrink * (hi - lo)
    return lo + pad + (hi - lo - 2 * pad) * rng.uniform(size=(n, 3))


def _is_inside(info: dict, p: np.ndarray, shrink: float = 0.001) -> np.ndarray:
    lo, hi = np.asarray(info["box_lo"], float), np.asarray(info["box_hi"], float)
    pad = shrink * (hi - lo)
    return np.all((p > lo + pad) & (p < hi - pad), axis=1)


def _exit_distance(info: dict, p: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance along d from p (inside the box) to the box boundary."""
    lo, hi = np.asarray(info["box_lo"], float), np.asarray(info["box_hi"], float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(d > 0, (hi - p) / d, np.inf)
        t_lo = np.where(d < 0, (lo - p) / d, np.inf)
    return np.min(np.minimum(t_hi, t_lo), axis=1)


def _surface_points(scene: Scene, rng: np.random.Generator, n: int):
    """Area-weighted uniform points on the mesh faces (``info["mesh_faces"]``): returns
    (points, unit geometric normals, face indices), float64."""
    vertices, faces, info = scene
    f0, f1 = info["mesh_faces"]
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)[f0:f1]
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cr = np.cross(p1 - p0, p2 - p0)
    area = np.linalg.norm(cr, axis=1)
    k = rng.choice(len(f), size=n, p=area / area.sum())
    a, b = rng.uniform(size=(2, n))
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    pts = (1 - a - b)[:, None] * p0[k] + a[:, None] * p1[k] + b[:, None] * p2[k]
    nrm = cr[k] / area[k, None]
    return pts, nrm, k + f0


def _spawn(scene: Scene, rng: np.random.Generator, n: int):
    """Points just off the mesh surface, on either side (chosen at random), offset by
    1e-4 of the scene diagonal along the geometric normal."""
    pts, nrm, _ = _surface_points(scene, rng, n)
    side = np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0)
    return pts + (side * 1e-4 * scene[2]["diagonal"])[:, None] * nrm


def _out(o, d, tmax=None) -> RaySet:
    o = np.ascontiguousarray(o, dtype=np.float32)
    d = np.ascontiguousarray(d, dtype=np.float32)
    assert np.all(np.any(d != 0, axis=1)), "a zero direction slipped in"
    return o, d, None if tmax is None else np.ascontiguousarray(tmax, dtype=np.float32)


def _split(n: int, *fractions: float) -> list[int]:
    """Split n into parts of the given fractions (the last part takes the rest)."""
    parts = [int(n * f) for f in fractions[:-1]]
    return parts + [n - sum(parts)]


# --- Families ----------------------------------------------------------------------------------

def random_inside(scene: Scene, n: int, seed: int, resolution: int) -> RaySet:
    """Uniform origins inside the box (1 % in from the walls), uniform unit directions."""
    rng = _rng(seed, "random_inside")
    return _out(_inside_points(scene[2], rng, n), _unit(rng, n))


def unnormalized(scene: Scene, n: int, seed: int, resolution: int) -> RaySet:
    """As :func:`random_inside`, but direction lengths spread over 10^-2 .. 10^2: t must come
    back in units of the direction vector."""
    rng = _rng(seed, "unnormalized")
    o = _inside_points(scene[2], rng, n)
    d = _unit(rng, n) * 10.0 ** rng.uniform(-2, 2, size=(n, 1))
    return _out(o, d)


def from_center(scene: Scene, n: int, seed: int, resolution: int) -> RaySet:
    """Primary-ray case: origin exactly at the centre, uniform unit directions (one frustum each,
    depth interval [0, inf))."""
    rng = _rng(seed, "from_center")
    c = np.asarray(scene[2]["center"], np.float64)
    return _out(np.broadcast_to(c, (n, 3)), _unit(rng, n))


def near_center(scene: Scene, n: int, seed: int, resolution: int) -> RaySet:
    """Origins within 1e-6 .. 1e-3 of the diagonal from the centre, random directions: the
    frusta are thinnest near their apex, and the projection of such an origin is unstable."""
    rng = _rng(seed, "near_center")
    info = scene[2]
    c = np.asarray(info["center"], np.float64)
    r = info["diagonal"] * 10.0 ** rng.uniform(-6, -3, size=(n, 1))
    return _out(c + r * _unit(rng, n), _unit(rng, n))


def surface_random(scene: Scene, n: int, seed: int, resolution: int) -> RaySet:
    """Secondary-ray case: origins 1e-4 diagonal off a mesh triangle (either side), uniform
    directions, so some rays go straight back into the surface they left."""
    rng = _rng(seed, "surface_random")
    return _out(_spawn(scene, rng, n), _unit(rng, n))


def surface_to_light(scene: Scene, n: int, seed: int, resolution: int) -> RaySet:
    """Shadow rays: origins off the mesh surface (either side), unit directions to the point
    light ``info["light"]``, ``tmax`` = distance to the light."""
    rng = _rng(seed, "surface_to_light")
    o = _spawn(scene, rng, n)
    to_light = np.asarray(scene[2]["light"], np.float64) - o
    dist = np.linalg.norm(to_light, axis=1)
    return _out(o, to_light / dist[:, None], dist)


def seams(scene: Scene, n: int, seed: int, resolution: int) -> RaySet:
    """Rays on the cube's seams, where two or three faces meet.

    - 1/2: origin = centre, direction exactly along a seam line: two components +-1, the third
      a float32-exact value in [-1, 1] (1 in 8 of them a cube corner (+-1, +-1, +-1)).
    - 1/4: origins exactly on a seam plane ``q_i = +-q_j`` (dyadic, so exact in float32),
      random directions.
    - 1/4: origins on a seam plane and directions inside that same plane: the whole ray runs
      along the boundary between two faces.
    """
    rng = _rng(seed, "seams")
    info = scene[2]
    c = np.asarray(info["center"], np.float64)
    n_line, n_plane, n_inplane = _split(n, 0.5, 0.25, 0.25)

    # Along a seam line from the centre.
    d = np.empty((n_line, 3))
    axes = rng.integers(0, 3, size=n_line)  # the axis that is not +-1
    for k in range(3):
        m = axes == k
        d[m] = rng.choice([-1.0, 1.0], size=(m.sum(), 3))
        d[m, k] = _quantize(rng.uniform(-1, 1, size=m.sum()), 2.0 ** -12)
    corner = rng.uniform(size=n_line) < 0.125
    d[corner] = rng.choice([-1.0, 1.0], size=(corner.sum(), 3))
    o_line = np.broadcast_to(c, (n_line, 3))

    # On a seam plane (exactly representable).
    def plane_points(m):
        scale = _dyadic_scale(info)
        pts = np.empty((0, 3))
        ij = np.empty((0, 2), int)
        sgn = np.empty(0)
        while len(pts) < m:
            k = 2 * (m - len(pts)) + 8
            i = rng.integers(0, 3, size=k)
            j = (i + rng.integers(1, 3, size=k)) % 3
            s = rng.choice([-1.0, 1.0], size=k)
            q = _inside_points(info, rng, k) - c
            q[np.arange(k), j] = s * q[np.arange(k), i]
            q = _quantize(q, scale * 2.0 ** -12)
            p = c + q
            ok = _is_inside(info, p, 0.005) & (np.abs(q[np.arange(k), i]) > 0)
            pts = np.vstack([pts, p[ok]])
            ij = np.vstack([ij, np.stack([i, j], 1)[ok]])
            sgn = np.concatenate([sgn, s[ok]])
        return pts[:m], ij[:m], sgn[:m]

    o_plane, _, _ = plane_points(n_plane)
    d_plane = _unit(rng, n_plane)

    o_in, ij, sgn = plane_points(n_inplane)
    d_in = _unit(rng, n_inplane)
    r = np.arange(n_inplane)
    d_in[r, ij[:, 1]] = sgn * d_in[r, ij[:, 0]]  # d_j = s d_i: stays on q_j = s q_i
    d_in = _quantize(d_in, 2.0 ** -12)
    bad = np.all(d_in == 0, axis=1)
    d_in[bad, ij[bad, 0]] = 1.0
    d_in[bad, ij[bad, 1]] = sgn[bad]

    return _out(np.vstack([o_line, o_plane, o_in]), np.vstack([d, d_plane, d_in]))


def pixel_boundaries(scene: Scene, n: int, seed: int, resolution: int) -> RaySet:
    """Rays on the pixel boundaries of a cube of ``resolution`` N.

    For a face with major axis ``m`` and sign ``s``, a boundary direction is
    ``d_m = s, d_a = b, d_b = v`` with ``b = float32(-1 + 2 i / N)`` (i in 0..N) on one minor
    axis and ``v`` uniform in [-1, 1] on the other; its face coordinate is then exactly a pixel
    boundary, whichever orientation the face's (u, v) axes have.

    - 1/2: origin = centre, direction along a boundary plane.
    - 1/4: origin = centre, direction through a pixel corner (both minor components boundaries).
    - 1/4: origins on a boundary plane (``c + w d_boundary``), random directions.
    """
    rng = _rng(seed, f"pixel_boundaries/{resolution}")
    info = scene[2]
    c = np.asarray(info["center"], np.float64)
    N = int(resolution)
    bounds = np.array([np.float32(-1.0 + 2.0 * i / N) for i in range(N + 1)], np.float64)

    def boundary_dirs(m, both):
        major = rng.integers(0, 3, size=m)
        sign = rng.choice([-1.0, 1.0], size=m)
        a = (major + rng.integers(1, 3, size=m)) % 3
        b = 3 - major - a
        d = np.empty((m, 3))
        r = np.arange(m)
        d[r, major] = sign
        d[r, a] = rng.choice(bounds, size=m)
        d[r, b] = rng.choice(bounds, size=m) if both else rng.uniform(-1, 1, size=m)
        return d

    n_plane, n_corner, n_off = _split(n, 0.5, 0.25, 0.25)
    d_plane = boundary_dirs(n_plane, False)
    d_corner = boundary_dirs(n_corner, True)
    db = boundary_dirs(n_off, False)
    dbu = db / np.linalg.norm(db, axis=1, keepdims=True)
    w = rng.uniform(0.02, 0.98, size=n_off) * _exit_distance(info, np.broadcast_to(c, (n_off, 3)), dbu)
    o_off = c + w[:, None] * dbu
    o = np.vstack([np.broadcast_to(c, (n_plane + n_corner, 3)), o_off])
    return _out(o, np.vstack([d_plane, d_corner, _unit(rng, n_off)]))


def axis_aligned(scene: Scene, n: int, seed: int, resolution: int) -> RaySet:
    """Directions +-x, +-y, +-z (two zero components: the DDA's divide-by-zero case) from random
    origins inside the box; 1 in 8 from the centre itself, i.e. through the middle of a cube face
    (a pixel corner when N is even)."""
    rng = _rng(seed, "axis_aligned")
    o = _inside_points(scene[2], rng, n)
    o[rng.uniform(size=n) < 0.125] = np.asarray(scene[2]["center"], np.float64)
    d = np.zeros((n, 3))
    d[np.arange(n), rng.integers(0, 3, size=n)] = rng.choice([-1.0, 1.0], size=n)
    return _out(o, d)


def through_center(scene: Scene, n: int, seed: int, resolution: int) -> RaySet:
    """Rays that pass through the centre: origin ``c - s d`` inside the box, so the ray crosses
    the apex of every frustum, where the face switches to the opposite one. Half are exact in
    float32 (dyadic d and s, so that ``o + s d == c`` exactly)."""
    rng = _rng(seed, "through_center")
    info = scene[2]
    c = np.asarray(info["center"], np.float64)
    n_approx, n_exact = _split(n, 0.5, 0.5)
    d = _unit(rng, n_approx)
    smax = _exit_distance(info, np.broadcast_to(c, (n_approx, 3)), -d)
    o1 = c - (rng.uniform(0.05, 0.95, size=n_approx) * smax)[:, None] * d

    d2 = _quantize(_unit(rng, n_exact), 2.0 ** -8)
    bad = np.all(d2 == 0, axis=1)
    d2[bad] = [0.0, 0.0, 1.0]
    smax2 = _exit_distance(info, np.broadcast_to(c, (n_exact, 3)), -d2)
    scale = _dyadic_scale(info)
    s2 = np.maximum(_quantize(rng.uniform(0.05, 0.9, size=n_exact) * smax2, scale * 2.0 ** -8),
                    scale * 2.0 ** -8)
    o2 = c - s2[:, None] * d2
    return _out(np.vstack([o1, o2]), np.vstack([d, d2]))


def grazing(scene: Scene, n: int, seed: int, resolution: int) -> RaySet:
    """Rays nearly parallel to a mesh triangle's plane (angle 10^-5 .. 10^-2 rad, either side),
    crossing that plane within 1e-4 diagonal of a point on the triangle."""
    rng = _rng(seed, "grazing")
    info = scene[2]
    p, nrm, _ = _surface_points(scene, rng, n)
    tang = np.cross(nrm, _unit(rng, n))
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    eps = rng.choice([-1.0, 1.0], size=n) * 10.0 ** rng.uniform(-5, -2, size=n)
    d = tang + eps[:, None] * nrm
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = p + (rng.uniform(-1, 1, size=n) * 1e-4 * info["diagonal"])[:, None] * nrm
    smax = _exit_distance(info, p, -d) if info.get("closed") else np.full(n, info["diagonal"])
    s = rng.uniform(0.02, 0.5, size=n) * np.minimum(smax, 0.3 * info["diagonal"])
    return _out(p - s[:, None] * d, d)


#: name -> family function ``(scene, n, seed, resolution) -> (origins, directions, tmax)``.
FAMILIES: dict[str, Callable[[Scene, int, int, int], RaySet]] = {
    "random_inside": random_inside,
    "unnormalized": unnormalized,
    "from_center": from_center,
    "near_center": near_center,
    "surface_random": surface_random,
    "surface_to_light": surface_to_light,
    "seams": seams,
    "pixel_boundaries": pixel_boundaries,
    "axis_aligned": axis_aligned,
    "through_center": through_center,
    "grazing": grazing,
}


def all_families(scene: Scene, n: int, seed: int = 0, resolution: int = 64) -> dict[str, RaySet]:
    """Every family in :data:`FAMILIES`, ``n`` rays each: ``{name: (origins, directions, tmax)}``."""
    return {name: f(scene, n, seed, resolution) for name, f in FAMILIES.items()}
