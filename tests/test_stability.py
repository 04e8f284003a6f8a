"""The stability cases of issue 6 at reduced sizes, on both build methods.

Each test runs one case of :mod:`apit_ref.cases` / :mod:`apit_ref.cases.shading`
(``fast=True``) and asserts every criterion it states against its independent reference
(Embree, the float64 brute force, or an analytic value); the full sizes run in
``experiments/stability.py`` and end in ``reports/stability.md``. Rows that the cases mark as
a LIMIT (float32 cannot hold the answer; Schlick's approximation at index 1) are asserted to
fail where predicted, so a change that moves the limit shows up here too.
"""
import apit_drjit  # noqa: F401  (first: libLLVM)

import re

import pytest

from apit_ref import meshes
from apit_ref import cases as sc
from apit_ref.cases import geometry as geometry_cases

METHODS = sc.METHODS

#: Rows expected to fail, with the limit they reveal (see the case's note).
EXPECTED_LIMITS = {
    "scale_offset/offset 1e5/vs_exact": "float32 spacing 7.8e-3 at 1e5 is 2e-3 of the extent",
    "scale_offset/offset 1e7/vs_exact": "float32 spacing 1 at 1e7 is 0.3 of the extent",
    "shading/ior1_invisible/schlick": "Schlick gives (1 - cos)^5 at R0 = 0",
}


def run(case, method):
    try:
        rows = case(method, True)
    except meshes.MeshNotFoundError as e:
        pytest.skip(f"mesh missing: {e}")
    problems = []
    for r in rows:
        if r["case"] in EXPECTED_LIMITS:
            if r["passed"] or not r["note"].startswith("LIMIT"):
                problems.append(f"{r['case']}: expected the limit "
                                f"({EXPECTED_LIMITS[r['case']]}), got passed={r['passed']}: "
                                f"{r['measured']}")
        elif not r["passed"]:
            problems.append(f"{r['case']} [{method}]: {r['criterion']}\n  measured: "
                            f"{r['measured']}\n  {r['note']}")
    assert not problems, "\n".join(problems)
    return rows


# --- the core -------------------------------------------------------------------------

@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("mesh", ["armadillo", "fine_sphere", "sliver_sphere"])
def test_watertight_rays_aimed_at_vertices_and_edges(mesh, method):
    """Rays from strictly inside a closed mesh, aimed exactly at vertices, at points of
    shared edges, and at random: zero leaks."""
    run(sc.watertight(mesh), method)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("label, scale, offset", sc.SCALES, ids=[s[0] for s in sc.SCALES])
def test_scale_and_offset(label, scale, offset, method):
    """Scaled by 1e-4 / 1e4, translated by 1e3 / 1e5 / 1e7: agrees with Embree on the same
    float32 input within 1e-4 of the extent; against the exact answer it breaks where
    float32's spacing exceeds the tolerance (1e5 and beyond)."""
    run(sc.scale_offset(label, scale, offset), method)


@pytest.mark.parametrize("method", METHODS)
def test_cube_centre_seams_pixel_boundaries_and_special_triangles(method):
    """Origins at / within 1e-7 of the centre / on its axes; seam, pixel-boundary, pixel
    corner, edge and corner directions; rays parallel to a frustum plane; triangles on a
    pixel plane, on a seam, spanning three faces and through the centre (vs float64)."""
    run(sc.cube, method)


@pytest.mark.parametrize("method", METHODS)
def test_no_leak_through_edges_on_pixel_boundaries(method):
    """A watertight plate whose edges lie on pixel-boundary planes, rays aimed at its edges
    and vertices (pixel corners): no leak (fails with pad_uv=0: 50 / 11 leaks)."""
    run(sc.pixel_boundary_plate, method)


@pytest.mark.parametrize("method", METHODS)
def test_depth_filter_keeps_fragments_that_meet_the_ray_in_one_value(method):
    """Rays at constant face depth hit a tilted plate exactly at pixel boundaries: no leak."""
    run(sc.depth_boundary_plate, method)


def test_depth_boundary_plate_detects_a_depth_filter_one_ulp_too_tight():
    """The case above can fail (pit; the A-Buffer has no depth filter): with the depth
    intervals shrunk by one float32 ulp
    (pad_w_rel = -1.2e-7, pad_w_abs_rel = 0) the tree's depth filter drops the hits. (Zero
    padding still passes here: these rays cross pixel boundaries, and the neighbouring
    pixel's fragment holds the hit. ``tests/test_depth_margins.py`` has the rays that no
    neighbour rescues, where zero padding fails.)"""
    rows = sc.depth_boundary_plate("pit", True, pad_w_rel=-1.2e-7, pad_w_abs_rel=0.0)
    leaks = int(re.search(r": (\d+) leaks", rows[0]["measured"]).group(1))
    assert not rows[0]["passed"] and leaks > 100, rows[0]["measured"]


@pytest.mark.parametrize("method", METHODS)
def test_small_sphere_around_the_centre(method):
    """Spheres of radius 1e-2, 1e-4 and 1e-6 of the scene around the centre: every ray from
    the centre hits at the analytic distance (the near list at work)."""
    run(sc.small_sphere_around_center, method)


