"""Pieces of the accuracy study (experiments/accuracy.py): ray-by-ray hit agreement with its
classification of every difference, and the paper's cut-off distance.

Measured when written (2 cores, llvm_ad_rgb): replaying every ray of a 64 x 64 frame of the
paper's bunny (about 11,000 rays) through apit gives 0 differences from Embree.
"""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from apit_mitsuba.comparison import agreement, image_metrics, images
from apit_mitsuba.intersection import backends
from apit_mitsuba import scenes
from apit_mitsuba.integrator.render import make_integrator
from apit_mitsuba.integrator.render import render_progressive


def _hits(valid, t, shape, prim, u=0.3, v=0.3):
    """One ray's answer as ``agreement._closest`` returns it. A miss carries what a real
    miss carries: NaN barycentrics (``_closest`` writes them whatever the backend left; our
    backends leave 0, which a classifier reading them would take for a vertex hit)."""
    if not valid:
        u = v = np.nan
    return {"valid": np.array([valid]), "t": np.array([t]), "shape": np.array([shape]),
            "prim": np.array([prim]), "u": np.array([u]), "v": np.array([v])}


def test_classes_of_closest_hit_differences():
    """Synthetic pairs of answers, one per class, against two triangles that share an edge
    (0-1-2 and 1-3-2) and one apart (4-5-6)."""
    faces = [np.array([[0, 1, 2], [1, 3, 2], [4, 5, 6]])]
    tol, eps = 1e-4, 1e-4
    c = agreement._classify_closest
    assert c(_hits(True, 1.0, 0, 0), _hits(True, 1.0 + 1e-5, 0, 1), 0, tol, faces, eps) \
        == "tie_shared_edge"
    assert c(_hits(True, 1.0, 0, 0), _hits(True, 1.0, 0, 2), 0, tol, faces, eps) \
        == "tie_same_distance"
    # One hits on an edge (u = 0), the other misses: a graze.
    assert c(_hits(True, 1.0, 0, 0, u=0.0), _hits(False, np.inf, -1, -1), 0, tol, faces, eps) \
        == "edge_graze"
    # One hits in the middle of a triangle and the other misses: a bug.
    assert c(_hits(True, 1.0, 0, 0), _hits(False, np.inf, -1, -1), 0, tol, faces, eps) \
        == "unexplained"
    assert c(_hits(True, 1.0, 0, 0), _hits(True, 1.5, 0, 0), 0, tol, faces, eps) == "t_only"
    s = agreement._classify_shadow
    assert s(_hits(True, 5e-5, 0, 0), _hits(False, np.inf, -1, -1), 0, 2.0, tol, eps) \
        == "endpoint_tie"
    assert s(_hits(True, 1.0, 0, 0), _hits(False, np.inf, -1, -1), 0, 2.0, tol, eps) \
        == "unexplained"


class DropEvery(backends.IntersectionBackend):
    """A deliberately broken backend: forgets the hit of every 37th closest-hit ray."""

    name = "broken"

    def __init__(self, inner):
        self.inner = inner

    def prepare(self, scene):
        self.inner.prepare(scene)

    def intersect(self, scene, ray, active, coherent=False):
        pi = self.inner.intersect(scene, ray, active, coherent)
        drop = (dr.arange(mi.UInt32, dr.width(pi.t)) % 37) == 0
        pi.valid &= ~drop
        pi.t = dr.select(drop, dr.inf, pi.t)
        return pi

    def occluded(self, scene, ray, active, light=None):
        return self.inner.occluded(scene, ray, active, light)


@pytest.mark.skipif(not (scenes.data_dir() / "bunny.ply").is_file(), reason="bunny.ply missing")
def test_hit_agreement_on_the_paper_bunny_and_a_broken_backend():
    scene = scenes.load_scene("paper_bunny", 64, 64)
    rays = agreement.record_rays(scene, "mitsuba", max_depth=8, seed=4)
    kinds = {k for k, *_ in rays}
    assert kinds == {"closest", "shadow"}
    r = agreement.hit_agreement(scene, rays, backends.make_backend("mitsuba"),
                                backends.make_backend("apit", resolution=64))
    print(f"{r['differ']} of {r['rays']} rays differ: {r['classes']}")
    assert r["rays"] > 8000 and r["shadow"] > 1000
    assert r["agreement"] >= 0.9999
    assert r["classes"]["unexplained"] == 0
    # The same comparison catches a backend that loses hits, and calls them bugs.
    bad = agreement.hit_agreement(scene, rays, backends.make_backend("mitsuba"),
                                  DropEvery(backends.make_backend("mitsuba")))
    assert bad["classes"]["unexplained"] >= 0.02 * bad["closest"]


def test_cutoff_turns_far_hits_into_misses_on_every_backend():
    """Diffuse box seen from z = 0.9 towards -z: the back wall is 1.9 away. A cut-off of 0.5
    leaves only what is nearer (nothing but the floor right under the camera), the same
    for apit as for Embree; a cut-off beyond the box changes nothing."""
    scene = scenes.load_scene("diffuse", 32)
    img = {}
    for b in ("mitsuba", "apit"):
        for cut in (0.0, 0.5, 100.0):
            integ = make_integrator(b, resolution=32, max_depth=2, cutoff=cut)
            img[b, cut] = render_progressive(scene, integ, 1, 1, seed=3).image
    full, cut = img["mitsuba", 0.0], img["mitsuba", 0.5]
    assert full.mean() > 0.02
    lit_full, lit_cut = (full.max(-1) > 0).mean(), (cut.max(-1) > 0).mean()
    assert lit_cut < 0.5 * lit_full
    np.testing.assert_array_equal(img["mitsuba", 100.0], full)
    assert image_metrics.compare_images(img["apit", 0.5], cut,
                                        perceptual=False)["differing_fraction"] <= 1 / 1024
    assert image_metrics.compare_images(img["apit", 100.0], img["apit", 0.0],
                                        perceptual=False)["differing_pixels"] == 0
    with pytest.raises((ValueError, RuntimeError), match="cutoff"):
        make_integrator("apit", cutoff=-1.0)
