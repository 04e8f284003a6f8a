"""Stability cases of the A-Buffer / A-PIT core (issue 6): stiff, extreme and bad inputs.

Each case is a function ``case(method, fast) -> list[record]`` (``method`` in
``("pit", "abuffer")``; ``fast`` picks the reduced sizes the test suite runs). A record is a
dict ``{case, method, criterion, measured, passed, note}``. Every criterion is judged
against an independent reference: Embree (``embreex``) for hits on big meshes, the float64
brute force of :mod:`apit_ref.brute` on small ones, or an analytic answer (a ray from inside
a closed mesh must hit; a ray from the centre of a sphere hits at a distance between its
inscribed and circumscribed radius). Nothing is compared with the code's own output.

Standard hit criterion (``STD``, :mod:`apit_ref.compare`): no leaks; hit/miss as the
reference for >= 99.99 % of the rays away from triangle edges (0.1 % at edges); ``t``
within ``1e-4 * D`` (D: scene diagonal) plus the float32 grazing term; another ``prim``
only as a tie; ``(prim, u, v)`` rebuilds the hit point; no ray at the walk's step cap.

Meshes come from ``$APIT_DATA_DIR``; a case that needs a missing one raises
:class:`apit_ref.MeshNotFoundError` (the tests skip on it).
"""
from __future__ import annotations

import resource
import time

import apit_drjit as ad  # first: chooses libLLVM
import numpy as np

from apit_ref import brute, compare, meshes, raysets
from apit_ref.embree import EmbreeReference

METHODS = ("pit", "abuffer")
STD = ("suite criteria: 0 leaks, hit/miss >= 99.99% (edges 0.1%), t within 1e-4 D "
       "+ grazing term, prim or tie, (prim,u,v) consistent, 0 capped")
#: Spawn offset of secondary rays, as Mitsuba's ``spawn_ray``: along the normal by
#: ``RAY_EPSILON * (1 + max |p|)``, RAY_EPSILON = 1500 * 2^-24 (Mitsuba's math::RayEpsilon).
RAY_EPSILON = 1500 * 2.0 ** -24
SHADOW_EPSILON = 10 * RAY_EPSILON


def record(case, method, criterion, measured, passed, note=""):
    return {"case": case, "method": method, "criterion": criterion, "measured": measured,
            "passed": bool(passed), "note": note}


def judge(case, method, scene, acc, o, d, ref, tmax=None, marginal_fraction=1e-3, note=""):
    """One record: the core's closest hits of ``(o, d, tmax)`` against reference hits.

    As the suite leaves out rays whose reference hit is within ``1e-6 D`` of the origin
    (they start on a surface), rays whose *own* hit lies on a triangle whose plane stays
    within ``1e-6 D`` of the ray from its origin to the hit are left out too and counted."""
    v, f, info = scene
    h = acc.intersect(o, d) if tmax is None else acc.intersect(o, d, tmax)
    capped = int(np.asarray(h.capped).astype(bool).sum())
    got = compare.as_hits(h)
    D = float(info["diagonal"])
    o = np.asarray(o, np.float32)
    d = np.asarray(d, np.float32)
    dlen = np.linalg.norm(d.astype(np.float64), axis=1)
    # Left out: the segment from the origin to our hit stays within 1e-6 D of the plane of
    # the triangle hit (the ray starts on it, or runs along it): not decidable in float32.
    near = got.prim >= 0
    if near.any():
        tri = np.asarray(v, np.float64)[np.asarray(f)[np.where(near, got.prim, 0)]]
        nrm = _unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
        o64 = o.astype(np.float64)
        with np.errstate(invalid="ignore"):
            end = o64 + np.where(near, got.t, 0)[:, None] * d
            d0 = np.abs(np.einsum("ij,ij->i", nrm, o64 - tri[:, 0]))
            d1 = np.abs(np.einsum("ij,ij->i", nrm, end - tri[:, 0]))
        near &= (d0 <= 1e-6 * D) & (d1 <= 1e-6 * D)
    keep = ~near
    sub = lambda x: None if x is None else (x[keep] if np.ndim(x) else x)  # noqa: E731
    ref = brute.Hits(ref.t[keep], ref.prim[keep], ref.u[keep], ref.v[keep])
    got = brute.Hits(got.t[keep], got.prim[keep], got.u[keep], got.v[keep])
    c = compare.compare_hits(scene, o[keep], d[keep], got, ref, sub(tmax))
    fails = c.failures(marginal_fraction=marginal_fraction)
    if capped:
        fails.append(f"{capped} capped")
    measured = (f"{len(o)} rays: leaks {len(c.leaks)}, hit/miss {len(c.hit_mismatch)} "
                f"({len(c.marginal)} at edges), t_off {len(c.t_off)}, wrong_prim "
                f"{len(c.wrong_prim)}, ties {len(c.ties)}, start on a surface "
                f"{len(c.ambiguous) + int(near.sum())} (left out)")
    if fails:
        note = "; ".join(fails) + ("\n" + c.report(per_category=2) if not note else "; " + note)
    return record(case, method, STD, measured, not fails, note)


