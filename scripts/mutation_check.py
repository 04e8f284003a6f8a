"""The project's mutation check: named defects, each applied alone to a copy of the
repository, and the tests meant to catch it run there.

Each :class:`Mutation` names a defect that a real change could bring (a padding dropped, a
fallback removed, a threshold loosened, a classifier fooled), the exact source it replaces and
with what, and the small test selection that is meant to catch it. For each, the script puts
the original back, applies the one mutation, runs that selection in the copy and records
whether it failed (*caught*), passed (*survived*), or whether the snippet is no longer in the
file (*not applied*: the code moved, so the list needs updating, which is also a finding).
A first run of every selection without any mutation (``--no-baseline`` skips it) shows that
the selections pass as they are, so that *caught* means the mutation's doing.

Why a hand-written list and not a mutation tool (cosmic-ray, mutmut): those mutate operators
and constants at random, one site at a time, and judge by the whole suite. Here the defects
worth catching are specific and meaningful in Dr.Jit code (a padding of the depth intervals
at build *and* query, the float64 fallback of the watertight test, a leaked shadow ray), many
span two files at once, and most random operator flips in traced kernels either fail to trace
at all or change nothing observable; and the project's suite takes 15+ minutes, so each
defect is matched with the few tests meant for it. The list is the record of what the tests
are claimed to guard.

The copy: the tracked and untracked-but-not-ignored files (``git ls-files -co
--exclude-standard``, without ``reports/``), with ``apit_mitsuba`` a symbolic link to
``plugin/`` (what the editable install maps), and ``PYTHONPATH`` set to the copy, so that its
packages shadow the editable install of the working tree. Dr.Jit's kernel cache is shared,
harmlessly: a mutated kernel has another hash.

    .venv/bin/python scripts/mutation_check.py [--only NAME ...] [--list] [--out FILE]

Writes the table to stdout and, with ``--out``, a Markdown report (date, machine, commit).
Not part of the test suite (minutes, not seconds); the README's release steps run it.
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Mutation:
    """One named defect: ``edits`` are ``(file, exact snippet, replacement)``, all applied
    together; ``tests`` a pytest selection (paths, node ids, ``-k`` expressions); ``guards``
    says which test is meant to catch it and why."""

    name: str
    edits: list
    tests: list
    guards: str
    result: dict = field(default_factory=dict)


MUTATIONS = [
    Mutation(
        "depth padding zero at build and query",
        [("apit_drjit/accel.py", "pad_w_rel: float = 1e-5, pad_w_abs_rel: float = 1e-6,",
          "pad_w_rel: float = 0.0, pad_w_abs_rel: float = 0.0,")],
        ["tests/test_depth_margins.py", "-k", "depth_padding"],
        "test_depth_margins::test_depth_padding_keeps_a_plate_hit_at_the_pixels_depth_extreme "
        "(pit and fast, closest and any hit, vs the float64 and the float32 watertight brute "
        "force): constant-depth rays crossing a nearly face-parallel plate within 2 float32 "
        "spacings of a pixel's deepest or shallowest edge, starting in that pixel and heading "
        "away from the edge, so that no neighbouring pixel rescues them; the corner rays' "
        "rounding puts the pixel's depth extreme up to ~2 spacings inside the exact one"),
    Mutation(
        "fragment's upper and ray's lower depth end unpadded (whi >= lo without margin)",
        [("apit_drjit/fragments.py", 'wmax = r["zmax"] + pad', 'wmax = r["zmax"]'),
         ("apit_drjit/walk.py", "return lo - pad, hi + pad", "return lo, hi + pad")],
        ["tests/test_depth_margins.py", "-k", "depth_padding"],
        "as above (its deep-edge rays, N16 plate). This replaces 'unpadded upper end of the "
        "depth intervals' (wmax and the ray's hi unpadded), which cannot be caught by rounding: "
        "each overlap test (wmin - pad <= hi, wmax >= lo - pad) still had one padded side, a "
        "margin of 1e-5 relative against errors of ~2 float32 spacings (~2.4e-7)"),
    Mutation(
        "watertight test without its float64 fallback",
        [("apit_drjit/triangle.py", "zero = (uu == 0) | (vv == 0) | (ww == 0)",
          "zero = uu != uu  # never")],
        ["tests/test_accel_brute.py", "-k", "fallback"],
        "test_accel_brute::test_watertight_fallback_decides_exact_float32_zeros: rays past "
        "edges whose float32 edge function cancels to exactly 0, vs the brute force"),
    Mutation(
        "occupancy build rounds the slice coordinate differently from the query",
        [("apit_drjit/occupancy.py", "b0 = _slice(slice_coordinate(wmin, tlo, thi))",
          "b0 = _slice((wmin - tlo) / dr.maximum(thi - tlo, TINY) * BINS)"),
         ("apit_drjit/occupancy.py", "b1 = _slice(slice_coordinate(wmax, tlo, thi))",
          "b1 = _slice((wmax - tlo) / dr.maximum(thi - tlo, TINY) * BINS)")],
        ["tests/test_depth_margins.py", "-k", "occupancy"],
        "test_depth_margins::test_occupancy_slices_of_touching_depth_intervals_share_a_bit "
        "(touching depth intervals vs the exact overlap, point fragments alone in a pixel near "
        "slice boundaries). This replaces 'occupancy MARGIN = 0': build and query compute the "
        "slice by the same monotone float32 function of the same (w, tlo, thi), so an overlap "
        "always shares a bit and the 1/256-slice margin could not change an answer; it was "
        "removed (issue 17, the argument in apit_drjit/occupancy.py)"),
    Mutation(
        "backend leaks every 7th shadow ray",
        [("plugin/intersection/backends.py",
          "return active & mi.Bool(accel.occluded(o, d, tmax, **self._query_kw()))",
          "return active & mi.Bool(accel.occluded(o, d, tmax, **self._query_kw()))"
          " & (dr.arange(mi.UInt32, dr.width(tmax)) % 7 != 3)")],
        ["tests/test_plugin_backends.py", "-k", "shadow"],
        "test_plugin_backends::test_shadow_rays_match_embree (the classifier must call a "
        "leaked shadow ray unexplained)"),
    Mutation(
        "direct path scans half of each fine pixel's list",
        [("apit_drjit/walk_fast.py", "s0 = ScanState(active=taken, fcur=b0, fend=b0 + cnt,",
          "s0 = ScanState(active=taken, fcur=b0, fend=b0 + cnt // 2,")],
        ["tests/test_centre_rays.py", "-k", "direct"],
        "test_centre_rays::test_direct_path_* (camera rays and rays aimed at the centre "
        "against the float64 brute force)"),
    Mutation(
        "light-centred structures cut shadow rays 10 % short",
        [("plugin/intersection/backends.py",
          "return active & mi.Bool(accel.occluded(o, d, tmax, **self._query_kw()))",
          "return active & mi.Bool(accel.occluded(o, d, tmax * (0.9 if accel is not self._accel"
          " else 1.0), **self._query_kw()))")],
        ["tests/test_centre_rays.py", "-k", "shadow"],
        "test_centre_rays::test_shadow_rays_to_each_delta_light_match_embree (spawn_ray_to "
        "rays against scene.ray_test, every difference classified)"),
    Mutation(
        "10x looser differing-pixel threshold",
        [("plugin/comparison/image_metrics.py", "TOLERANCE, RTOL = 1e-4, 1e-3",
          "TOLERANCE, RTOL = 1e-3, 1e-2")],
        ["tests/test_image_metrics.py", "-k", "threshold or perturbed"],
        "test_image_metrics::test_differing_mask_threshold_is_the_stated_one"),
    Mutation(
        "global rtol * max abs(B) in differing_mask",
        [("plugin/comparison/image_metrics.py",
          "return np.any(np.abs(a - b) > tolerance + rtol * np.abs(b), axis=-1)",
          "return np.any(np.abs(a - b) > tolerance + rtol * np.abs(b).max(), axis=-1)")],
        ["tests/test_image_metrics.py", "-k", "threshold or perturbed"],
        "test_image_metrics::test_differing_mask_threshold_is_the_stated_one (per pixel)"),
    Mutation(
        "classifier reads a miss's barycentrics",
        [("plugin/comparison/agreement.py",
          '"u": np.where(valid, np.array(pi.prim_uv.x, np.float64), np.nan),',
          '"u": np.array(pi.prim_uv.x, np.float64),'),
         ("plugin/comparison/agreement.py",
          '"v": np.where(valid, np.array(pi.prim_uv.y, np.float64), np.nan)}',
          '"v": np.array(pi.prim_uv.y, np.float64)}'),
         ("plugin/comparison/agreement.py",
          'if h["valid"][j] and _on_edge(h["u"][j], h["v"][j], edge_eps):',
          'if _on_edge(h["u"][j], h["v"][j], edge_eps):')],
        ["tests/test_agreement.py", "-k", "leaked"],
        "test_agreement::test_leaked_shadow_rays_are_unexplained_whatever_a_miss_carries"),
    Mutation(
        "_refill raises",
        [("apit_drjit/walk_fast.py", "    dr.eval(o, d, tmax)\n    rays = dr.width(o)\n",
          "    raise RuntimeError('refill broken on purpose')\n")],
        ["tests/test_refill.py"],
        "test_refill (above REFILL_MIN_RAYS, and lanes < rays)"),
    Mutation(
        "_refill drops every 7th ray's answer",
        [("apit_drjit/walk_fast.py", "wrote = done & (ray != NONE)",
          "wrote = done & (ray != NONE) & (ray % 7 != 3)")],
        ["tests/test_refill.py"],
        "test_refill against the brute force"),
    Mutation(
        "nonfinite='exclude' also drops the triangle after each excluded one",
        [("apit_drjit/accel.py", "usable = finite & ~degenerate",
          "usable = finite & ~degenerate & np.roll(finite, 1)")],
        ["tests/test_accel_inputs.py", "-k", "nonfinite"],
        "test_accel_inputs::test_nonfinite_vertices_error_or_counted_exclusion (now against "
        "the brute force it names)"),
    Mutation(
        "intersect reports the neighbouring triangle's index",
        [("apit_drjit/accel.py",
          'prim = dr.select(r["prim"] == NONE, T.Int32(-1), T.Int32(r["prim"]))',
          'prim = dr.select(r["prim"] == NONE, T.Int32(-1), T.Int32(r["prim"] ^ 1))')],
        ["tests/test_stability.py", "-k", "nonfinite"],
        "apit_ref/cases/geometry.py nonfinite_exclude (its differing prims now in passed)"),
    Mutation(
        "triangle test loses rays within 1e-5 of an edge",
        [("apit_drjit/triangle.py", "hit = active & ~(neg & pos) & (det != 0)",
          "hit = active & ~(neg & pos) & (dr.minimum(dr.minimum(dr.abs(uu), dr.abs(vv)), "
          "dr.abs(ww)) > 1e-5 * dr.abs(det)) & (det != 0)")],
        ["tests/test_accel_brute.py", "-k", "through_center and (center_on_edge or center_on_vertex) "
         "and N7 and intersect and not abuffer and not fast"],
        "test_accel_brute::test_intersect_matches_brute, touching families (their marginal "
        "allowance now bounded, no longer 1.0)"),
    Mutation(
        "packed tree node: fragment count read as its first fragment",
        [("apit_drjit/packets.py", "    return r[0], r[1]\n", "    return r[0], r[0]\n")],
        ["tests/test_accel_brute.py", "-k", "fast and N7 and intersect and soup"],
        "test_accel_brute's fast cases against the float64 brute force (the packed records, "
        "apit_drjit/packets.py, are what the fast walk reads)"),
    Mutation(
        "spatial order: a hit reports the triangle's record, not the triangle",
        [("apit_drjit/packets.py", "dr.reinterpret_array(T.UInt32, rs[0][3]))",
          "T.UInt32(tri))")],
        ["tests/test_accel_brute.py", "-k", "fast and not nopackets and N7 and intersect and soup"],
        "test_accel_brute's fast cases: the primitive of every hit against the brute force's "
        "(FastOptions.spatial_order keeps the packed triangle records in Morton order)"),
    Mutation(
        "spatial order: packed fragments name their triangle, not its record",
        [("apit_drjit/packets.py",
          "else dr.gather(T.UInt32, record_of, T.UInt32(frags.tri)))",
          "else T.UInt32(frags.tri))")],
        ["tests/test_accel_brute.py", "-k", "fast and not nopackets and N7 and intersect and soup"],
        "test_accel_brute's fast cases against the brute force (the fragments would test "
        "the triangles at the wrong records)"),
    Mutation(
        "spatial order: the near list names its triangles, not their records",
        [("apit_drjit/walk.py",
          "near_tris = data.near.tris if packets is None else packets.near",
          "near_tris = data.near.tris")],
        ["tests/test_accel_brute.py", "-k", "fast and not nopackets and (center_on or "
         "center_near_triangle) and intersect"],
        "test_accel_brute's fast cases whose centre lies on or next to a triangle (on the near "
        "list, tested by every ray) against the brute force"),
    Mutation(
        "light buffer leaves a cell's list at the first entry starting behind the ray",
        [("apit_drjit/parallel.py", "behind = has & (r[1] < lo)", "behind = has & (r[0] < lo)")],
        ["tests/test_parallel.py", "-k", "brute_force"],
        "test_parallel::test_light_buffer_answers_as_the_watertight_brute_force: the stop "
        "rule on wmin drops occluders listed after a triangle that reaches behind the ray"),
    Mutation(
        "light buffer answers a ray from its start cell alone",
        [("apit_drjit/parallel.py", "xe, ye = cell_of(end)", "xe, ye = xs, ys")],
        ["tests/test_parallel.py", "-k", "brute_force"],
        "test_parallel::test_light_buffer_answers_as_the_watertight_brute_force: rays in "
        "random directions cross cells; answered from the first cell, they miss occluders"),
    Mutation(
        "light buffer scans only the first of the segment's cells",
        [("apit_drjit/parallel.py", "move = active & ~hit & done & (k + 1 < ncell)",
          "move = active & ~hit & done & (k + 1 < 1)")],
        ["tests/test_parallel.py"],
        "test_parallel (the brute-force and the Embree tests): shadow rays whose spawn "
        "offset makes them cross a cell border lose the occluders of the second cell"),
    Mutation(
        "direct path's coverage masks without their padding",
        [("apit_drjit/cover.py", "    a0, a1 = cell(ulo - pad, u0, su, COVER_U), cell(uhi + pad, u0, su, COVER_U)\n"
          "    b0, b1 = cell(vlo - pad, v0, sv, COVER_V), cell(vhi + pad, v0, sv, COVER_V)",
          "    a0, a1 = cell(ulo, u0, su, COVER_U), cell(uhi, u0, su, COVER_U)\n"
          "    b0, b1 = cell(vlo, v0, sv, COVER_V), cell(vhi, v0, sv, COVER_V)")],
        ["tests/test_cover_masks.py", "-k", "padded"],
        "test_cover_masks::test_cover_mask_is_the_padded_box_on_the_sub_grid: the mask's "
        "contract against a float64 box; no render-level case was found where the padding "
        "decides (400,000 rays along a fan's sub-cell borders agree without it): it is kept "
        "because build (clipped polygon vertices) and query (the ray's points) project "
        "differently, so the exactness argument needs a margin"),
    Mutation(
        "ray's coverage mask from the start of its stretch only",
        [("apit_drjit/walk_fast.py", "    mask = cover_mask(dr.minimum(us, ue), dr.maximum(us, ue), dr.minimum(vs, ve),\n"
          "                      dr.maximum(vs, ve), *bounds, pl.pad_uv + err)",
          "    mask = cover_mask(us, us, vs, vs, *bounds, pl.pad_uv + err)")],
        ["tests/test_cover_masks.py"],
        "test_cover_masks: segments inside one pixel cross sub-cells (closest hits); the "
        "start's sub-cell alone misses triangles under the rest of the stretch"),
    Mutation(
        "sub-cell lists hold each fragment in its first sub-cell only",
        [("apit_drjit/node_lists.py", "nb = dr.select(r != NONE32, dr.popcnt(cov), 0)",
          "nb = dr.select(r != NONE32, 1, 0)")],
        ["tests/test_cover_masks.py", "tests/test_centre_rays.py", "-k", "segments or direct_path"],
        "test_cover_masks::test_segments_crossing_sub_cells_inside_one_pixel and the direct "
        "path's brute-force tests: rays scanning a crowded pixel's sub-cell list miss the "
        "fragments that cover it but were listed only under an earlier sub-cell"),
]


def copy_repo(dst: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.splitlines()
    for rel in files:
        if rel.startswith("reports/"):
            continue
        src = ROOT / rel
        if not src.is_file():
            continue
        out = dst / rel
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, out)
    (dst / "apit_mitsuba").symlink_to("plugin", target_is_directory=True)


def run_tests(copy: Path, tests: list, timeout: int) -> tuple[int, str, float]:
    env = dict(os.environ, PYTHONPATH=str(copy))
    # the copy's own default (../shared beside it) does not exist: the working tree's
    env.setdefault("APIT_DATA_DIR", str(ROOT.parent / "shared" / "data" / "meshes"))
    t0 = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
                            *tests], cwd=copy, env=env, capture_output=True, text=True,
                           timeout=timeout)
        rc, out = p.returncode, p.stdout + p.stderr
    except subprocess.TimeoutExpired as e:
        rc, out = -1, f"timed out after {timeout} s\n{e.stdout or ''}"
    lines = [ln for ln in out.strip().splitlines() if ln.strip()]
    return rc, (lines[-1] if lines else ""), time.perf_counter() - t0


def check_imports(copy: Path) -> None:
    """The copy's packages, not the working tree's, must be the ones imported there."""
    env = dict(os.environ, PYTHONPATH=str(copy))
    out = subprocess.run([sys.executable, "-c", "import apit_drjit, apit_ref, apit_mitsuba; "
                          "print(apit_drjit.__file__, apit_ref.__file__, apit_mitsuba.__file__)"],
                         cwd=copy, env=env, capture_output=True, text=True, check=True).stdout
    paths = out.split()
    if not paths or not all(p.startswith(str(copy)) for p in paths):
        raise RuntimeError(f"the copy does not import its own packages: {out}")


def apply(copy: Path, m: Mutation) -> bool:
    """Apply ``m``'s edits (all or none); False when a snippet is not found exactly once."""
    texts = {}
    for rel, old, new in m.edits:
        s = texts.get(rel) or (copy / rel).read_text()
        if s.count(old) != 1:
            return False
        texts[rel] = s.replace(old, new)
    for rel, s in texts.items():
        (copy / rel).write_text(s)
    return True


