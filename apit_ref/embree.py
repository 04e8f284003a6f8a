"""Embree 4 (through ``embreex`` 4.4) as the reference for big meshes.

What ``embreex`` does, read from its source (``embreex/rtcore_scene.pyx``, 4.4.0) and checked
against :mod:`.brute` in ``tests/test_references.py``:

- ``EmbreeScene()`` is a static scene with ``RTC_SCENE_FLAG_ROBUST`` set (the 4.x default
  ``robust=True``); ``TriangleMesh(scene, vertices, faces)`` copies float vertices and integer
  indices into Embree's own buffers.
- ``scene.run(origins, directions, dists=None, query='INTERSECT', output=1)`` wants float32
  C-contiguous ``(R, 3)`` arrays and traces one ray at a time (single thread). Every ray gets
  ``tnear = 0`` and ``tfar = dists`` (default 1e37). A float32 ``(R,)`` ``dists`` array is used
  *in place* and overwritten with the hit distances, so we pass a copy.
- The result is a dict ``u, v, Ng, tfar, primID, geomID``; a miss has ``primID = -1`` and
  ``tfar`` left at its input value. ``tfar`` is in units of the direction vector: directions
  need not be normalized (Embree solves for t on the ray as given).
- ``u, v`` are Embree's barycentrics ``p = (1 - u - v) p0 + u p1 + v p2``, the same as Mitsuba's,
  so no conversion is needed.
- ``query='OCCLUDED'`` returns int32, 0 where the ray is blocked and -1 where it is not.
- Embree accepts hits with ``tnear <= t <= tfar``. This module reports ``t < tmax`` (the
  ``apit_drjit`` convention) by passing ``tfar = tmax`` through :func:`numpy.nextafter` downward.
"""
from __future__ import annotations

import numpy as np

from .brute import Hits


class EmbreeReference:
    """Closest hit and any hit of a triangle mesh through Embree (float32, robust mode)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from embreex import rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh

        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
        self.faces = np.ascontiguousarray(faces, dtype=np.int32).reshape(-1, 3)
        self._scene = rtcs.EmbreeScene()
        self._mesh = TriangleMesh(self._scene, self.vertices, self.faces)

    @staticmethod
    def _prepare(origins, directions, tmax):
        o = np.ascontiguousarray(origins, dtype=np.float32).reshape(-1, 3)
        d = np.ascontiguousarray(directions, dtype=np.float32).reshape(-1, 3)
        if len(d) != len(o):
            raise ValueError(f"{len(o)} origins but {len(d)} directions")
        if tmax is None:
            tfar = np.full(len(o), np.inf, np.float32)
        else:
            tm = np.broadcast_to(np.asarray(tmax, np.float32), (len(o),))
            # Embree keeps t == tfar; we want t < tmax.
            tfar = np.nextafter(tm, np.float32(-np.inf)).astype(np.float32)
        return o, d, np.ascontiguousarray(tfar)

    def intersect(self, origins, directions, tmax=None) -> Hits:
        """Closest hit per ray with ``0 <= t < tmax``; ``t`` float32 values as float64 arrays."""
        o, d, tfar = self._prepare(origins, directions, tmax)
        if len(o) == 0:
            z = np.zeros(0)
            return Hits(z, np.zeros(0, np.int32), z, z)
        r = self._scene.run(o, d, dists=tfar.copy(), query="INTERSECT", output=1)
        prim = np.asarray(r["primID"], np.int32)
        hit = prim >= 0
        t = np.where(hit, r["tfar"].astype(np.float64), np.inf)
        u = np.where(hit, r["u"].astype(np.float64), 0.0)
        v = np.where(hit, r["v"].astype(np.float64), 0.0)
        return Hits(t, np.where(hit, prim, -1).astype(np.int32), u, v)

    def occluded(self, origins, directions, tmax=None) -> np.ndarray:
        """Any hit with ``0 <= t < tmax`` (bool (R,))."""
        o, d, tfar = self._prepare(origins, directions, tmax)
        if len(o) == 0:
            return np.zeros(0, bool)
        ids = self._scene.run(o, d, dists=tfar.copy(), query="OCCLUDED")
        return np.asarray(ids) == 0