def _q(x, q=0.999):
    return float(np.quantile(x, q)) if len(x) else 0.0


def _max(x):
    return float(np.max(x)) if len(x) else 0.0


def _unit(x):
    x = np.asarray(x, np.float64)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _rng(*key):
    import zlib
    return np.random.default_rng([zlib.crc32("/".join(map(str, key)).encode())])


# --------------------------------------------------------------------------------------
# Meshes made here
# --------------------------------------------------------------------------------------

def sliver_sphere(n_triangles: int = 100_000, radius: float = 1.0):
    """A closed sphere of slivers: two rings of ``n_triangles / 4`` vertices at latitude
    +-30 degrees, joined to the poles by fans and to each other by a band; every triangle is
    about 1 long and ``2 pi cos 30 / (n / 4)`` wide (aspect ~4,000 at 100,000 triangles)."""
    m = n_triangles // 4
    phi = 2 * np.pi * np.arange(m) / m
    lat = np.pi / 6
    ring = np.stack([np.cos(phi) * np.cos(lat), np.sin(phi) * np.cos(lat), np.full(m, np.sin(lat))], 1)
    v = np.vstack([ring, ring * [1, 1, -1], [[0, 0, 1], [0, 0, -1]]]) * radius
    i = np.arange(m)
    j = (i + 1) % m
    north, south = 2 * m, 2 * m + 1
    f = np.vstack([np.stack([i, j, np.full(m, north)], 1),
                   np.stack([m + j, m + i, np.full(m, south)], 1),
                   np.stack([i, m + i, j], 1), np.stack([j, m + i, m + j], 1)])
    return v.astype(np.float32), f.astype(np.int32)


def ref_sub(h, idx):
    return brute.Hits(h.t[idx], h.prim[idx], h.u[idx], h.v[idx])


def _winding(v, f, p, chunk=64):
    """Generalised winding number of points ``p`` (float64; ~1 inside a closed mesh)."""
    tri = np.asarray(v, np.float64)[f]
    out = np.zeros(len(p))
    for s in range(0, len(p), chunk):
        a = tri[None, :, 0] - p[s:s + chunk, None]
        b = tri[None, :, 1] - p[s:s + chunk, None]
        c = tri[None, :, 2] - p[s:s + chunk, None]
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        det = np.einsum("ijk,ijk->ij", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ijk,ijk->ij", a, b) * lc
               + np.einsum("ijk,ijk->ij", b, c) * la + np.einsum("ijk,ijk->ij", c, a) * lb)
        out[s:s + chunk] = np.arctan2(det, den).sum(1) / (2 * np.pi)
    return out


def _convex_inside(v, f, p, chunk=256):
    """For a closed convex mesh: 1.0 where ``p`` is strictly inside every face plane, else
    0.0 (the winding number of a convex mesh, at a fraction of its cost)."""
    tri = np.asarray(v, np.float64)[f]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    cen = tri.mean((0, 1))
    nrm *= np.sign(np.einsum("ij,ij->i", nrm, tri[:, 0] - cen))[:, None]  # outward
    off = np.einsum("ij,ij->i", nrm, tri[:, 0])
    out = np.zeros(len(p))
    for s in range(0, len(p), chunk):
        out[s:s + chunk] = ((np.asarray(p[s:s + chunk], np.float64) @ nrm.T - off).max(1) < 0)
    return out


def _inside_origins(v, f, k, rng, depth=0.004, winding=None):
    """``k`` points strictly inside a closed mesh: centroids stepped inward, kept where the
    winding number is 1."""
    winding = winding or _winding
    tri = np.asarray(v, np.float64)[f]
    nrm = _unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
    sign = 1.0 if vol > 0 else -1.0  # outward normals
    idx = rng.choice(len(f), size=3 * k)
    p = tri[idx].mean(1) - sign * depth * nrm[idx]
    w = winding(v, f, p)
    p = p[np.abs(w - 1) < 1e-3][:k]
    return p.astype(np.float32)


# --------------------------------------------------------------------------------------
# Watertightness
# --------------------------------------------------------------------------------------

def _watertight_mesh(name, fast):
    if name == "armadillo":
        v, f = meshes.load_mesh("armadillo")
        v = meshes.normalize_mesh(v, 1.0)
        return v, f, np.float32([0.125, 0.1875, 0.8125])
    if name == "fine_sphere":
        v, f = meshes.icosphere(4 if fast else 6, 0.5)
        return v, f, np.float32([0.03125, 0.0625, -0.09375])
    v, f = sliver_sphere(20_000 if fast else 100_000, 0.5)
    return v, f, np.float32([0.03125, 0.0625, -0.09375])


