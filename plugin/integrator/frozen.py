"""Frames without re-tracing: ``apit_whitted``'s frame recorded once by ``dr.freeze`` and
replayed.

A frame of a Dr.Jit renderer costs its kernels *and* the Python tracing that builds them
(on the paper's Armadillo, 512^2, N = 128, an Intel Xeon with AVX-512: 48 of ``apit_fast``'s
120 ms per frame against 11 of Embree's 67 ms, ``reports/bench_frozen.md``'s run of
2026-12-19 19:20 UTC). An accumulative renderer draws many frames of one scene, so it can record the
frame once and replay its kernels (:func:`drjit.freeze`), as Mitsuba's own integrators can.

What a replay must not miss (Dr.Jit's "implicit inputs" pitfall): the structure's arrays
and the kernel plan's tables live on Python objects, not in ``mi.render``'s arguments.
:func:`jit_state` collects them, with every Python-level value the traced kernel depends on
(the plan's flags and constants, which structures exist), and :class:`FrozenFrames` hands
both to ``dr.freeze`` as ``state_fn``: new arrays of the same kind are fed to the recorded
kernels, and any change of a Python-level value (a rebuilt structure, a new plan) records
the frame afresh. The scene's own parameters are ``mi.render``'s input and are traversed by
Dr.Jit itself. The integrator is planned and its structure built (or kept) *before* each
call, outside the frozen function (:meth:`.WhittedIntegrator.sample` skips its own
``prepare`` inside the freezing scope), since a build reads arrays on the host.

A replayed frame gives the same image as a traced one with the same seed, bit for bit
(``tests/test_frozen_frames.py``).
"""
from __future__ import annotations

import dataclasses
import gc

import drjit as dr
import mitsuba as mi
import numpy as np

#: How deep :func:`jit_state` follows attributes (the backend's structures nest 4-5 deep).
MAX_DEPTH = 16

_LEAVES = (bool, int, float, str, bytes, type(None))


def jit_state(obj) -> tuple[tuple, tuple]:
    """``(arrays, leaves)`` reachable from ``obj``: every Dr.Jit array (in attribute order,
    each once) and every Python scalar (bool, int, float, str) met on the way, in the same
    order, through attributes, lists, tuples, dicts and dataclasses.

    Mitsuba objects (BSDFs, emitters, shapes) are not followed: they belong to the scene,
    which Dr.Jit traverses as the frozen function's input. NumPy arrays are host data the
    kernels do not read, but a small one (at most 64 values: a centre, bounds) contributes its
    values to ``leaves``, a bigger one its identity. A Mitsuba object contributes its ``id``
    (a kernel traced for one object is not replayed for another)."""
    arrays, leaves, seen = [], [], set()

    def walk(x, depth):
        if isinstance(x, _LEAVES):
            # (a NaN would hash by identity: a new recording every call)
            leaves.append("nan" if isinstance(x, float) and x != x else x)
            return
        if id(x) in seen or depth > MAX_DEPTH:
            return
        seen.add(id(x))
        if dr.is_array_v(x):
            arrays.append(x)
        elif isinstance(x, mi.Object):
            leaves.append(("mitsuba", id(x)))
        elif isinstance(x, np.ndarray):
            # Small host arrays (a centre, bounds) may be baked into the kernel as constants.
            leaves.append((x.shape, str(x.dtype), x.tobytes() if x.size <= 64 else id(x)))
        elif callable(x):
            return
        elif isinstance(x, (list, tuple)):
            for y in x:
                walk(y, depth + 1)
        elif isinstance(x, dict):
            for k, y in x.items():
                leaves.append(repr(k))
                walk(y, depth + 1)
        elif dataclasses.is_dataclass(x):
            for f in dataclasses.fields(x):
                walk(getattr(x, f.name, None), depth + 1)
        elif hasattr(x, "__dict__"):
            for k, y in vars(x).items():
                leaves.append(k)
                walk(y, depth + 1)
        elif hasattr(x, "__slots__"):
            for k in x.__slots__:
                walk(getattr(x, k, None), depth + 1)

    walk(obj, 0)
    return tuple(arrays), tuple(leaves)


