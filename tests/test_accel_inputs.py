"""Bad input and resource limits of ``apit_drjit.build``, and the libLLVM choice.

Each case names the input and the limit in its error; nothing is silently dropped."""
import os
import subprocess
import sys

import numpy as np
import pytest

import apit_drjit
from apit_drjit import llvm_select
from apit_ref import brute, hit_compare, meshes


def test_budget_refusal_names_figure_and_limit():
    """A resolution whose candidate estimate exceeds max_bytes is refused before the big stage."""
    v, f = meshes.box_walls((-1, -1, -1), (1, 1, 1))
    with pytest.raises(apit_drjit.BudgetError) as e:
        apit_drjit.build(v, f, (0.1, 0.2, 0.3), resolution=1024, max_bytes=64 << 20)
    msg = str(e.value)
    assert "resolution=1024" in msg and "max_bytes=0.06 GiB" in msg and "GiB" in msg


def test_budget_refusal_of_pixel_arrays():
    """The per-pixel arrays alone (6 N^2) are checked before anything is uploaded."""
    v, f = meshes.single_triangle()
    with pytest.raises(apit_drjit.BudgetError, match="per-pixel arrays"):
        apit_drjit.build(v, f, (0.2, 0.2, 1.0), resolution=16384, max_bytes=1 << 30)


@pytest.mark.parametrize("method", ["pit", "fast"])
def test_nonfinite_error_names_the_callers_first_bad_face(method):
    """The error names the first bad row of the caller's ``faces`` and its vertex indices
    (``fast`` keeps its triangle records in Morton order: the message must not name a
    record)."""
    v, f = meshes.icosphere(2)
    v = np.concatenate([v, [[np.nan, 0, 0], [0, np.inf, 0]]]).astype(np.float32)
    n = len(v)
    bad = [[n - 2, 0, 1], [2, n - 1, 3]]
    f2 = np.concatenate([f[:7], [bad[1]], f[7:40], [bad[0]], f[40:]])
    with pytest.raises(ValueError, match=rf"2 triangle\(s\) .* \(first: face 7 = \[2, {n - 1}, 3\]\)"):
        apit_drjit.build(v, f2, (0.1, 0.05, 0.0), resolution=7, method=method)


def test_nonfinite_vertices_error_or_counted_exclusion():
    """NaN/inf vertices: an error naming the face by default; 'exclude' counts them and the
    other triangles still match the brute force."""
    v, f = meshes.icosphere(1)
    v = v.copy()
    v = np.concatenate([v, [[np.nan, 0, 0], [0, np.inf, 0], [1, 1, 1]]]).astype(np.float32)
    n = len(v)
    f2 = np.concatenate([f, [[n - 3, n - 2, n - 1]]])
    with pytest.raises(ValueError, match=f"face {len(f)}"):
        apit_drjit.build(v, f2, (0.1, 0.05, 0.0), resolution=7)
    acc = apit_drjit.build(v, f2, (0.1, 0.05, 0.0), resolution=7, nonfinite="exclude")
    assert acc.stats["nonfinite_triangles"] == 1
    rng = np.random.default_rng(3)
    o = np.tile(np.float32([0.1, 0.05, 0.0]), (500, 1))
    d = rng.normal(size=(500, 3)).astype(np.float32)
    h = hit_compare.as_hits(acc.intersect(o, d))
    assert np.isfinite(h.t).all(), "every ray from inside the closed sphere hits"
    assert (h.prim < len(f)).all()
    # The other triangles as the float64 brute force sees them on the mesh without the bad one.
    ref = brute.intersect(v[:n - 3], f, o, d)
    scene = (v[:n - 3], f, meshes.open_scene_info(v[:n - 3], f, (0.1, 0.05, 0.0)))
    c = hit_compare.compare_hits(scene, o, d, h, ref)
    assert not c.failures(fraction=0.0, marginal_fraction=0.0), c.report()


