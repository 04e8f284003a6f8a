"""Both loop forms of the walk (``apit_drjit.walk.LOOP``: ``flat``, the default, and the
earlier ``nested``) against the float64 brute force, and against each other: the same walk
in another loop shape gives the same hits and the same per-ray counters."""
import apit_drjit  # noqa: F401  (first: libLLVM)

import os
import subprocess
import sys

import numpy as np
import pytest

from apit_drjit import walk
from apit_ref import brute, meshes, raysets

from _accel_harness import check_intersect

FAMILIES = ("random_inside", "surface_random", "surface_to_light")


@pytest.fixture(scope="module")
def scene():
    v, f = meshes.icosphere(3)
    wv, wf = meshes.box_walls((-2, -2, -2), (2, 2, 2))
    V = np.concatenate([v, wv]).astype(np.float32)
    F = np.concatenate([f, wf + len(v)])
    return V, F, meshes.open_scene_info(V, F, (0.31, 0.17, -0.23), name="sphere_in_box")


@pytest.mark.parametrize("method", ["pit", "abuffer"])
@pytest.mark.parametrize("family", FAMILIES)
def test_flat_and_nested_loops_agree_with_brute_force_and_each_other(scene, method, family,
                                                                     monkeypatch):
    V, F, info = scene
    o, d, tmax = raysets.FAMILIES[family](scene, 1500, 3, 16)
    tm = np.full(len(o), np.inf, np.float32) if tmax is None else tmax
    ref = brute.intersect(V, F, o, d, tm)
    acc = apit_drjit.build(V, F, info["center"], 16, method)
    out = {}
    for form in ("flat", "nested"):
        monkeypatch.setattr(walk, "LOOP", form)
        got = check_intersect(f"{family} {method} {form}", acc, scene, o, d, tm, ref)
        h = acc.intersect(o, d, tm, counters=True)
        out[form] = (got, {k: np.asarray(c) for k, c in h.counters.items()},
                     np.asarray(acc.occluded(o, d, tm)))
    (g0, c0, s0), (g1, c1, s1) = out["flat"], out["nested"]
    assert np.array_equal(g0.prim, g1.prim) and np.array_equal(g0.t, g1.t)
    assert np.array_equal(s0, s1)
    for k in c0:
        assert np.array_equal(c0[k], c1[k]), k


def test_loop_form_is_read_when_a_query_is_traced(scene, monkeypatch):
    """(So that the test above really runs both forms.)"""
    V, F, info = scene
    acc = apit_drjit.build(V, F, info["center"], 4, "pit")
    monkeypatch.setattr(walk, "LOOP", "spiral")
    with pytest.raises((ValueError, RuntimeError)) as e:
        acc.intersect(np.zeros((3, 3), np.float32), np.ones((3, 3), np.float32))
    cause = e.value if isinstance(e.value, ValueError) else e.value.__cause__ or e.value.__context__
    assert "LOOP='spiral'" in str(cause)


def test_unknown_loop_form_is_refused():
    p = subprocess.run([sys.executable, "-c", "import apit_drjit"], capture_output=True,
                       text=True, env={**os.environ, "APIT_WALK_LOOP": "spiral"})
    assert p.returncode != 0 and "APIT_WALK_LOOP='spiral'" in p.stderr
