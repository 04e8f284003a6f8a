"""Stability cases, the cube structure itself: origins at and near the centre, seams, pixel-
and depth-boundary planes, triangles placed on the cube's planes, geometry around the
centre, and pixels deep in fragments (tree height).

Record format and criteria: :mod:`apit_ref.cases.common`.
"""
from __future__ import annotations

import time

import apit_drjit as ad  # first: chooses libLLVM
import numpy as np

from .. import brute, hit_compare, meshes, raysets
from ..embree import EmbreeReference
from .common import CUBE_CENTER, _rng, _unit, judge, record


# --------------------------------------------------------------------------------------
# The cube itself: origins at / near the centre, seams, pixel boundaries, special triangles
# --------------------------------------------------------------------------------------

def _cube_scene(n_pix):
    """A closed box, an icosphere, and triangles placed on the cube's own structure (all
    dyadic, exact in float32): one lying exactly on a pixel-boundary plane, one on a seam
    plane, one spanning three faces, one passing through the centre (its centroid)."""
    c = CUBE_CENTER.astype(np.float64)
    b = -1.0 + 2.0 * (n_pix // 2 + 1) / n_pix  # a pixel boundary (dyadic for N = 2^k)
    wy = np.array([[0.125, -0.25], [0.375, 0.125], [0.25, 0.375]])
    on_pixel_plane = np.stack([b * wy[:, 0], wy[:, 1], wy[:, 0]], 1)  # q_x = b q_z
    on_seam = np.stack([-wy[:, 0], wy[:, 1], -wy[:, 0]], 1)  # q_x = q_z, q_z < 0
    spanning = np.array([[0.625, 0.0625, 0.03125], [0.03125, 0.5, 0.0625], [0.0625, 0.03125, 0.375]])
    a, bb = np.array([0.25, 0.125, -0.0625]), np.array([-0.125, 0.1875, 0.125])
    through = np.stack([a, bb, -a - bb])
    special = [(np.asarray(t) + c, np.array([[0, 1, 2]])) for t in
               (on_pixel_plane, on_seam, spanning, through)]
    sph = meshes.icosphere(3, 0.25)
    sph = (sph[0] + np.float32([-0.5, 0.25, -0.375]), sph[1])
    lo, hi = np.array([-1.0, -0.625, -1.0]), np.array([1.0, 1.25, 1.25])
    v, f = meshes.combine([sph, *special, meshes.box_walls(lo, hi)])
    info = {"name": "cube", "box_lo": lo, "box_hi": hi, "closed": True, "center": CUBE_CENTER,
            "light": np.float32([-0.5, 1.0, 0.625]), "diagonal": float(np.linalg.norm(hi - lo)),
            "mesh_faces": (0, len(f) - 12), "wall_faces": (len(f) - 12, len(f))}
    n_sph = len(sph[1])
    return v.astype(np.float32), f, info, list(range(n_sph, n_sph + 4)), b


def _cube_families(scene, n, n_pix, special, b):
    v, f, info = scene
    rng = _rng("cube", n, n_pix)
    c = CUBE_CENTER.astype(np.float64)
    fam = {}
    for name in ("from_center", "near_center", "seams", "pixel_boundaries", "axis_aligned",
                 "through_center"):
        o, d, _ = raysets.all_families(scene, n, 5, n_pix)[name]
        fam[name] = (o, d)
    # within 1e-7 of the centre: relative offsets and single ulps
    delta = rng.uniform(-1e-7, 1e-7, (n, 3)) * np.where(rng.uniform(size=(n, 1)) < 0.5, 1.0, np.abs(c))
    ulp = np.nextafter(CUBE_CENTER[None], rng.choice([-np.inf, np.inf], (n, 3)).astype(np.float32))
    o = np.where(rng.uniform(size=(n, 1)) < 0.5, c + delta, ulp)
    fam["within_1e-7"] = (o, _unit(rng.normal(size=(n, 3))))
    # on the cube's axes (origins c + s e_i), random directions and axis directions
    ax = rng.integers(0, 3, n)
    o = np.tile(c, (n, 1))
    o[np.arange(n), ax] += rng.choice([-1, 1], n) * rng.integers(1, 64, n) / 128.0
    d = _unit(rng.normal(size=(n, 3)))
    d[: n // 4] = 0
    d[np.arange(n // 4), rng.integers(0, 3, n // 4)] = rng.choice([-1.0, 1.0], n // 4)
    fam["on_axes"] = (o, d)
    # cube edge and corner directions from the centre and from within 1e-7 of it
    d = rng.choice([-1.0, 1.0], (n, 3))
    d[: n // 2, 0][rng.uniform(size=n // 2) < 1] = 0.0
    d = np.array([np.roll(x, k) for x, k in zip(d, rng.integers(0, 3, n))])
    o = np.where(rng.uniform(size=(n, 1)) < 0.5, c, c + delta)
    fam["edge_corner_dirs"] = (o, d)
    # parallel to a frustum plane: d_z = 1, d_x = b exactly (the plane q_x = b q_z), origin off it
    d = np.stack([np.full(n, b), rng.uniform(-1, 1, n), np.ones(n)], 1) * rng.choice([-1, 1], (n, 1))
    o = c + rng.uniform(-0.5, 0.5, (n, 3)) * [1, 1, 0.3]
    fam["parallel_to_frustum_plane"] = (o, d)
    # aimed at the special triangles from random origins
    tri = v[f[special]].astype(np.float64)
    k = rng.integers(0, len(special), n)
    w = rng.dirichlet([1, 1, 1], n)
    target = np.einsum("ij,ijk->ik", w, tri[k])
    o = raysets._inside_points(info, rng, n)
    fam["at_special_triangles"] = (o, target - o)
    return {k: (np.asarray(o, np.float32), np.asarray(d, np.float32)) for k, (o, d) in fam.items()}


def cube(method, fast):
    n_pix = 8 if fast else 32
    v, f, info, special, b = _cube_scene(n_pix)
    scene = (v, f, info)
    acc = ad.build(v, f, info["center"], n_pix, method)
    n = 1000 if fast else 5000
    out = []
    # Reference: the float64 brute force (the scene is small). Embree misses hits at
    # t ~ 1e-9 on the triangle through the centre from origins within 1e-7 of it.
    for name, (o, d) in _cube_families(scene, n, n_pix, special, b).items():
        # families that run along the cube's planes touch the triangles lying in them
        touching = name in ("seams", "pixel_boundaries", "parallel_to_frustum_plane")
        out.append(judge(f"cube/{name}", method, scene, acc, o, d, brute.intersect(v, f, o, d),
                         marginal_fraction=1e-2 if touching else 1e-3))
    return out


def small_sphere_around_center(method, fast):
    """A closed icosphere of radius r D around the centre: every ray from the centre or from
    within r/2 of it hits it, at t between the inscribed and circumscribed radius."""
    out = []
    for rel in (1e-2, 1e-4, 1e-6):
        lo, hi = np.array([-1.0, -0.625, -1.0]), np.array([1.0, 1.25, 1.25])
        D = float(np.linalg.norm(hi - lo))
        r = rel * D
        sv, sf = meshes.icosphere(3, 1.0)
        sv = (sv.astype(np.float64) * r + CUBE_CENTER).astype(np.float32)
        v, f = meshes.combine([(sv, sf), meshes.box_walls(lo, hi)])
        tri = v[f[: len(sf)]].astype(np.float64) - CUBE_CENTER
        nrm = _unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
        r_in = np.abs(np.einsum("ij,ij->i", nrm, tri[:, 0])).min()
        r_out = np.linalg.norm(tri, axis=2).max()
        n = 1000 if fast else 10000
        rng = _rng("small_sphere", rel)
        d = _unit(rng.normal(size=(n, 3))).astype(np.float32)
        o = np.tile(CUBE_CENTER, (n, 1))
        acc = ad.build(v, f, CUBE_CENTER, 8 if fast else 64, method)
        t = np.asarray(acc.intersect(o, d).t, np.float64)
        prim = np.asarray(acc.intersect(o, d).prim)
        leaks = int((prim < 0).sum() + (prim >= len(sf)).sum())
        ok = (t >= r_in * (1 - 1e-4)) & (t <= r_out * (1 + 1e-4))
        out.append(record(
            f"cube/small_sphere_r{rel:g}D", method,
            "rays from the exact centre all hit the enclosing sphere (none leaks to the walls), "
            "r_in (1 - 1e-4) <= t <= r_out (1 + 1e-4)",
            f"{n} rays, r = {r:.3g}: {leaks} leaks, {int((~ok).sum())} with t outside "
            f"[{r_in:.4g}, {r_out:.4g}]; near list {acc.stats['near_triangles']} triangles",
            leaks == 0 and ok.all(),
            "" if ok.all() else f"t range seen: [{np.nanmin(t):.4g}, {np.nanmax(t):.4g}]"))
        # Origins within r/2 of the centre, and origins far away (0.3 .. 0.9 D) aimed at
        # the sphere's centre: every ray meets the sphere, at the brute force's t.
        near_o = CUBE_CENTER + _unit(rng.normal(size=(n, 3))) * (r / 2) * rng.uniform(0, 1, (n, 1))
        far_o = CUBE_CENTER + _unit(rng.normal(size=(n, 3))) * D * rng.uniform(0.3, 0.9, (n, 1))
        far_o = np.clip(far_o, lo + 0.01, hi - 0.01)
        for label, oo, dd in (("within r/2", near_o, d),
                              ("far, aimed at it", far_o, CUBE_CENTER - far_o)):
            oo, dd = oo.astype(np.float32), dd.astype(np.float32)
            ref = brute.intersect(v, f, oo, dd)
            h = acc.intersect(oo, dd)
            tt, pp = np.asarray(h.t, np.float64), np.asarray(h.prim)
            missed = int(((pp < 0) | (pp >= len(sf))).sum())
            both = ref.hit & (pp >= 0)
            t_off = int((np.abs(tt[both] - ref.t[both]) > 1e-4 * ref.t[both] + 1e-7 * D).sum())
            out.append(record(
                f"cube/small_sphere_r{rel:g}D/{label}", method,
                f"rays from {label} all hit the sphere (none reaches the walls) at the float64 "
                f"brute force's t (within 1e-4 t)",
                f"{n} rays: {missed} missed the sphere, {t_off} with t off",
                missed == 0 and t_off == 0))
    return out


# --------------------------------------------------------------------------------------
# Deep pixels
# --------------------------------------------------------------------------------------

def _edge_on_stack(m):
    """``m`` quads in the planes y = y_k, x in [1, 2], |z| <= 0.01: seen edge-on from the
    origin they all fall into the same two pixels of the +x face (N = 64), every depth
    interval [1, 2]."""
    y = 0.001 + 0.014 * np.arange(m) / m
    quad = np.array([[1, 0, -0.01], [2, 0, -0.01], [2, 0, 0.01], [1, 0, 0.01]])
    v = np.repeat(quad[None], m, 0)
    v[:, :, 1] = y[:, None]
    base = 4 * np.arange(m)[:, None]
    f = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
    return v.reshape(-1, 3).astype(np.float32), f.astype(np.int32)


def _cube_shells(m, order):
    """``m`` concentric axis-aligned cube shells (12 triangles each) of half-sides 1 .. 2
    around (0.01, 0.02, 0.03), near the cube's centre (0, 0, 0): in every pixel frustum a
    shell's face has a near-constant depth, so the depth intervals are disjoint. ``order``
    "sorted" (innermost first: the insertion order that makes the paper's online tree a
    chain) or "shuffled"."""
    rng = _rng("shells")
    bv, bf = meshes.box_walls((-1, -1, -1), (1, 1, 1))
    r = 1 + np.arange(m) / m
    if order == "shuffled":
        r = rng.permutation(r)
    v = (r[:, None, None] * np.asarray(bv, np.float64)[None] + [0.01, 0.02, 0.03]).reshape(-1, 3)
    f = (np.asarray(bf)[None] + len(bv) * np.arange(m)[:, None, None]).reshape(-1, 3)
    return v.astype(np.float32), f.astype(np.int32)


def deep_pixels(kind):
    def case(method, fast):
        m = (2000 if fast else 10000)
        rng = _rng("deep", kind)
        center = np.float32([0, 0, 0])
        if kind == "edge_on_stack":
            v, f = _edge_on_stack(m // 2 if not fast else m // 4)
            n_pix = 64
            k = 2000
            d = np.stack([np.ones(k), rng.uniform(0.0005, 0.016, k), rng.uniform(-0.01, 0.01, k)], 1)
            o = np.zeros((k, 3))
            o[k // 2:] = [[1.5, -0.01, 0.0]]  # across the stack: many planes, few frusta
            d[k // 2:] = _unit(np.stack([rng.uniform(-0.3, 0.3, k - k // 2), np.ones(k - k // 2),
                                         rng.uniform(-0.1, 0.1, k - k // 2)], 1))
        else:
            v, f = _cube_shells(500 if fast else 2000, kind.split("_")[1])  # 6 fragments per shell and pixel
            n_pix = 4
            k = 1000
            d_in = _unit(rng.normal(size=(k, 3)))
            o = np.vstack([np.tile(center, (k // 2, 1)), 4.0 * d_in[k // 2:]])
            tgt = rng.uniform(-0.2, 0.2, (k - k // 2, 3))
            d = np.vstack([d_in[: k // 2], tgt - o[k // 2:]])
        o, d = o.astype(np.float32), d.astype(np.float32)
        t0 = time.perf_counter()
        acc = ad.build(v, f, center, n_pix, method)
        build_s = time.perf_counter() - t0
        info = meshes.open_scene_info(v, f, center, name=kind)
        ref = EmbreeReference(v, f).intersect(o, d)
        rec = judge(f"deep/{kind}", method, (v, f, info), acc, o, d, ref)
        h = acc.intersect(o, d, counters=True)
        cnt = {c: float(np.mean(np.asarray(h.counters[c]))) for c in h.counters}
        st = acc.stats
        rec["measured"] += (f"; {len(f):,} triangles, max {st['max_fragments_per_pixel']:,} "
                            f"fragments in a pixel; tree height max {st['max_height']}, mean "
                            f"{st['mean_height']:.1f}; per ray: " + ", ".join(
                                f"{c} {x:.1f}" for c, x in cnt.items())
                            + f"; build {build_s:.1f} s")
        rec["note"] = (rec["note"] + "; " if rec["note"] else "") + (
            "cost figures: Accel.intersect(counters=True), mean over the rays; compare the "
            "pit and abuffer rows")
        return [rec]
    case.__name__ = f"deep_{kind}"
    return case


# --------------------------------------------------------------------------------------
# Pixel and depth boundaries
# --------------------------------------------------------------------------------------

def pixel_boundary_plate(method, fast):
    """A watertight plate in front of the centre whose grid edges lie exactly (in real
    arithmetic) on the pixel-boundary planes of face +z (vertex q = (b_i w, b_j w, w), w
    varying), so float32 rounding puts them a hair to either side; rays aimed at points of
    its interior edges and at its vertices (pixel corners), from the centre and from in
    front of it: every one must hit the plate (no leak through a shared edge). This is what
    the pixel padding ``pad_uv`` protects: a triangle whose edge is rounded to the wrong side
    of a pixel boundary must still have a fragment in the pixel beyond it."""
    n_pix = 16
    c = CUBE_CENTER.astype(np.float64)
    b = -1.0 + 2.0 * np.arange(n_pix + 1) / n_pix
    i, j = np.meshgrid(np.arange(n_pix + 1), np.arange(n_pix + 1), indexing="ij")
    w = 0.3 * (1 + 0.1 * np.sin(1.7 * i + 2.3 * j + 0.4))
    q = np.stack([b[i] * w, b[j] * w, w], -1).reshape(-1, 3)
    v = (q + c).astype(np.float32)
    idx = (i * (n_pix + 1) + j)
    a, bb, cc, dd = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    f = np.concatenate([np.stack([a, bb, cc], -1).reshape(-1, 3),
                        np.stack([a, cc, dd], -1).reshape(-1, 3)]).astype(np.int32)
    rng = _rng("plate")
    n = 2000 if fast else 20000
    # interior grid edges (on boundary planes) and interior vertices (pixel corners)
    ii = rng.integers(1, n_pix, n)
    jj = rng.integers(0, n_pix, n)
    along_i = rng.uniform(size=n) < 0.5
    p0 = np.where(along_i, ii * (n_pix + 1) + jj, jj * (n_pix + 1) + ii)
    p1 = np.where(along_i, p0 + 1, p0 + n_pix + 1)
    s = rng.uniform(0.02, 0.98, (n, 1))
    target = v[p0] * (1 - s) + v[p1] * s
    corner = rng.uniform(size=n) < 0.2
    vi = rng.integers(1, n_pix, (n, 2))
    target[corner] = v[vi[corner, 0] * (n_pix + 1) + vi[corner, 1]]
    from_c = rng.uniform(size=n) < 0.5
    o = np.where(from_c[:, None], c, c + rng.uniform(-0.05, 0.05, (n, 3)) * [1, 1, 0.5])
    o, d = o.astype(np.float32), (target - o).astype(np.float32)
    acc = ad.build(v, f, CUBE_CENTER, n_pix, method)
    h = hit_compare.as_hits(acc.intersect(o, d))
    ref = brute.intersect(v, f, o, d)
    leaks = ~np.isfinite(h.t)
    info = meshes.open_scene_info(v, f, CUBE_CENTER, name="plate")
    cmp_ = hit_compare.compare_hits((v, f, info), o, d, h, ref)
    note = "" if not leaks.any() else (
        f"first leak: origin {o[leaks][0].tolist()} direction {d[leaks][0].tolist()}; "
        f"brute force hits {int(np.isfinite(ref.t[leaks]).sum())} of the leaking rays")
    return [record("cube/pixel_boundary_plate", method,
                   "rays aimed at interior edges / vertices of a watertight plate whose edges "
                   "lie on pixel-boundary planes: 0 leaks; t as the float64 brute force",
                   f"{n} rays ({int(corner.sum())} at pixel corners, {int(from_c.sum())} from "
                   f"the centre): {int(leaks.sum())} leaks; t_off {len(cmp_.t_off)}, ties "
                   f"{len(cmp_.ties)}", not leaks.any() and not cmp_.t_off, note)]


def depth_boundary_plate(method, fast, **build_kw):
    """Rays that travel at constant face depth (direction perpendicular to the +z face
    axis, so the ray's depth interval in every frustum is one point) and hit a slightly
    tilted plate (depth slope 1e-5 to 3e-3 per unit of u) exactly at a pixel boundary:
    there the fragment's depth interval and the ray's meet in a single value, and only the
    depth filter's rounding margin (``pad_w_rel``, ``pad_w_abs_rel``) keeps the fragment.
    ``build_kw`` goes to :func:`apit_drjit.build`; the test suite sabotages the margin with
    it (one float32 ulp inward) to show that this case detects a too-tight depth filter."""
    n_pix = 16
    c = CUBE_CENTER.astype(np.float64)
    b = -1.0 + 2.0 * np.arange(n_pix + 1) / n_pix
    rng = _rng("depth_plate")
    n = 2000 if fast else 20000
    leaks = tot = 0
    firsts = []
    for tilt in (1e-5, 1e-4, 1e-3, 3e-3):
        w0 = 0.3
        q = np.array([[-0.29, -0.29, 0], [0.29, -0.29, 0], [0.29, 0.29, 0], [-0.29, 0.29, 0]])
        q[:, 2] = w0 + tilt * q[:, 0]
        v = (q + c).astype(np.float32)
        f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
        acc = ad.build(v, f, CUBE_CENTER, n_pix, method, **build_kw)
        bi = b[rng.integers(n_pix // 4 + 1, 3 * n_pix // 4, n)]
        z0 = w0 / (1 - tilt * bi)        # the plate's depth where u = b_i on the ray's line
        xh = bi * z0
        side = np.where(rng.uniform(size=n) < 0.5, 1.0, -1.0)
        o = np.stack([xh - side * rng.uniform(0.01, 0.1, n), rng.uniform(-0.2, 0.2, n) * z0,
                      z0], -1) + c
        d = np.stack([side, np.zeros(n), np.zeros(n)], -1)
        o, d = o.astype(np.float32), d.astype(np.float32)
        h = hit_compare.as_hits(acc.intersect(o, d))
        ref = brute.intersect(v, f, o, d)
        leak = np.isfinite(ref.t) & ~np.isfinite(h.t)
        leaks += int(leak.sum())
        tot += int(np.isfinite(ref.t).sum())
        if leak.any():
            firsts.append(f"tilt {tilt:g}: {int(leak.sum())} leaks, first origin "
                          f"{o[leak][0].tolist()} direction {d[leak][0].tolist()}")
    return [record("cube/depth_boundary_plate", method,
                   "rays at constant face depth hitting a slightly tilted plate exactly at "
                   "pixel boundaries (fragment and ray depth intervals meet in one value): "
                   "0 leaks against the float64 brute force",
                   f"{4 * n} rays, {tot} hits in the brute force: {leaks} leaks",
                   leaks == 0 and tot == 4 * n, "; ".join(firsts))]
