"""Stability cases, geometry robustness: watertightness of closed meshes, scale and offset,
degenerate and nonfinite triangles, self-intersection of spawned rays.

Record format and criteria: :mod:`apit_ref.cases.common`.
"""
from __future__ import annotations

import apit_drjit as ad  # first: chooses libLLVM
import numpy as np

from .. import brute, hit_compare, meshes, raysets
from ..embree import EmbreeReference
from .common import (RAY_EPSILON, SHADOW_EPSILON, _base_box, _convex_inside, _inside_origins, _max,
                     _q, _rng, _unit, _winding, judge, record, ref_sub, sliver_sphere)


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
            h = hit_compare.as_hits(acc.intersect(o, d))
            ref = emb.intersect(o, d)
            lost = ~np.isfinite(h.t)
            leaks = int(lost.sum())
            emb_leaks = int((~np.isfinite(ref.t)).sum())
            c = hit_compare.compare_hits((v, f, info), o, d, h, ref)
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
                tol = hit_compare.ray_tolerance((v, f, info), o[bad], d[bad], ref_sub(ref, bad))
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
        h = hit_compare.as_hits(acc.intersect(o, d))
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


def _unexplained_needle_rays(scene, o, d, got, ref, c) -> int:
    """Rays of comparison ``c`` (``got`` against the float64 ``ref``) that disagree although
    the disputed crossing is farther than float32 reach from its triangle's boundary (the
    nearer hit's triangle), or whose (u, v) misses the hit point by more than float32 can
    resolve on that triangle (``FLOAT32_REACH * S * L / h``): rounding cannot explain them."""
    v, f, _ = scene
    idx = np.array(sorted(set(c.hit_mismatch) | set(c.t_off) | set(c.wrong_prim)), int)
    bad = 0
    if len(idx):
        got_first = np.isfinite(got.t[idx]) & ~(got.t[idx] > ref.t[idx])
        prim = np.where(got_first, got.prim[idx], ref.prim[idx])
        dist, height, _, scale = hit_compare.boundary_distance(v, f, prim, o[idx], d[idx])
        reach = hit_compare.FLOAT32_REACH * scale
        bad += int(((dist > reach) & (height > reach)).sum())
    uv = np.array(c.bad_uv, int)
    if len(uv):
        _, height, longest, scale = hit_compare.boundary_distance(v, f, got.prim[uv], o[uv],
                                                                  d[uv])
        tri = np.asarray(v, np.float64)[np.asarray(f, np.int64)[got.prim[uv]]]
        uu, ww = got.u[uv, None], got.v[uv, None]
        p_uv = (1 - uu - ww) * tri[:, 0] + uu * tri[:, 1] + ww * tri[:, 2]
        p_t = o[uv].astype(np.float64) + got.t[uv, None] * d[uv].astype(np.float64)
        err = np.linalg.norm(p_uv - p_t, axis=1)
        with np.errstate(divide="ignore"):
            reach = c.tol + hit_compare.FLOAT32_REACH * scale * longest / height
        bad += int((err > reach).sum())
    return bad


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
    for hh in (hit_compare.as_hits(acc.intersect(on, dn)), EmbreeReference(v, f).intersect(on, dn)):
        c = hit_compare.compare_hits(scene, on, dn, hh, ref)
        counts.append((len(c.leaks), len(c.hit_mismatch) + len(c.t_off) + len(c.wrong_prim),
                       len(c.bad_uv), _unexplained_needle_rays(scene, on, dn, hh, ref, c)))
    out.append(record(
        "degenerate/at_needles", method,
        "needles (0.6 long, 1e-6 wide) vs the float64 brute force: 0 leaks, and every "
        "disagreement (hit/miss, t beyond the suite tolerance, prim, (u, v)) decided by float32 "
        "rounding: the disputed crossing within float32 reach (16 eps32 x the coordinates) of "
        "its triangle's boundary, or on a triangle thinner than that; Embree's counts beside, "
        "for scale (its rounding depends on the CPU's instruction set, so it is no criterion)",
        f"{n} rays: ours leaks {counts[0][0]}, disagreements {counts[0][1]}, bad (u,v) "
        f"{counts[0][2]}, not explained by rounding {counts[0][3]}; Embree: leaks "
        f"{counts[1][0]}, disagreements {counts[1][1]}, bad (u,v) {counts[1][2]}, not "
        f"explained {counts[1][3]}", counts[0][0] == 0 and counts[0][3] == 0,
        "LIMIT of float32 (both intersectors): across a needle the barycentrics are "
        "ill-conditioned, so t along its 0.6 length is only known to ~0.6 x their relative "
        "error; the ray still hits something there (no leak)"))
    # ties between exact duplicates: the same prim whatever the batch order, and which one
    h = hit_compare.as_hits(acc.intersect(od, dd))
    perm = rng.permutation(n)
    h2 = hit_compare.as_hits(acc.intersect(od[perm], dd[perm]))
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
    c = c_center = np.float32([0.1, 0.05, 0.0])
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
    h = hit_compare.as_hits(acc.intersect(o, d))
    ref = brute.intersect(v[: n], f, o, d)
    cnt = acc.stats["nonfinite_triangles"]
    # Judged as the suite judges (hit_compare): a differing prim is allowed only as a tie (the
    # ray through an edge both triangles share, at the same t).
    c = hit_compare.compare_hits((v[:n], f, meshes.open_scene_info(v[:n], f, c_center)), o, d,
                                 h, ref)
    fails = c.failures(fraction=0.0, marginal_fraction=0.0)
    differ = int((h.prim != ref.prim).sum())
    out.append(record("degenerate/nonfinite_exclude", method,
                      "nonfinite='exclude': the 3 bad triangles counted in stats; every other "
                      "hit equals the brute force on the mesh without them (a differing prim "
                      "only as a tie at a shared edge)",
                      f"nonfinite_triangles = {cnt}; {differ} prims differ, {len(c.ties)} of "
                      f"them ties; {'; '.join(fails) or 'no failures'}",
                      cnt == 3 and not fails))
    return out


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
        h = hit_compare.as_hits(acc.intersect(o, d))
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
            hs = hit_compare.as_hits(acc.intersect(os_, dirs))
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