def watertight(mesh_name):
    def case(method, fast):
        v, f, center = _watertight_mesh(mesh_name, fast)
        # the spheres are convex: their winding number is a plane test
        winding = _winding if mesh_name == "armadillo" else _convex_inside
        rng = _rng("watertight", mesh_name)
        k = 2000 if fast else 20000
        origins = _inside_origins(v, f, 60 if fast else 200, rng, winding=winding)
        pick = lambda n: origins[rng.integers(0, len(origins), n)]  # noqa: E731
        ev = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
        edges = np.unique(ev, axis=0)
        e = edges[rng.integers(0, len(edges), k)]
        s = rng.choice([0.5, 0.25, 0.125], k)[:, None]
        on_edge = (v[e[:, 0]] * (1 - s) + v[e[:, 1]] * s).astype(np.float32)
        vid = rng.integers(0, len(v), k)
        if mesh_name == "sliver_sphere":  # the poles: 1/4 of all triangles meet at each
            vid[: k // 4] = len(v) - 1 - rng.integers(0, 2, k // 4)
        families = {  # name -> (target points, the mesh vertices that define each target)
            "vertices": (v[vid], np.stack([vid, vid], 1)),
            "edges": (on_edge, e),
            "random": (None, None),
        }
        acc = ad.build(v, f, center, 16 if fast else 64, method)
        info = meshes.open_scene_info(v, f, center, name=mesh_name)
        emb = EmbreeReference(v, f)
        out = []
        for fam, (target, ids) in families.items():
            o = pick(k)
            d = (target - o) if target is not None else _unit(rng.normal(size=(k, 3)))
            d = np.asarray(d, np.float32)
            h = compare.as_hits(acc.intersect(o, d))
            ref = emb.intersect(o, d)
            lost = ~np.isfinite(h.t)
            leaks = int(lost.sum())
            emb_leaks = int((~np.isfinite(ref.t)).sum())
            c = compare.compare_hits((v, f, info), o, d, h, ref)
            bad = np.array(sorted(set(c.hit_mismatch) | set(c.t_off) | set(c.wrong_prim)), int)
            touch = cross_ok = shared = 0
            if target is not None and len(bad):
                # Aimed exactly at a vertex / an edge point (t = 1): whether the ray touches
                # the surface there is decided by what lies just past the target.
                past = winding(v, f, o[bad] + 1.0005 * d[bad].astype(np.float64))
                ours_at = np.abs(h.t[bad] - 1) <= 1e-5
                ref_at = np.abs(ref.t[bad] - 1) <= 1e-5
                is_touch = (np.abs(past - 1) < 1e-3) & (ours_at | ref_at)
                is_cross = (np.abs(past) < 1e-3) & ours_at
                # Either triangle that shares the aimed-at edge / vertex, at the same t (the
                # suite's tolerance): whose side of the shared edge the crossing falls on is
                # below float32 resolution for slivers (barycentrics of 1e-4 are 1e-8 wide).
                tol = compare.ray_tolerance((v, f, info), o[bad], d[bad], ref_sub(ref, bad))
                fo = f[np.maximum(h.prim[bad], 0)]
                shares = (h.prim[bad] >= 0) & np.all(
                    (fo[:, :, None] == ids[bad][:, None, :]).any(1), axis=1)
                same_t = np.abs(h.t[bad] - ref.t[bad]) * np.linalg.norm(d[bad], axis=1) <= tol
                is_share = shares & same_t & ~(is_touch | is_cross)
                touch, cross_ok = int(is_touch.sum()), int(is_cross.sum())
                shared = int(is_share.sum())
                bad = bad[~(is_touch | is_cross | is_share)]
            note = ""
            if leaks:
                note = (f"first leak: origin {o[lost][0].tolist()}, direction "
                        f"{d[lost][0].tolist()}; ")
            if len(bad):
                note += "disagreements with Embree not explained by touching: " + "; ".join(
                    c.describe(int(i)) for i in bad[:3])
            out.append(record(
                f"watertight/{mesh_name}/{fam}", method,
                "0 leaks: every ray from strictly inside the closed mesh (winding number 1) "
                "hits; every other disagreement with Embree is a ray aimed at a vertex/edge "
                "point: touching the surface there (winding number past it decides), or the "
                "other triangle sharing it at the same t",
                f"{k} rays from {len(origins)} inside points, {len(f):,} triangles: {leaks} leaks "
                f"(Embree: {emb_leaks}); disagreements with Embree {len(bad) + touch + cross_ok + shared}: "
                f"{touch} touching at the target, {cross_ok} crossing the surface at the target "
                f"where ours hits it, {shared} on the other triangle sharing the aimed-at edge/vertex at "
                f"the same t, {len(bad)} unexplained; ties {len(c.ties)}",
                leaks == 0 and len(bad) == 0, note))
        return out
    case.__name__ = f"watertight_{mesh_name}"
    return case


# --------------------------------------------------------------------------------------
# Scale and offset
# --------------------------------------------------------------------------------------

SCALES = [("scale 1e-4", 1e-4, 0.0), ("scale 1e4", 1e4, 0.0), ("offset 1e3", 1.0, 1e3),
          ("offset 1e5", 1.0, 1e5), ("offset 1e7", 1.0, 1e7)]


def _base_box(fast):
    try:
        if fast:
            raise meshes.MeshNotFoundError("fast: the small icosphere")
        return meshes.bunny_box(), "bunny"
    except meshes.MeshNotFoundError:
        return meshes.mesh_in_box(meshes.icosphere(3, 1.0)), "icosphere(3)"


def scale_offset(label, scale, offset):
    def case(method, fast):
        (v, f, info), base = _base_box(fast)
        n = 1000 if fast else 5000
        o1, d1, _ = raysets.random_inside((v, f, info), n, 11, 32)
        o2, d2, _ = raysets.from_center((v, f, info), n, 12, 32)
        T = np.array([1.0, 1.0, 1.0]) * offset
        tr = lambda p: (np.asarray(p, np.float64) * scale + T).astype(np.float32)  # noqa: E731
        vs = tr(v)
        o = tr(np.vstack([o1, o2]))
        d = np.vstack([d1, d2]).astype(np.float32)
        D = info["diagonal"] * scale
        inf2 = dict(info, box_lo=info["box_lo"] * scale + T, box_hi=info["box_hi"] * scale + T,
                    diagonal=D, center=tr(info["center"][None])[0])
        acc = ad.build(vs, f, inf2["center"], 32, method)
        h = compare.as_hits(acc.intersect(o, d))
        ref = EmbreeReference(vs, f).intersect(o, d)
        exact = brute.intersect(vs, f, o, d)  # float64 on the same float32 input
        # Rays that start on a surface (exact t <= 1e-6 D) are left out, as in the suite:
        # the core counts 0 < t, Embree and the float64 reference 0 <= t.
        amb = np.isfinite(exact.t) & (exact.t <= 1e-6 * D)
        inside = np.all((o > inf2["box_lo"]) & (o < inf2["box_hi"]), axis=1) & ~amb
        leaks = int((inside & ~np.isfinite(h.t) & np.isfinite(ref.t)).sum())
        mism = int(((np.isfinite(h.t) != np.isfinite(ref.t)) & ~amb).sum())
        both = np.isfinite(h.t) & np.isfinite(ref.t) & ~amb
        err = np.abs(h.t - ref.t)[both] / D  # |d| = 1
        both_e = np.isfinite(exact.t) & np.isfinite(ref.t) & ~amb
        err_ref = np.abs(ref.t - exact.t)[both_e] / D
        both_o = np.isfinite(exact.t) & np.isfinite(h.t) & ~amb
        err_own = np.abs(h.t - exact.t)[both_o] / D
        p999 = float(np.quantile(err, 0.999)) if len(err) else 0.0
        ulp = float(np.spacing(np.float32(max(offset, scale * 1.25))))
        passed = leaks == 0 and mism <= 1e-3 * len(o) and p999 <= 1e-4
        tri = vs.astype(np.float64)[f]
        degen = int((np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                    axis=1) == 0).sum())
        note = (f"{int(amb.sum())} rays start on a surface (left out); {degen} of {len(f)} "
                f"triangles are degenerate after rounding to float32; Embree vs exact float64 "
                f"(same float32 input): p99.9 {_q(err_ref):.2e} D; ours vs exact: p99.9 "
                f"{_q(err_own):.2e} D")
        out = [record(f"scale_offset/{label}/vs_embree", method,
                      "same float32 input: 0 leaks, hit/miss vs Embree >= 99.9%, |t - t_Embree| "
                      "<= 1e-4 D for 99.9% of rays (D: scene diagonal; rays starting on a "
                      "surface left out)",
                      f"{base} box, D={D:.3g}, {len(o)} rays: leaks {leaks}, hit/miss {mism}, "
                      f"t error p99.9 {p999:.2e} D, max {_max(err):.2e} D", passed, note)]
        # The answer of the scene as meant, before rounding: the untransformed scene's hits
        # (float64 brute force; exact there), t scaled (a translation leaves t alone).
        truth = brute.intersect(v, f, np.vstack([o1, o2]), d)
        truth.t = truth.t * scale
        errs, mms = [], []
        for hh in (h, ref):
            ok = np.isfinite(truth.t) & np.isfinite(hh.t) & ~amb
            errs.append(np.abs(hh.t - truth.t)[ok] / D)
            mms.append(int(((np.isfinite(truth.t) != np.isfinite(hh.t)) & ~amb).sum()))
        p_own = _q(errs[0])
        passed = mms[0] <= 1e-3 * len(o) and p_own <= 1e-4
        note = (f"float32 spacing at the scene's coordinates: {ulp:.3g} = {ulp / D:.1e} D; "
                f"Embree on the same rounded input: hit/miss {mms[1]}, t error p99.9 "
                f"{_q(errs[1]):.2e} D")
        if not passed:
            note = ("LIMIT (float32 cannot hold the answer): rounding the input to float32 "
                    f"alone moves vertices and ray origins by up to {ulp / 2:.3g} "
                    f"= {ulp / 2 / D:.1e} D, more than the 1e-4 D tolerance; Embree on the same "
                    "input fails alike. " + note)
        out.append(record(f"scale_offset/{label}/vs_exact", method,
                          "vs the exact (float64, unrounded) answer: hit/miss >= 99.9%, |t - t_exact| "
                          "<= 1e-4 D for 99.9% of rays",
                          f"hit/miss {mms[0]}, t error p99.9 {p_own:.2e} D, max {_max(errs[0]):.2e} D",
                          passed, note))
        return out
    case.__name__ = "scale_offset_" + label.replace(" ", "_")
    return case


