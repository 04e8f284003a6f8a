"""Frozen frames (``apit_mitsuba.integrator.frozen``): a replayed frame is the traced frame.

The reference is the same integrator's frame traced by ``mi.render`` (the code path every
other test checks against Embree and brute force); a replay that read a stale structure,
stale material tables or a stale seed would differ from it.
"""
from __future__ import annotations

import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import json

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from apit_mitsuba import scenes
from apit_mitsuba.integrator.frozen import FrozenFrames, jit_state
from apit_mitsuba.integrator.render import render_progressive

FILM = 48
#: The first two frames record (FrozenFrames' docstring); a few more give the replays a
#: margin.
MAX_FRAMES = 16


def _integrator(backend):
    return mi.load_dict({"type": "apit_whitted", "backend": backend, "resolution": 32})


def _traced(scene, integ, seed):
    return np.array(mi.render(scene, integrator=integ, seed=seed, spp=1))


def _replays(scene, integ, frames, seeds):
    """Frozen frames of ``seeds`` until ``frames`` replays happened: ``[(seed, image)]`` of
    the replayed ones."""
    out = []
    for seed in seeds:
        img = np.array(frames(scene, seed))
        if not frames.recorded:
            out.append((seed, img))
        if len(out) >= 2:
            break
    return out


@pytest.mark.parametrize("backend", ["mitsuba", "apit_fast"])
def test_replayed_frames_equal_traced_frames(backend):
    scene = scenes.load_scene("default", FILM, FILM)
    integ = _integrator(backend)
    frames = FrozenFrames(integ)
    replays = _replays(scene, integ, frames, range(1, MAX_FRAMES + 1))
    assert len(replays) >= 2, f"no replay in {MAX_FRAMES} frames ({frames.recordings} recordings)"
    for seed, img in replays:
        ref = _traced(scene, integ, seed)
        assert np.isfinite(img).all()
        assert np.array_equal(img, ref), f"seed {seed}: replay differs from the traced frame"
    # Different seeds are different data (not the recording's own random numbers).
    assert not np.array_equal(replays[0][1], replays[1][1])
    # Nothing changed, so after the first two frames the frames are replays. Dr.Jit 1.5 may
    # still record one again now and then, whatever this code hands it (identical
    # state_fn output measured around such a frame, 2026-12-19; it happened in one order
    # of test files, every time, and not in another): most must replay.
    again = []
    for seed in range(50, 56):
        frames(scene, seed)
        again.append(frames.recorded)
    assert sum(again) <= 2, f"frames recorded again: {again}"


def test_a_changed_material_is_a_new_plan_and_a_new_recording():
    """The glass's index of refraction changed through mi.traverse: prepare makes a new plan
    (an unchanged scene keeps its plan object), the frame is recorded again and shows it."""
    scene = scenes.load_scene("default", FILM, FILM)
    integ = _integrator("apit_fast")
    frames = FrozenFrames(integ)
    assert integ.prepare(scene) is integ.prepare(scene)
    assert _replays(scene, integ, frames, range(1, MAX_FRAMES + 1))
    before = _traced(scene, integ, 200)
    params = mi.traverse(scene)
    key = sorted(k for k in params.keys() if k.endswith(".eta"))[0]
    params[key] = 1.9
    params.update()
    img = np.array(frames(scene, 200))
    assert frames.recorded
    assert np.array_equal(img, _traced(scene, integ, 200))
    assert not np.array_equal(img, before)


def test_replay_after_the_geometry_moved_sees_the_new_structure():
    """A mesh moved between frames: the structure is rebuilt outside the frozen function and
    the next frozen frames show the moved mesh, as a traced frame does."""
    scene = scenes.load_scene("default", FILM, FILM)
    integ = _integrator("apit_fast")
    frames = FrozenFrames(integ)
    assert _replays(scene, integ, frames, range(1, MAX_FRAMES + 1))
    before = _traced(scene, integ, 100)
    params = mi.traverse(scene)
    key = sorted(k for k in params.keys() if k.endswith("vertex_positions"))[0]
    v = np.array(params[key]).reshape(-1, 3)
    params[key] = mi.Float((v + np.array([0.07, 0.05, 0.0], np.float32)).ravel())
    params.update()
    builds = integ.backend.builds
    for seed in (100, 101, 102):
        img = np.array(frames(scene, seed))
        ref = _traced(scene, integ, seed)
        assert np.array_equal(img, ref), f"seed {seed}: frozen frame differs after the move"
    assert integ.backend.builds == builds + 1
    assert not np.array_equal(_traced(scene, integ, 100), before)


def test_progressive_render_with_freeze_gives_the_traced_image():
    scene = scenes.load_scene("default", FILM, FILM)
    integ = _integrator("apit_fast")
    a = render_progressive(scene, integ, spp=6, seed=3)
    b = render_progressive(scene, integ, spp=6, seed=3, freeze=True)
    assert a.recordings == 0 and 1 <= b.recordings <= 6
    assert np.array_equal(a.image, b.image)


