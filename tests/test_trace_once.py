"""Every symbolic loop of a frame traces its body once.

Dr.Jit traces a loop's body a second time when its state holds a variable the body does
not change (a literal such as a disabled AOV's value or a ray's ``maxt``, or, with its loop
optimisation on, any unchanged member: the sampler has one). The frame is the same either
way; the second trace is Python time paid by every traced frame (on 2026-12-20, 78 against
50 ms of tracing per Armadillo frame, its kernel unchanged): the whole bounce body twice,
every walk in it included, and each direct path's loop twice more.

The reference is the count itself, taken by wrapping ``dr.while_loop``: each call's body must
run once. The images of the frames these tests trace are checked against Embree and the
brute force elsewhere (``test_plugin_integrator``, ``test_agreement``).
"""
from __future__ import annotations

import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import collections

import drjit as dr
import mitsuba as mi
import pytest

from apit_mitsuba import scenes


def _body_traces(monkeypatch, fn):
    """``{label: [bodies traced per call]}`` of the symbolic loops ``fn()`` runs."""
    traces = collections.defaultdict(list)
    real = dr.while_loop

    def counted(state, cond, body, *args, **kw):
        label = kw.get("label") or getattr(body, "__qualname__", "?")
        calls = [0]

        def once(*s):
            calls[0] += 1
            return body(*s)

        out = real(state, cond, once, *args, **kw)
        traces[label].append(calls[0])
        return out

    monkeypatch.setattr(dr, "while_loop", counted)
    fn()
    monkeypatch.setattr(dr, "while_loop", real)
    return dict(traces)


@pytest.mark.parametrize("backend", ["apit_fast", "mitsuba"])
@pytest.mark.parametrize("aov", [{}, {"hit_signature": True}, {"complexity": True},
                                 {"max_depth": -1}])
def test_each_loop_body_traced_once(monkeypatch, backend, aov):
    scene = scenes.load_scene("default", 32, 32)
    integ = mi.load_dict({"type": "apit_whitted", "backend": backend, "resolution": 32,
                          "max_depth": 8, **aov})
    integ.prepare(scene)
    img = mi.render(scene, integrator=integ, seed=1, spp=1)   # compiles, untraced here
    dr.eval(img)

    def frame():
        dr.eval(mi.render(scene, integrator=integ, seed=2, spp=1))

    traces = _body_traces(monkeypatch, frame)
    assert "apit_whitted bounces" in traces
    if backend == "apit_fast":
        # the centre rays' direct path (camera and shadow rays) and the walk
        assert "apit fast direct path" in traces
    twice = {k: v for k, v in traces.items() if any(n != 1 for n in v)}
    assert not twice, f"loop bodies traced more than once per loop: {twice}"


@pytest.mark.parametrize("backend", ["apit_fast", "mitsuba"])
@pytest.mark.parametrize("aov", [{}, {"split_depth": 1}])
def test_camera_rays_are_the_bounce_loops_first_iteration(monkeypatch, backend, aov):
    """A frame traces each of its ray queries once: the camera rays' query and their
    shadow rays are the bounce loop's first iteration, not a copy of its body before the
    loop (which traced every walk of the body twice over; until 2026-12-20). With the
    paper's split, the split vertex is traced before the loop (it recurses in Python) and
    each branch's path from its first vertex on is one loop. The reference is where the
    queries are traced: inside a bounce loop's body or not."""
    scene = scenes.load_scene("default", 32, 32)
    integ = mi.load_dict({"type": "apit_whitted", "backend": backend, "resolution": 32,
                          "max_depth": 8, **aov})
    integ.prepare(scene)
    dr.eval(mi.render(scene, integrator=integ, seed=1, spp=1))
    inside, where = [0], []
    real = dr.while_loop

    def tracked(state, cond, body, *args, **kw):
        bounce = kw.get("label") == "apit_whitted bounces"

        def run(*s):
            inside[0] += bounce
            try:
                return body(*s)
            finally:
                inside[0] -= bounce
        return real(state, cond, run, *args, **kw)

    be = integ.backend
    for name in ("intersect", "occluded"):
        fn = getattr(be, name)

        def spy(*a, fn=fn, name=name, **k):
            where.append((name, inside[0] > 0))
            return fn(*a, **k)
        monkeypatch.setattr(be, name, spy)
    monkeypatch.setattr(dr, "while_loop", tracked)
    dr.eval(mi.render(scene, integrator=integ, seed=2, spp=1))
    monkeypatch.setattr(dr, "while_loop", real)
    plan = integ.plan
    lights = len(plan.lights.delta) + len(plan.lights.sampled)
    assert lights > 0
    # one vertex's queries: its ray, a shadow ray per light, the MIS sample's ray
    vertex = [("intersect", True)] + [("occluded", True)] * lights + \
        [("intersect", True)] * (bool(plan.lights.sampled) and integ.mis)
    inside_q = sorted(w for w in where if w[1])
    outside = sorted(w for w in where if not w[1])
    if aov:
        # the split vertex (its camera ray and shadow rays) before the loops, then one loop
        # per branch
        assert outside == sorted((name, False) for name, _ in vertex)
        assert inside_q == sorted(vertex * (2 if plan.refraction else 1))
    else:
        assert not outside, f"queries traced outside the bounce loop: {outside}"
        assert inside_q == sorted(vertex)