@pytest.mark.parametrize("method", METHODS)
def test_degenerate_needles_duplicates_coplanar(method):
    """Zero-area, collinear and needle triangles, exact duplicates (lower index wins,
    independent of batch order), coplanar overlaps (ties) against the float64 brute force."""
    run(sc.degenerate, method)


@pytest.mark.parametrize("method", METHODS)
def test_nonfinite_vertices(method):
    """NaN / inf vertices: a clear error naming the face, or a counted exclusion."""
    run(sc.nonfinite, method)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("kind", ["edge_on_stack", "shells_sorted", "shells_shuffled"])
def test_deep_pixels(kind, method):
    """Thousands of fragments in one pixel (planes edge-on, concentric shells in sorted and
    shuffled insertion order): hits agree with Embree; the tree's height is recorded."""
    rows = run(sc.deep_pixels(kind), method)
    if method == "pit" and kind.startswith("shells"):
        # 500 shells: sorted insertion degenerates the online tree into a chain, shuffled
        # insertion keeps it shallow
        height = int(re.search(r"tree height max (\d+)", rows[0]["measured"]).group(1))
        assert (height >= 500) if kind == "shells_sorted" else (height <= 100), rows[0]["measured"]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("size", list(sc.SELF_CASES))
def test_spawned_rays_do_not_self_intersect(size, method):
    """Secondary and shadow rays from hit points on large, small and far triangles: no
    self-hits, no false occlusion, the neighbour 4 spawn offsets below is found."""
    run(sc.self_intersection(size), method)


@pytest.mark.parametrize("method", METHODS)
def test_resolution_1_and_high(method):
    """A-Buffer resolution 1 and 512 (the sweep runs 2048) against Embree."""
    run(sc.resolution_extremes, method)


@pytest.mark.parametrize("method", METHODS)
def test_empty_one_triangle_camera_inside(method):
    """An empty scene, a single triangle, a centre inside a closed mesh."""
    run(sc.tiny_scenes, method)


@pytest.mark.parametrize("method", METHODS)
def test_budget_refusals(method):
    """Estimates over max_bytes are refused with both figures before the stage allocates."""
    run(sc.budget_refusal, method)


# --- the Mitsuba side -----------------------------------------------------------------

def _shading():
    from apit_ref.cases import shading as shading_cases
    return shading_cases


@pytest.mark.parametrize("method", METHODS)
def test_fresnel_at_normal_and_worst_grazing_incidence(method):
    """R from (glass / mirror) images equals R0 at normal incidence and the exact Fresnel
    where Schlick differs most from it, for eta 1.5 and 4 (both backends vs mitsuba)."""
    run(_shading().fresnel, method)


@pytest.mark.parametrize("method", METHODS)
def test_total_internal_reflection(method):
    """From inside the dielectric beyond the critical angle: R = 1."""
    run(_shading().total_internal_reflection, method)


@pytest.mark.parametrize("method", METHODS)
def test_index_one_interface_is_invisible_with_exact_fresnel(method):
    """eta = 1: nothing visible with exact Fresnel; Schlick's limit shows at grazing."""
    run(_shading().invisible_interface, method)


@pytest.mark.parametrize("method", METHODS)
def test_depth_0_1_64_and_closed_mirror_box(method):
    """max_depth 0 refused, 1 black, 64 in a closed mirror box finite and bounded."""
    run(_shading().depth_extremes, method)


def test_scene_file_errors_name_file_and_element():
    """Missing mesh, unsupported BSDF, malformed value: errors naming file and element."""
    run(_shading().scene_files, "pit")


def test_self_intersection_case_detects_a_missing_spawn_offset(monkeypatch):
    """The self-intersection case can fail: spawning without Mitsuba's offset (eps = 0)
    gives hundreds of self-hits and false occlusions on the small triangle."""
    spawn = geometry_cases.spawn_origin
    monkeypatch.setattr(geometry_cases, "spawn_origin",
                        lambda p, n, d, eps=None: spawn(p, n, d, 0.0))
    row = sc.self_intersection("small")("pit", True)[0]
    hits = [int(x) for x in re.findall(r"(\d+) self-hits", row["measured"])]
    assert not row["passed"] and sum(hits) > 100, row["measured"]


@pytest.mark.parametrize("method", METHODS)
def test_pixel_boundary_plate_detects_a_missing_pixel_padding(monkeypatch, method):
    """The plate case can fail: built with pad_uv = 0, rays leak through edges that lie on
    pixel boundaries (a triangle rounded to the wrong side loses its fragment there)."""
    build = apit_drjit.build
    monkeypatch.setattr(apit_drjit, "build", lambda *a, **k: build(*a, **{**k, "pad_uv": 0.0}))
    row = sc.pixel_boundary_plate(method, True)[0]
    leaks = int(re.search(r"(\d+) leaks", row["measured"]).group(1))
    assert not row["passed"] and leaks > 0, row["measured"]
