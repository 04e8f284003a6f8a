"""Differing pixels explained by their rays (``agreement.explain_differing_pixels``) and the
main job's report built from that explanation (issue 12, item 1).

The references are independent of the code under test: which pixels a deliberately broken
backend must change is known from how it was broken (it loses the hits of chosen wavefront
lanes, or of chosen triangles), and a loss of a hit away from any edge is never a tie.
"""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import json

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from apit_mitsuba.comparison import agreement, image_metrics, main_job
from apit_mitsuba.intersection import backends
from apit_mitsuba import scenes
from apit_mitsuba.integrator.render import render_progressive


class LosesLanes(backends.MitsubaBackend):
    """Embree, but closest-hit queries of the wavefront lanes in ``lanes`` miss (evaluated
    loops only: the lane is the position in the batch)."""
    name = "loses_lanes"
    lanes = ()

    def intersect(self, scene, ray, active, coherent=False):
        pi = super().intersect(scene, ray, active, coherent)
        lane = np.arange(dr.width(pi.t))
        drop = mi.Bool(np.isin(lane, self.lanes))
        pi.valid &= ~drop
        pi.t = dr.select(drop, dr.inf, pi.t)
        return pi


class LosesTriangles(backends.MitsubaBackend):
    """Embree, but every closest hit on a triangle whose index is 3 mod 7 is lost: a leak
    through the middle of those triangles (works in symbolic loops too)."""
    name = "loses_triangles"

    def intersect(self, scene, ray, active, coherent=False):
        pi = super().intersect(scene, ray, active, coherent)
        drop = (pi.prim_index % 7) == 3
        pi.valid &= ~drop
        pi.t = dr.select(drop, dr.inf, pi.t)
        return pi


@pytest.fixture
def broken_backends(monkeypatch):
    monkeypatch.setitem(backends.BACKENDS, "loses_lanes",
                        lambda resolution=128, center=None: LosesLanes())
    monkeypatch.setitem(backends.BACKENDS, "loses_triangles",
                        lambda resolution=128, center=None: LosesTriangles())


def _integrator(backend, **kw):
    return mi.load_dict({"type": "apit_whitted", "backend": backend, "max_depth": 2, **kw})