@pytest.mark.parametrize("kwargs, match", [
    (dict(resolution=0), "resolution=0"),
    (dict(resolution=7, method="bvh"), "method='bvh'"),
], ids=["resolution0", "unknown-method"])
def test_bad_arguments(kwargs, match):
    v, f = meshes.single_triangle()
    with pytest.raises(ValueError, match=match):
        apit_drjit.build(v, f, (0.2, 0.2, 1.0), **kwargs)


def test_face_index_out_of_range():
    v, f = meshes.single_triangle()
    with pytest.raises(ValueError, match=r"row 0 .* outside \[0, 3\)"):
        apit_drjit.build(v, np.array([[0, 1, 3]]), (0.2, 0.2, 1.0), resolution=7)


def test_llvm_version_parsing():
    """Library names of the layouts the project searches."""
    assert llvm_select.llvm_major("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1") == 15
    assert llvm_select.llvm_major("/venv/lib/libLLVM.so.23.1") == 23
    assert llvm_select.llvm_major("/usr/lib/llvm-19/lib/libLLVM.so.1") == 19
    assert all((llvm_select.llvm_major(p) or 0) >= llvm_select.MIN_GOOD_MAJOR
               for p in llvm_select.candidates())


def test_known_bad_llvm_is_refused_before_drjit_loads():
    """DRJIT_LIBLLVM_PATH pointing at LLVM 14/15 gives a clear error, never the abort."""
    bad = "/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1"
    if not os.path.exists(bad):
        bad = "/usr/lib/x86_64-linux-gnu/libLLVM-14.so.1"
    if not os.path.exists(bad):
        pytest.skip("no LLVM 14/15 on this machine to refuse")
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=bad)
    r = subprocess.run([sys.executable, "-c", "import apit_drjit"], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert "Cannot select" in r.stderr and "karellen-llvm-core" in r.stderr
    assert "LLVM ERROR" not in r.stderr


def test_fast_options_are_checked():
    """FastOptions belong to method 'fast' only, and 'fast' records which ideas were on."""
    from apit_drjit.accel import FastOptions
    v, f = meshes.single_triangle()
    with pytest.raises(ValueError, match="applies to method 'fast' only"):
        apit_drjit.build(v, f, (0.1, 0.0, 0.0), 8, "pit", fast=FastOptions())
    acc = apit_drjit.build(v, f, (0.1, 0.0, 0.0), 8, "fast", fast=FastOptions(skip=False))
    assert acc.stats["fast"]["skip"] is False and acc.stats["fast"]["sorted_lists"] is True


def test_refill_belongs_to_fast():
    """Lane refill is the fast walk's; asked of another method it is an error naming both."""
    v, f = meshes.single_triangle()
    acc = apit_drjit.build(v, f, (0.1, 0.0, 0.0), 8, "pit")
    o = np.array([[0.25, 0.25, 1.0]], np.float32)
    d = np.array([[0.0, 0.0, -1.0]], np.float32)
    with pytest.raises(ValueError, match="only method 'fast' refills.*'pit'"):
        acc.intersect(o, d, refill=True)


def test_spatial_order_is_a_local_permutation():
    """``fast``'s record order (``accel.spatial_order``): a permutation of the faces, the
    non-finite ones last, and local: consecutive records' centroids lie far closer than in
    the input's (shuffled) order."""
    from apit_drjit.accel import spatial_order

    v, f = meshes.icosphere(4)
    f = f[np.random.default_rng(5).permutation(len(f))]
    v = np.concatenate([v, [[np.nan, 0, 0]]]).astype(np.float32)
    f = np.concatenate([f[:100], [[len(v) - 1, 0, 1]], f[100:]])
    order = spatial_order(v, f)
    assert sorted(order.tolist()) == list(range(len(f)))
    assert order[-1] == 100, "the non-finite triangle goes last"
    cen = v[f[order[:-1]]].mean(axis=1)
    step = np.linalg.norm(np.diff(cen, axis=0), axis=1).mean()
    before = np.linalg.norm(np.diff(v[f[:-1]].mean(axis=1), axis=0), axis=1)
    before = before[np.isfinite(before)].mean()
    assert step < 0.2 * before, (step, before)