def _unseen_input(e: BaseException):
    """The line of Dr.Jit's recording error (in ``e`` or what it was raised from) that says
    a variable created before the recording was used without being an input, else None."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        for line in str(e).splitlines():
            if "was created before recording was started" in line:
                return line.strip()
        e = e.__cause__ or e.__context__
    return None


def same_plan(a, b) -> bool:
    """Whether two kernel plans (or any two objects :func:`jit_state` walks) hold the same
    Python-level values and arrays of the same types and contents (the plan's tables are a
    few rows: read on the host)."""
    (xa, la), (xb, lb) = jit_state(a), jit_state(b)
    if la != lb or len(xa) != len(xb):
        return False
    for u, v in zip(xa, xb):
        if type(u) is not type(v) or dr.width(u) != dr.width(v):
            return False
        if not np.array_equal(np.asarray(u), np.asarray(v)):
            return False
    return True


class FrozenFrames:
    """``frames(scene, seed, spp=1, sensor=0)``: one frame of ``integrator`` (an
    ``apit_whitted`` instance) on ``scene``, the first call traced and recorded, later ones
    replayed while nothing Python-level changed (:attr:`recordings` counts the recordings).

    ``seed`` is a Python int (a frame's Mitsuba seed); it reaches the kernels as an opaque
    ``UInt32``, so a new seed is new data, not a new recording.

    The first two calls record (the second makes Dr.Jit's auto-opaque literals opaque, as
    with Mitsuba's own integrators); later ones replay, though Dr.Jit 1.5 may still record
    one again now and then with this class's state unchanged (seen in one order of the test
    files, 2026-12-19; the stock Cornell box with ``apit``: its 6th frame). A plan made anew each frame with new
    table arrays made Dr.Jit record again at random (5 and 10 of 16 frames on the built-in
    scene, 2026-12-19), so :meth:`.WhittedIntegrator.prepare` keeps a plan equal to the
    last (:func:`same_plan`). A recorded frame is an ordinary traced frame with the same
    image; :attr:`recorded` says whether the last call was one."""

    def __init__(self, integrator):
        if mi.is_spectral:
            # Mitsuba 3.9.1's spectral sampling reads a 95-entry table that no frozen
            # function gets as an input: its own `path` integrator fails the same way
            # ("was created before recording was started, but it was not specified as an
            # input variable", 2026-12-19).
            raise ValueError(
                f"FrozenFrames: the spectral variant {mi.variant()!r} cannot be frozen "
                f"(Mitsuba 3.9.1's spectral tables are not inputs a frozen function sees; "
                f"its own integrators fail alike); render it traced, or use an RGB or mono "
                f"variant")
        loop = getattr(integrator, "loop", "symbolic")
        if loop != "symbolic":
            # 'wavefront' compacts its rays (dr.compress) between bounces: Dr.Jit records
            # such a frame again at every call. 'evaluated' loops run until no lane is
            # active, decided on the host: a replay repeats the recorded iteration count
            # and gave a different image (the mitsuba backend, built-in scene, 2026-12-19).
            raise ValueError(
                f"FrozenFrames: the integrator's loop={loop!r} cannot be frozen (its frame "
                f"depends on host-side decisions about the rays); use loop='symbolic', the "
                f"default")
        self.integrator = integrator

        def frame(scene, seed, spp, sensor):
            return mi.render(scene, integrator=integrator, sensor=sensor, seed=seed, spp=spp)

        def state(scene, seed, spp, sensor):
            arrays, leaves = jit_state((integrator.plan, integrator.backend))
            return arrays, hash(leaves)

        self._frame = dr.freeze(frame, state_fn=state)
        #: whether the last call traced and recorded the frame (else it was a replay)
        self.recorded = False

    @property
    def recordings(self) -> int:
        """How many times the frame was traced and recorded."""
        return self._frame.n_recordings

    def __call__(self, scene: mi.Scene, seed: int, spp: int = 1, sensor: int = 0):
        self.integrator.prepare(scene, int(sensor))
        seed = dr.opaque(mi.UInt32, int(seed) & 0xFFFFFFFF)
        # Python's cycle collector must not run inside the recording: freeing an evaluated
        # array there (earlier frames' garbage) defers the free to a host function, which
        # Dr.Jit cannot record ("enqueue_host_func(): this function cannot be recorded").
        dr.sync_thread()
        was = gc.isenabled()
        gc.disable()
        before = self.recordings
        try:
            return self._frame(scene, seed, int(spp), int(sensor))
        except RuntimeError as e:
            unseen = _unseen_input(e)
            if unseen is None:
                raise
            cam = scene.sensors()[int(sensor)].class_name() if scene.sensors() else "?"
            raise ValueError(
                f"FrozenFrames: a frame through this scene's {cam} sensor cannot be frozen: "
                f"Dr.Jit met a variable of the scene that no frozen function sees as an input "
                f"({unseen}); Mitsuba 3.9.1's own `path` integrator fails the same way with "
                f"its orthographic and thinlens sensors (2026-12-20). Render it traced "
                f"(without --freeze / FrozenFrames), or through a perspective sensor") from None
        finally:
            self.recorded = self.recordings > before
            if was:
                gc.enable()