def restore(copy: Path, m: Mutation) -> None:
    for rel, _, _ in m.edits:
        shutil.copy2(ROOT / rel, copy / rel)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="+", help="names (substrings) of the mutations to run")
    ap.add_argument("--list", action="store_true", help="list the mutations and stop")
    ap.add_argument("--no-baseline", action="store_true",
                    help="skip the unmutated run of each test selection")
    ap.add_argument("--timeout", type=int, default=900, help="seconds per test run")
    ap.add_argument("--out", help="write the Markdown report there")
    args = ap.parse_args(argv)
    todo = [m for m in MUTATIONS if not args.only or any(o in m.name for o in args.only)]
    if args.list:
        for m in todo:
            print(f"{m.name}: {' '.join(m.tests)}  [{m.guards}]")
        return 0
    with tempfile.TemporaryDirectory(prefix="apit-mutation-") as tmp:
        copy = Path(tmp) / "repo"
        copy_repo(copy)
        check_imports(copy)
        if not args.no_baseline:
            seen = set()
            for m in todo:
                key = tuple(m.tests)
                if key in seen:
                    continue
                seen.add(key)
                rc, last, secs = run_tests(copy, m.tests, args.timeout)
                print(f"baseline {' '.join(m.tests)}: rc {rc} ({last}, {secs:.0f} s)", flush=True)
                if rc == 5:
                    print("  (no test selected: every mutation on it survives)", flush=True)
                elif rc != 0:
                    print("  the selection fails without any mutation: fix that first",
                          flush=True)
                    return 2
        for m in todo:
            if not apply(copy, m):
                m.result = {"state": "not applied", "tests": " ".join(m.tests), "last": "",
                            "secs": 0.0}
            else:
                rc, last, secs = run_tests(copy, m.tests, args.timeout)
                restore(copy, m)
                state = ("caught" if rc not in (0, 5) else
                         "SURVIVED" if rc == 0 else "SURVIVED (no test selected)")
                m.result = {"state": state,
                            "tests": " ".join(m.tests), "last": last, "secs": secs, "rc": rc}
            print(f"{m.name}: {m.result['state']} ({m.result['last']}, "
                  f"{m.result['secs']:.0f} s)", flush=True)
    table = ["| mutation | tests run | caught | pytest's last line | s |",
             "|---|---|---|---|---:|"]
    for m in todo:
        r = m.result
        table.append(f"| {m.name} | `{r['tests']}` | {r['state']} | {r['last']} | "
                     f"{r['secs']:.0f} |")
    print("\n".join(table))
    if args.out:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                                capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=ROOT, capture_output=True, text=True).stdout.strip()
        cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo")
                    if ln.startswith("model name")), platform.processor())
        head = [
            "# Mutation check", "",
            f"Run {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} on {cpu}, "
            f"{os.cpu_count()} threads, {platform.system()} {platform.release()}, Python "
            f"{platform.python_version()}; commit `{commit}`{' (with local changes)' if dirty else ''}. "
            "`scripts/mutation_check.py` (its docstring says how and why): each named defect "
            "applied alone to a copy of the repository and the tests meant to catch it run "
            "there; *caught* = that selection failed, *SURVIVED* = it passed, *not applied* = "
            "the snippet is no longer in the file. Every selection passed without mutation "
            "first.", "",
            "What each mutation's tests guard:", ""]
        head += [f"- **{m.name}**: {m.guards}" for m in todo]
        Path(args.out).write_text("\n".join(head + [""] + table) + "\n")
        print(f"wrote {args.out}")
    return 0 if all(m.result.get("state") == "caught" for m in todo) else 1


if __name__ == "__main__":
    sys.exit(main())
