"""The same input builds the same structure in any process (issue 12, item 4).

Two fresh Python processes build the same scene (an icosphere in a closed box, with
triangles that share pixels and tie in depth) with every method and print a digest of every
array the walk reads and of the statistics; the digests must be identical. A build that
depended on thread scheduling (atomics deciding an order), on hash randomisation or on
anything else outside its input would differ here.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import dataclasses, hashlib, json
import apit_drjit
import numpy as np
from apit_ref import meshes

v, f = meshes.icosphere(4, radius=0.4)
wv, wf = meshes.box_walls((-1, -1, -1), (1, 1, 1))
V = np.concatenate([v, wv, v * 0.5]).astype(np.float32)     # a second sphere inside the first
F = np.concatenate([f, wf + len(v), f + len(v) + len(wv)])
out = {}
for method in apit_drjit.METHODS:
    acc = apit_drjit.build(V, F, (0.31, 0.17, -0.23), resolution=24, method=method)
    h = hashlib.sha256()
    groups = [(name, g) for name, g in sorted(vars(acc).items()) if dataclasses.is_dataclass(g)]
    assert groups, "Accel has no typed array groups"
    for name, g in groups:
        for fld in dataclasses.fields(g):
            a = getattr(g, fld.name)
            if type(a).__module__.startswith("drjit") and not dataclasses.is_dataclass(a):
                h.update(f"{name}.{fld.name}".encode()); h.update(np.asarray(a).tobytes())
    stats = {k: v for k, v in acc.stats.items() if k != "build_ms"}
    out[method] = [h.hexdigest(), json.dumps(stats, sort_keys=True, default=str)]
print(json.dumps(out))
"""


def _run() -> dict:
    env = dict(os.environ, PYTHONHASHSEED="random")
    r = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_two_processes_build_identical_structures():
    a, b = _run(), _run()
    assert set(a) == set(b)
    for method in a:
        assert a[method][1] == b[method][1], f"{method}: statistics differ between processes"
        assert a[method][0] == b[method][0], f"{method}: arrays differ between processes"


@pytest.mark.parametrize("method", ["pit", "fast"])
def test_digest_sees_a_changed_tree(method):
    """The digest can fail: a different insertion order (faces permuted) changes the trees."""
    import hashlib

    import numpy as np

    import apit_drjit
    from apit_ref import meshes

    v, f = meshes.icosphere(3, radius=0.4)
    wv, wf = meshes.box_walls((-1, -1, -1), (1, 1, 1))
    V = np.concatenate([v, wv, v * 0.5]).astype(np.float32)
    F = np.concatenate([f, wf + len(v), f + len(v) + len(wv)])

    def digest(F):
        acc = apit_drjit.build(V, F, (0.31, 0.17, -0.23), resolution=24, method=method)
        return hashlib.sha256(np.asarray(acc.trees.disc).tobytes() + np.asarray(acc.trees.left).tobytes()).hexdigest()

    assert digest(F) == digest(F)
    assert digest(F) != digest(F[::-1].copy())


def test_the_structure_is_typed_groups_of_arrays():
    """Issue 12, item 6: the walk reads typed groups (``tris``, ``near``, ``frags``, ``pixels``,
    ``trees``...), not loose attributes looked up by name."""
    import dataclasses

    import apit_drjit
    from apit_ref import meshes

    v, f = meshes.icosphere(1, radius=0.4)
    for method in apit_drjit.METHODS:
        acc = apit_drjit.build(v, f, (0.9, 0.1, 0.2), 8, method)
        for group in ("tris", "near", "frags", "pixels"):
            assert dataclasses.is_dataclass(getattr(acc, group)), (method, group)
        assert dataclasses.is_dataclass(acc.trees) == (method != "abuffer")
        loose = [k for k, a in vars(acc).items() if type(a).__module__.startswith("drjit")
                 and k != "center_o" and k != "pad_w_abs"]
        assert not loose, f"{method}: loose Dr.Jit arrays on Accel: {loose}"


SCENE_SCRIPT = r"""
import hashlib, json
import apit_mitsuba
import mitsuba as mi
import numpy as np
from apit_mitsuba.intersection import backends
from apit_mitsuba import scenes

T = mi.ScalarTransform4f
d = {"type": "scene", "sensor": scenes.camera(8, 8)}
for k in range(12):   # many shapes: scene.shapes() order varies between processes
    d[f"s{k}"] = {"type": "cube" if k % 2 else "rectangle",
                  "to_world": T().translate([0.3 * k - 1.5, 0.1 * k, -1.0]).scale(0.2)}
scene = mi.load_dict(d)
tris = backends.scene_triangles(scene)
be = backends.make_backend("apit", resolution=16)
be.prepare(scene)
acc = be._accel
h = hashlib.sha256(tris["vertices"].tobytes() + tris["faces"].tobytes())
for a in (acc.trees.disc, acc.trees.left, acc.frags.tri):
    h.update(np.asarray(a).tobytes())
print(json.dumps([h.hexdigest(), [p.mesh.id() for p in tris["parts"]],
                  [s.id() for s in scene.shapes()]]))
"""


def test_a_mitsuba_scene_builds_the_same_structure_in_two_processes():
    """The triangles of a Mitsuba scene are ordered by content, not by scene.shapes() (whose
    order varies between processes), so two processes build the same trees."""
    outs = []
    for _ in range(3):
        r = subprocess.run([sys.executable, "-c", SCENE_SCRIPT], cwd=ROOT, capture_output=True,
                           text=True, timeout=600, env=dict(os.environ, PYTHONHASHSEED="random"))
        assert r.returncode == 0, r.stderr[-3000:]
        outs.append(json.loads(r.stdout.strip().splitlines()[-1]))
    assert len({o[0] for o in outs}) == 1, [o[1] for o in outs]
    assert len({tuple(o[1]) for o in outs}) == 1