def test_jit_state_finds_arrays_and_values_of_nested_objects():
    class Holder:
        def __init__(self):
            self.table = mi.Float([1.0, 2.0])
            self.nested = {"counts": [mi.UInt32([3, 4]), 7], "centre": np.array([0.5, 1.5])}
            self.scale = 2.5

    h = Holder()
    arrays, leaves = jit_state(h)
    assert [dr.width(a) for a in arrays] == [2, 2]
    assert 7 in leaves and 2.5 in leaves
    h.nested["centre"][0] = 0.25
    assert jit_state(h)[1] != leaves
    # A NaN (a statistic of an empty structure) must not make every call's state new: two
    # NaN objects hash apart in Python.
    h2 = Holder()
    h2.nested["centre"][0] = 0.25
    h.scale, h2.scale = float("nan"), float("nan")
    assert hash(jit_state(h)[1]) == hash(jit_state(h2)[1])


@pytest.mark.parametrize("loop", ["evaluated", "wavefront"])
def test_loop_forms_that_decide_on_the_host_are_refused(loop):
    integ = mi.load_dict({"type": "apit_whitted", "backend": "mitsuba", "loop": loop})
    with pytest.raises(ValueError, match=f"loop='{loop}' cannot be frozen"):
        FrozenFrames(integ)


def test_a_sensor_mitsuba_cannot_freeze_is_a_clear_error_and_traced_frames_go_on():
    """An orthographic sensor (Mitsuba 3.9.1 cannot freeze a frame through it, with its own
    ``path`` integrator either): a ValueError that names the sensor and says what to do,
    instead of Dr.Jit's recording error; a traced frame of that scene afterwards is the
    ``mitsuba`` backend's image, and a perspective scene still freezes and replays."""
    d = scenes.scene_dict("diffuse", FILM)
    T = mi.ScalarTransform4f
    d["sensor"] = {"type": "orthographic", "film": d["sensor"]["film"],
                   "to_world": T().look_at(origin=[0.2, 0.3, 0.9], target=[0, -0.3, -1],
                                           up=[0, 1, 0])}
    ortho = mi.load_dict(d)
    integ = _integrator("apit_fast")
    with pytest.raises(ValueError, match="OrthographicCamera sensor cannot be frozen"):
        FrozenFrames(integ)(ortho, 0)
    ref = _traced(ortho, _integrator("mitsuba"), 3)
    assert np.abs(_traced(ortho, integ, 3) - ref).max() < 1e-4
    scene = scenes.load_scene("diffuse", FILM)
    frames = FrozenFrames(integ)
    replays = _replays(scene, integ, frames, range(MAX_FRAMES))
    assert replays
    for seed, img in replays:
        assert np.array_equal(img, _traced(scene, integ, seed))


def test_cli_freeze_writes_the_traced_image(tmp_path):
    """``apit render default --freeze``: the same EXR as without, and its JSON says how many
    recordings the frames took."""
    from apit_mitsuba.cli import main as cli_main
    from apit_mitsuba.comparison import images

    outs = {}
    for flag in ([], ["--freeze"]):
        out = tmp_path / ("frozen" if flag else "traced") / "img.exr"
        rc = cli_main(["render", "default", "--backend", "apit_fast", "--resolution", "32",
                       "--film", "40x30", "--spp", "5", "--seed", "2", "-o", str(out),
                       "--quiet", "--no-full-kernel", *flag])
        assert rc == 0
        outs[bool(flag)] = (images.read_image(out),
                            json.loads(out.with_suffix(".json").read_text()))
    (a, ia), (b, ib) = outs[False], outs[True]
    assert not ia["frozen"] and ia["recordings"] == 0
    assert ib["frozen"] and 1 <= ib["recordings"] <= 3
    assert np.array_equal(a, b)


VARIANT_CHECK = r"""
import json
import apit_mitsuba, mitsuba as mi, numpy as np
mi.set_variant("{variant}")
from apit_mitsuba import scenes
from apit_mitsuba.integrator.frozen import FrozenFrames
scene = scenes.load_scene("default", 24, 20)
integ = mi.load_dict({{"type": "apit_whitted", "backend": "apit_fast", "resolution": 16}})
out = {{}}
try:
    frames = FrozenFrames(integ)
except ValueError as e:
    out["refused"] = str(e)
else:
    equal, replays = True, 0
    for seed in range(10, 16):
        img = np.array(frames(scene, seed))
        replays += not frames.recorded
        ref = np.array(mi.render(scene, integrator=integ, seed=seed, spp=1))
        equal &= bool(np.array_equal(img, ref))
    out.update(equal=equal, replays=replays)
print("RESULT", json.dumps(out))
"""


def test_mono_frames_replay_and_spectral_is_refused_by_name():
    """``llvm_ad_mono`` frames replay bit-equal to traced ones; ``llvm_ad_spectral`` is
    refused before any recording, naming the variant (Mitsuba 3.9.1's own ``path`` fails
    to record there), not a crash inside Dr.Jit."""
    import subprocess
    import sys
    from pathlib import Path

    def run(variant):
        r = subprocess.run([sys.executable, "-c", VARIANT_CHECK.format(variant=variant)],
                           capture_output=True, text=True, timeout=600,
                           cwd=Path(__file__).resolve().parents[1])
        assert r.returncode == 0, r.stderr[-3000:]
        line = next(ln for ln in r.stdout.splitlines() if "RESULT " in ln)
        return json.loads(line[line.index("RESULT ") + len("RESULT "):])

    mono = run("llvm_ad_mono")
    assert mono.get("equal") is True and mono["replays"] >= 3, mono
    spectral = run("llvm_ad_spectral")
    assert "llvm_ad_spectral" in spectral.get("refused", ""), spectral