# --------------------------------------------------------------------------------------
# The cube itself: origins at / near the centre, seams, pixel boundaries, special triangles
# --------------------------------------------------------------------------------------

CUBE_CENTER = np.float32([0.125, 0.1875, 0.8125])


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
    return out


# --------------------------------------------------------------------------------------
# Degenerate geometry
# --------------------------------------------------------------------------------------

def _degenerate_scene(fast):
    """A soup with zero-area, collinear and needle triangles, exact duplicates (same corners,
    the copy later in the list) and coplanar overlapping copies (shifted within their plane),
    inside a closed box. Returns the scene and the index pairs of the duplicates."""
    rng = _rng("degenerate")
    n = 200 if fast else 1000
    v, f = meshes.triangle_soup(n, seed=3, degenerate=True)  # + a repeated-vertex and a collinear one
    tri = v[f].astype(np.float64)
    p = rng.uniform(-0.8, 0.8, (40, 3))
    e = _unit(rng.normal(size=(40, 3)))
    s = _unit(np.cross(e, rng.normal(size=(40, 3))))
    needles = np.stack([p, p + 0.6 * e, p + 0.3 * e + 1e-6 * s], 1)  # aspect 6e5
    zero = np.stack([p, p, p], 1)[:10]
    k = rng.choice(n, 30, replace=False)
    dup = tri[k]
    shift = tri[k] + 0.3 * (tri[k][:, 1:2] - tri[k][:, 0:1])  # same plane, overlapping
    all_tri = np.concatenate([tri, needles, zero, dup, shift]).astype(np.float32)
    fv = all_tri.reshape(-1, 3)
    ff = np.arange(len(fv)).reshape(-1, 3)
    dup_first = len(tri) + len(needles) + len(zero)
    pairs = np.stack([k, dup_first + np.arange(len(k))], 1)
    walls = meshes.box_walls((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
    vv, fff = meshes.combine([(fv, ff), walls])
    info = {"name": "degenerate", "box_lo": np.full(3, -1.5), "box_hi": np.full(3, 1.5),
            "closed": True, "center": np.float32([0.0625, -0.125, 0.1875]),
            "diagonal": float(np.sqrt(27) * 1.5 * 2 / 3 * 1.5)}
    info["diagonal"] = float(np.linalg.norm([3.0, 3.0, 3.0]))
    return (vv, fff, info), pairs, needles.astype(np.float32), len(zero) + 2


def degenerate(method, fast):
    scene, pairs, needles, n_zero = _degenerate_scene(fast)
    v, f, info = scene
    acc = ad.build(v, f, info["center"], 16 if fast else 64, method)
    rng = _rng("degenerate/rays")
    n = 2000 if fast else 20000
    out = []
    o, d, _ = raysets.random_inside(scene, n, 1, 16)
    out.append(judge("degenerate/random", method, scene, acc, o, d, brute.intersect(v, f, o, d)))
    # aimed at needles (along their long axis' middle) and at the duplicated triangles
    w = rng.dirichlet([1, 1, 1], n)
    tri = v[f[pairs[rng.integers(0, len(pairs), n), 0]]].astype(np.float64)
    target = np.einsum("ij,ijk->ik", w, tri)
    o = raysets._inside_points(info, rng, n)
    od, dd = o.astype(np.float32), (target - o).astype(np.float32)
    out.append(judge("degenerate/at_duplicates", method, scene, acc, od, dd,
                     brute.intersect(v, f, od, dd)))
    nt = needles[rng.integers(0, len(needles), n)].astype(np.float64)
    target = nt[:, 0] + rng.uniform(0.05, 0.95, (n, 1)) * (nt[:, 2] - nt[:, 0]) * [[1]]
    o = raysets._inside_points(info, rng, n)
    on, dn = o.astype(np.float32), (target - o).astype(np.float32)
    ref = brute.intersect(v, f, on, dn)
    counts = []
    for hh in (compare.as_hits(acc.intersect(on, dn)), EmbreeReference(v, f).intersect(on, dn)):
        c = compare.compare_hits(scene, on, dn, hh, ref)
        counts.append((len(c.leaks), len(c.hit_mismatch) + len(c.t_off) + len(c.wrong_prim),
                       len(c.bad_uv)))
    out.append(record(
        "degenerate/at_needles", method,
        "needles (0.6 long, 1e-6 wide) vs the float64 brute force: 0 leaks, and no more "
        "disagreements (hit/miss, t beyond the suite tolerance, prim) than Embree on the same rays",
        f"{n} rays: ours leaks {counts[0][0]}, disagreements {counts[0][1]}, bad (u,v) "
        f"{counts[0][2]}; Embree: leaks {counts[1][0]}, disagreements {counts[1][1]}, bad (u,v) "
        f"{counts[1][2]}", counts[0][0] == 0 and counts[0][1] <= counts[1][1],
        "LIMIT of float32 (both intersectors): across a needle the barycentrics are "
        "ill-conditioned, so t along its 0.6 length is only known to ~0.6 x their relative "
        "error; the ray still hits something there (no leak)"))
    # ties between exact duplicates: the same prim whatever the batch order, and which one
    h = compare.as_hits(acc.intersect(od, dd))
    perm = rng.permutation(n)
    h2 = compare.as_hits(acc.intersect(od[perm], dd[perm]))
    same = np.array_equal(h.prim[perm], h2.prim) and np.array_equal(h.t[perm], h2.t)
    lo, hi = set(pairs[:, 0].tolist()), set(pairs[:, 1].tolist())
    on_pair = np.isin(h.prim, pairs.ravel())
    n_lo = int(np.isin(h.prim[on_pair], list(lo)).sum())
    out.append(record(
        "degenerate/duplicate_tie_rule", method,
        "nearest of a tie reported consistently: a ray's result does not depend on its place "
        "in the batch; of an exact duplicate pair the lower index is reported",
        f"{int(on_pair.sum())} rays hit a duplicated triangle: {n_lo} report the lower index, "
        f"{int(on_pair.sum()) - n_lo} the higher; permuted batch identical: {same}",
        same and n_lo == int(on_pair.sum()),
        "the walk keeps a hit only if strictly nearer (t < best_t) and tests fragments in "
        "triangle order within a pixel / tree node"))
    deg = acc.stats["degenerate_triangles"]
    out.append(record("degenerate/zero_area_counted", method,
                      "zero-area and collinear triangles are left out and counted",
                      f"stats degenerate_triangles = {deg}, built with {n_zero}", deg == n_zero))
    return out


def nonfinite(method, fast):
    v, f = meshes.icosphere(2, 1.0)
    n = len(v)
    v = np.concatenate([v, [[np.nan, 0, 0], [0, np.inf, 0], [1, 1, -np.inf]]]).astype(np.float32)
    f2 = np.concatenate([f, [[n, 1, 2], [3, n + 1, 4], [5, 6, n + 2]]])
    c = np.float32([0.1, 0.05, 0.0])
    try:
        ad.build(v, f2, c, 8, method)
        msg, ok1 = "no error", False
    except ValueError as e:
        msg, ok1 = str(e), f"face {len(f)}" in str(e) and "nonfinite='exclude'" in str(e)
    out = [record("degenerate/nonfinite_error", method,
                  "NaN / inf vertices: by default a ValueError naming the first face and the "
                  "way out", msg[:160], ok1)]
    acc = ad.build(v, f2, c, 8, method, nonfinite="exclude")
    rng = _rng("nonfinite")
    d = _unit(rng.normal(size=(2000, 3))).astype(np.float32)
    o = np.tile(c, (2000, 1))
    h = compare.as_hits(acc.intersect(o, d))
    ref = brute.intersect(v[: n], f, o, d)
    cnt = acc.stats["nonfinite_triangles"]
    bad = int((h.prim != ref.prim).sum() - 0)
    t_ok = np.allclose(h.t, ref.t, rtol=1e-5, atol=0)
    out.append(record("degenerate/nonfinite_exclude", method,
                      "nonfinite='exclude': the 3 bad triangles counted in stats; every other "
                      "hit equals the brute force on the mesh without them",
                      f"nonfinite_triangles = {cnt}; {bad} prims differ (ties included), "
                      f"t within 1e-5 rel: {t_ok}", cnt == 3 and t_ok))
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
# Self-intersection of spawned rays
# --------------------------------------------------------------------------------------

def spawn_origin(p, n, d, eps=None):
    """Mitsuba's ``spawn_ray`` offset: ``p + n * eps * (1 + max|p|)`` on the side ``d`` goes."""
    eps = RAY_EPSILON if eps is None else eps
    p = np.asarray(p, np.float64)
    mag = eps * (1 + np.abs(p).max(1, keepdims=True))
    side = np.sign(np.einsum("ij,ij->i", n, d))[:, None]
    return (p + side * mag * n).astype(np.float32)


SELF_CASES = {  # name -> (triangle corners (float64), camera position)
    "large": (np.array([[-5e3, -5e3, 0.0], [5e3, -4e3, 1.0], [0.0, 5e3, -1.0]]), (1.0, 2.0, 3e3)),
    "small": (np.array([[0.3, 0.2, 0.1], [0.3001, 0.2, 0.1], [0.3, 0.2001, 0.10001]]),
              (0.30003, 0.20004, 0.1003)),
    "far": (np.array([[1e5, 1e5, 1e5], [1e5 + 1, 1e5, 1e5], [1e5, 1e5 + 1, 1e5 + 0.5]]),
            (1e5 + 0.25, 1e5 + 0.25, 1e5 + 20.0)),
}


def self_intersection(size):
    def case(method, fast):
        tri, cam = SELF_CASES[size]
        nrm = _unit(np.cross(tri[1] - tri[0], tri[2] - tri[0]))
        if np.dot(nrm, np.asarray(cam) - tri[0]) < 0:
            nrm = -nrm
        pmax = np.abs(tri).max()
        gap = 4 * RAY_EPSILON * (1 + pmax)  # the close neighbour: 4 spawn offsets below
        below = tri - gap * nrm
        v = np.vstack([tri, below]).astype(np.float32)
        f = np.array([[0, 1, 2], [3, 4, 5]])
        n = 2000 if fast else 20000
        rng = _rng("self", size)
        w = rng.dirichlet([1, 1, 1], n) * 0.9 + 0.1 / 3  # away from the edges
        target = (w @ v[:3].astype(np.float64))
        cam32 = np.float32(cam)
        o = np.tile(cam32, (n, 1))
        d = (target - o).astype(np.float32)
        acc = ad.build(v, f, cam32, 16, method)
        emb = EmbreeReference(v, f)
        h = compare.as_hits(acc.intersect(o, d))
        prim_hit = h.prim == 0
        # the hit point as a renderer rebuilds it (float32 barycentric interpolation)
        u, vv = h.u.astype(np.float32)[:, None], h.v.astype(np.float32)[:, None]
        p32 = v[:3]
        p = ((1 - u - vv) * p32[0] + u * p32[1] + vv * p32[2]).astype(np.float32)
        nn = np.tile(nrm, (n, 1))
        dd = d.astype(np.float64)
        refl = (dd - 2 * np.einsum("ij,ij->i", dd, nn)[:, None] * nn).astype(np.float32)
        hemi = _unit(rng.normal(size=(n, 3)))
        hemi = np.where(np.einsum("ij,ij->i", hemi, nn)[:, None] > 0, hemi, -hemi)
        trans = -hemi  # into the other side, where the close neighbour is
        light = np.float32(cam) + np.float32(nrm * 10 * (1 + pmax) * 1e-3)
        rows = []
        self_hits = missed = 0
        for name, dirs in (("reflect", refl), ("hemisphere", hemi), ("transmit", trans)):
            dirs = np.asarray(dirs, np.float32)
            os_ = spawn_origin(p, nn, dirs)
            hs = compare.as_hits(acc.intersect(os_, dirs))
            ref = emb.intersect(os_, dirs)
            sh = int(((hs.prim == 0) & prim_hit).sum())
            self_hits += sh
            if name == "transmit":
                missed += int(((ref.prim == 1) & (hs.prim != 1) & prim_hit).sum())
            rows.append(f"{name}: {sh} self-hits")
        ls = spawn_origin(p, nn, light - p)
        occ = np.asarray(acc.occluded(ls, (light - ls).astype(np.float32), 1 - SHADOW_EPSILON)).astype(bool)
        false_occ = int((occ & prim_hit).sum())
        return [record(
            f"self_intersection/{size}", method,
            "rays spawned from hit points (Mitsuba's spawn offset RayEpsilon (1 + max|p|)) along "
            "the reflection, the hemisphere above and below, and shadow rays to a light: 0 hits "
            "on the source triangle, 0 false occlusions, and every ray below hits the parallel "
            "neighbour 4 offsets away whenever Embree does",
            f"{int(prim_hit.sum())} primary hits on the triangle (size {np.ptp(tri, 0).max():.3g}, "
            f"|p| {pmax:.3g}, offset {RAY_EPSILON * (1 + pmax):.3g}); " + ", ".join(rows)
            + f"; shadow: {false_occ} false occlusions; close neighbour missed {missed}",
            self_hits == 0 and false_occ == 0 and missed == 0 and prim_hit.sum() > 0.9 * n)]
    case.__name__ = f"self_intersection_{size}"
    return case


# --------------------------------------------------------------------------------------
# Sizes and resources
# --------------------------------------------------------------------------------------

def resolution_extremes(method, fast):
    (v, f, info), base = _base_box(fast)
    out = []
    for n_pix in (1, 512 if fast else 2048):
        o, d, _ = raysets.random_inside((v, f, info), 1000 if fast else 5000, 21, n_pix)
        t0 = time.perf_counter()
        acc = ad.build(v, f, info["center"], n_pix, method)
        bs = time.perf_counter() - t0
        r = judge(f"sizes/resolution_{n_pix}", method, (v, f, info), acc, o, d,
                  EmbreeReference(v, f).intersect(o, d))
        r["measured"] += (f"; {base} box, {acc.stats['fragments']:,} fragments, "
                          f"{acc.stats['bytes'] / 2**20:.0f} MiB, build {bs:.1f} s")
        out.append(r)
        del acc
    return out


def tiny_scenes(method, fast):
    out = []
    rng = _rng("tiny")
    o = rng.uniform(-2, 2, (1000, 3)).astype(np.float32)
    d = _unit(rng.normal(size=(1000, 3))).astype(np.float32)
    try:
        acc = ad.build(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), (0, 0, 0), 8, method)
        h = compare.as_hits(acc.intersect(o, d))
        occ = np.asarray(acc.occluded(o, d)).astype(bool)
        ok, m = bool((h.prim < 0).all() and np.isinf(h.t).all() and not occ.any()), \
            f"{int((h.prim >= 0).sum())} hits, {int(occ.sum())} occluded of 1000"
    except Exception as e:  # an error is a failure here: an empty scene is valid input
        ok, m = False, f"{type(e).__name__}: {e}"
    out.append(record("sizes/empty_scene", method, "an empty scene builds; every ray misses",
                      m, ok))
    v, f = meshes.single_triangle()
    acc = ad.build(v, f, (0.2, 0.2, 1.0), 8, method)
    info = meshes.open_scene_info(v, f, (0.2, 0.2, 1.0))
    o2 = np.vstack([np.tile(np.float32([0.2, 0.2, 1.0]), (500, 1)), o[:500]])
    out.append(judge("sizes/one_triangle", method, (v, f, info), acc, o2, d,
                     brute.intersect(v, f, o2, d)))
    # camera inside a closed mesh: the centre inside an icosphere; every ray from it hits
    sv, sf = meshes.icosphere(3, 1.0)
    c = np.float32([0.1, -0.2, 0.05])
    acc = ad.build(sv, sf, c, 16, method)
    oc = np.tile(c, (2000, 1))
    dc = _unit(rng.normal(size=(2000, 3))).astype(np.float32)
    t = np.asarray(acc.intersect(oc, dc).t)
    ref = brute.intersect(sv, sf, oc, dc)
    out.append(record("sizes/camera_inside_mesh", method,
                      "centre inside a closed sphere: every ray from it hits, t = brute force "
                      "within 1e-6 relative",
                      f"2000 rays: {int((~np.isfinite(t)).sum())} leaks, max rel t error "
                      f"{np.max(np.abs(t - ref.t) / ref.t):.2e}",
                      np.isfinite(t).all() and np.allclose(t, ref.t, rtol=1e-6)))
    return out


def budget_refusal(method, fast):
    """Two stages: the per-pixel arrays (checked before any upload) and the candidate
    (triangle, pixel) pairs, the fragment estimate (checked before the big stage)."""
    out = []
    for stage, (v, f), n_pix, budget, what in (
            ("pixel_arrays", meshes.icosphere(3, 1.0), 4096, 256 << 20, "per-pixel arrays"),
            ("fragment_estimate", meshes.box_walls((-1, -1, -1), (1, 1, 1)), 1024, 128 << 20,
             "candidate (triangle, pixel) pairs")):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t0 = time.perf_counter()
        try:
            ad.build(v, f, (0.1, 0.2, 0.3), n_pix, method, max_bytes=budget)
            msg, ok = "no error", False
        except ad.BudgetError as e:
            msg = str(e)
            ok = (f"max_bytes={budget / 2**30:.2f} GiB" in msg and f"resolution={n_pix}" in msg
                  and what in msg)
        dt = time.perf_counter() - t0
        grew = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
        out.append(record(
            f"sizes/budget_refusal_{stage}", method,
            "an estimate over max_bytes: BudgetError naming the estimate, the budget and the "
            "stage, raised before that stage allocates (peak RSS grows < 64 MiB)",
            f"{msg[:220]} (after {dt * 1e3:.0f} ms; peak RSS grew {grew:.0f} MiB)",
            ok and grew < 64))
    return out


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
    h = compare.as_hits(acc.intersect(o, d))
    ref = brute.intersect(v, f, o, d)
    leaks = ~np.isfinite(h.t)
    info = meshes.open_scene_info(v, f, CUBE_CENTER, name="plate")
    cmp_ = compare.compare_hits((v, f, info), o, d, h, ref)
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
        h = compare.as_hits(acc.intersect(o, d))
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


CASES = ([watertight(m) for m in ("armadillo", "fine_sphere", "sliver_sphere")]
         + [scale_offset(*s) for s in SCALES]
         + [cube, pixel_boundary_plate, depth_boundary_plate, small_sphere_around_center, degenerate, nonfinite]
         + [deep_pixels(k) for k in ("edge_on_stack", "shells_sorted", "shells_shuffled")]
         + [self_intersection(s) for s in SELF_CASES]
         + [resolution_extremes, tiny_scenes, budget_refusal])