def test_lanes_are_pixels_in_row_order_and_lost_hits_are_unexplained(broken_backends):
    """A backend that loses the camera and shadow hits of lanes {5, 17, 40, 41, 99} changes
    exactly the pixels (x, y) = (lane % W, lane // W) (diffuse closed box, every camera ray
    hits, box filter); the explainer finds each of them and leaves them unexplained (their
    paths part where no tie explains it), and finds nothing to explain where the images
    agree."""
    w, h = 16, 8
    scene = scenes.load_scene("diffuse", w, h)
    LosesLanes.lanes = (5, 17, 40, 41, 99)
    ref = render_progressive(scene, _integrator("mitsuba", loop="evaluated"), 1, seed=3)
    got = render_progressive(scene, _integrator("loses_lanes", loop="evaluated"), 1, seed=3)
    mask = image_metrics.differing_mask(got.image, ref.image)
    expected = np.zeros((h, w), bool)
    for lane in LosesLanes.lanes:
        expected[lane // w, lane % w] = True
    np.testing.assert_array_equal(mask, expected)
    r = agreement.explain_differing_pixels(scene, mask, "loses_lanes", frames=1, seed=3,
                                           max_depth=2)
    assert r["pixels"] == 5 and r["unexplained_pixels"] == 5 and r["explained_pixels"] == 0
    # Replayed alone, a lost lane's rays sit elsewhere in the batch and are answered right:
    # no ray differs, but the backend's own path has no shadow ray where Embree's has one.
    assert r["pixel_classes"]["path_diverges"] == 5
    seen = {tuple(e["pixel"]) for e in r["examples"]}
    assert seen == {(lane % w, lane // w) for lane in LosesLanes.lanes}
    none = agreement.explain_differing_pixels(scene, np.zeros((h, w), bool), "mitsuba")
    assert none["pixels"] == 0 and none["unexplained_pixels"] == 0


def test_a_wider_filter_is_refused():
    """A Gaussian filter spreads a sample over neighbours: the lane -> pixel map is not one
    pixel, so the explainer refuses instead of guessing."""
    d = scenes.scene_dict("diffuse", 8, 8)
    d["sensor"]["film"]["rfilter"] = {"type": "gaussian"}
    scene = mi.load_dict(d)
    with pytest.raises(ValueError, match="box filter"):
        agreement.explain_differing_pixels(scene, np.ones((8, 8), bool), "mitsuba")


def test_path_divergence_recognises_reflection_against_refraction():
    """Two recordings of one lane that agree up to a vertex, then one path reflects and the
    other refracts there (directions built by hand: normal +z, eta 1.5): ``branch_choice``;
    parting directions that are not such a pair: ``path_diverges``; the same rays:
    ``same_path``."""
    d_in = np.array([0.6, 0.0, -0.8])
    d_r = np.array([0.6, 0.0, 0.8])
    sin_t = 0.6 / 1.5
    d_t = np.array([sin_t, 0.0, -np.sqrt(1 - sin_t ** 2)])
    o0, o1 = np.zeros(3), np.array([0.6, 0.0, -0.8])

    def rec(*rays):
        return [agreement.RayBatch("closest", np.float32([o]), np.float32([d]),
                                   np.float32([1e30]), np.array([7])) for o, d in rays]

    a = rec((o0, d_in), (o1, d_r))
    assert agreement._path_divergence(a, rec((o0, d_in), (o1, d_t)), 7, 1e-4)["class"] == \
        "branch_choice"
    other = np.array([0.0, 0.6, 0.8])
    assert agreement._path_divergence(a, rec((o0, d_in), (o1, other)), 7, 1e-4)["class"] == \
        "path_diverges"
    assert agreement._path_divergence(a, rec((o0, d_in), (o1, d_r)), 7, 1e-4)["class"] == \
        "same_path"


def test_path_divergence_tells_a_rounding_drift_from_a_jump():
    """Directions that first differ by 2e-5 rad and then by 1e-3 (rounding that grows along
    a glass path): ``rounding_drift``; the same parting without the small first step (a jump
    straight to 1e-3 rad): ``path_diverges``."""
    def rot(d, a):
        c, s_ = np.cos(a), np.sin(a)
        return np.array([c * d[0] - s_ * d[1], s_ * d[0] + c * d[1], d[2]])

    d0 = np.array([0.0, 0.6, -0.8])
    o = [np.zeros(3), np.array([0.0, 0.6, -0.8]), np.array([0.0, 1.2, -1.6])]

    def rec(*dirs):
        return [agreement.RayBatch("closest", np.float32([oo]), np.float32([d]),
                                   np.float32([1e30]), np.array([3])) for oo, d in zip(o, dirs)]

    ref = rec(d0, d0, d0)
    drift = agreement._path_divergence(ref, rec(d0, rot(d0, 2e-5), rot(d0, 1e-3)), 3, 1e-4)
    assert drift["class"] == "rounding_drift", drift
    jump = agreement._path_divergence(ref, rec(d0, d0, rot(d0, 1e-3)), 3, 1e-4)
    assert jump["class"] == "path_diverges", jump


def test_main_job_reports_the_classes_its_run_found(broken_backends, tmp_path):
    """The main job on a small film with the reference, ``apit`` and a backend that leaks
    through every 7th triangle: the leaking backend is listed as broken (``apit main`` exits
    1), the report's table holds exactly the counts of the run's JSON, and no explanation
    is written that the run did not find."""
    r = main_job.run(out_dir=tmp_path, spp=2, resolution=16, film=(24, 24), split_depth=0,
                     max_depth=4, progress=False,
                     backends=("mitsuba", "apit", "loses_triangles"))
    assert r["broken"] == ["loses_triangles"]
    e = r["runs"]["loses_triangles"]["explanation"]
    assert e["pixels"] == r["runs"]["loses_triangles"]["vs_mitsuba"]["differing_pixels"] > 0
    assert e["unexplained_pixels"] > 0
    ok = r["runs"]["apit"]["explanation"]
    assert ok["unexplained_pixels"] == 0
    md = (tmp_path / "main_job.md").read_text()
    saved = json.loads((tmp_path / "main_job.json").read_text())
    for b in ("apit", "loses_triangles"):
        x = saved["runs"][b]["explanation"]
        row = next(line for line in md.splitlines() if line.startswith(f"| `{b}` | {x['pixels']} |"))
        assert f"| {x['explained_pixels']} | {x['unexplained_pixels']} |" in row
    assert "Unexplained differences** for `loses_triangles`" in md
    assert "rays through an edge shared by two walls" not in md   # the old fixed sentence
    # Every class named in the report is one the run counted.
    counted = {c for b in ("apit", "loses_triangles")
               for c, n in {**saved["runs"][b]["explanation"]["pixel_classes"],
                            **saved["runs"][b]["explanation"]["ray_classes"]}.items() if n}
    named = {c for c in agreement.PIXEL_CLASSES if f"- `{c}`:" in md}
    assert named == counted


class LeaksShadowRays(backends.MitsubaBackend):
    """Embree, but every shadow ray through a triangle of even index is let through,
    and the closest hit there is a miss with barycentrics (0, 0), as the project's backends
    write for a miss (a classifier that read them would see a hit on a vertex): a leak away
    from any edge."""
    name = "leaks_shadow_rays"

    def intersect(self, scene, ray, active, coherent=False):
        pi = super().intersect(scene, ray, active, coherent)
        drop = (pi.prim_index % 2) == 0
        pi.valid &= ~drop
        pi.t = dr.select(drop, dr.inf, pi.t)
        pi.prim_uv = dr.select(drop, mi.Point2f(0.0, 0.0), pi.prim_uv)
        return pi

    def occluded(self, scene, ray, active, light=None):
        pi = super().intersect(scene, ray, active)
        return scene.ray_test(ray, active) & ~(pi.is_valid() & ((pi.prim_index % 2) == 0))


def test_leaked_shadow_rays_are_unexplained_whatever_a_miss_carries():
    """Shadow rays replayed through a backend that leaks them, its misses carrying u = v = 0
    as real misses do: every difference is ``unexplained``, none an edge graze. Guards the
    classifier against reading a miss's barycentrics (a synthetic miss with u = v = 0.3, as
    an earlier check used, hid that a real one would read as a graze on a vertex)."""
    scene = scenes.load_scene("cornell", 32)
    rays = [b for b in agreement.record_rays(scene, "mitsuba", max_depth=3, seed=0)
            if b.kind == "shadow"]
    r = agreement.hit_agreement(scene, rays, LeaksShadowRays(), backends.MitsubaBackend())
    assert r["differ_shadow"] > 10, r["classes"]
    assert r["classes"]["unexplained"] == r["differ"], r["classes"]
