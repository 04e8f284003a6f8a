"""Hit agreement between two backends on the real rays of a frame, each difference classified.

:func:`record_rays` renders one frame with a backend (by default ``mitsuba``) and keeps every
ray batch the integrator asked about: camera and bounce rays (``closest``) and shadow rays
(``shadow``). :func:`hit_agreement` replays those same rays through two backends and compares
their answers ray by ray: for closest-hit rays the hit triangle (shape and primitive) and
``t``; for shadow rays the boolean answer. Every ray they answer differently is classified
from geometry alone (the closest hits of both backends, the triangles' vertices):

- ``tie_shared_edge``: both hit, different triangles that share a vertex or an edge, at the
  same distance (``|t_a - t_b| <= tol``): the ray passes through the shared edge, where either
  triangle is a right answer;
- ``tie_same_distance``: both hit different, unconnected triangles at the same distance
  (coincident or touching surfaces);
- ``edge_graze``: one backend hits, the other misses or hits something farther, and the hit
  lies on an edge of its triangle (smallest barycentric coordinate <= ``edge_eps``): a ray
  through an edge that only one of the two (watertight and non-watertight) tests counts;
- ``endpoint_tie``: a shadow ray whose nearest occluder lies within ``tol`` of either end of
  the segment (the surface the ray starts on, or the light);
- ``t_only``: same triangle, ``t`` differing beyond ``tol`` (never seen; would be a bug);
- ``unexplained``: anything else: a bug to fix.

``tol`` is ``1e-4`` times the scene's bounding-box diagonal. Index conventions: shape
indices are positions in ``scene.shapes()`` (for a hit on an instance: the mesh's position in
its shape group, and the instance is compared too); primitive indices are local to their
shape.
"""
from __future__ import annotations

import numpy as np

import drjit as dr
import mitsuba as mi

from . import backends

CLASSES = ("tie_shared_edge", "tie_same_distance", "edge_graze", "endpoint_tie", "t_only",
           "unexplained")


class RecordingBackend(backends.IntersectionBackend):
    """Passes queries to ``inner`` and keeps every ray batch it was asked about."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []
        self.name = inner.name

    def prepare(self, scene, parts=None):
        self.inner.prepare(scene, parts)

    def intersect(self, scene, ray, active, coherent=False):
        self.calls.append(("closest", mi.Ray3f(ray), mi.Bool(active)))
        return self.inner.intersect(scene, ray, active, coherent)

    def occluded(self, scene, ray, active):
        self.calls.append(("shadow", mi.Ray3f(ray), mi.Bool(active)))
        return self.inner.occluded(scene, ray, active)


def record_rays(scene: mi.Scene, backend: str = "mitsuba", max_depth: int = 8, seed: int = 0,
                spp: int = 1) -> list:
    """Every active ray of one frame: a list of ``(kind, origins (R,3), directions (R,3),
    tmax (R,))`` NumPy batches in the order the integrator traced them (``kind`` is
    ``"closest"`` or ``"shadow"``). The bounce loop runs in evaluated mode so that each
    bounce is one batch."""
    from .render import make_integrator

    integ = make_integrator(backend, max_depth=max_depth, loop="evaluated")
    integ.prepare(scene)
    rec = RecordingBackend(integ.backend)
    integ.backend = rec
    img = mi.render(scene, integrator=integ, spp=spp, seed=seed)
    dr.eval(img)
    out = []
    for kind, ray, active in rec.calls:
        n = dr.width(ray.o)
        act = np.broadcast_to(np.array(active, bool), (n,))
        o = np.array(ray.o, np.float32).reshape(3, -1).T
        d = np.array(ray.d, np.float32).reshape(3, -1).T
        t = np.broadcast_to(np.array(ray.maxt, np.float32), (n,))
        out.append((kind, o[act], d[act], t[act].copy()))
    return out


def _closest(backend, scene, o, d, t):
    ray = mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(*d.T))
    ray.maxt = mi.Float(t)
    pi = backend.intersect(scene, ray, mi.Bool(True))
    valid = np.array(pi.valid, bool)
    instance = np.broadcast_to(np.array(dr.reinterpret_array(mi.UInt32, pi.instance),
                                        np.int64), valid.shape)
    return {"valid": valid,
            "t": np.where(valid, np.array(pi.t, np.float64), np.inf),
            "instance": np.where(valid, instance, 0),
            "shape": np.where(valid, np.array(pi.shape_index, np.int64), -1),
            "prim": np.where(valid, np.array(pi.prim_index, np.int64), -1),
            "u": np.array(pi.prim_uv.x, np.float64), "v": np.array(pi.prim_uv.y, np.float64)}


def _occluded(backend, scene, o, d, t):
    ray = mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(*d.T))
    ray.maxt = mi.Float(t)
    return np.array(backend.occluded(scene, ray, mi.Bool(True)), bool)


def _faces(scene):
    return [np.asarray(s.faces_buffer(), np.int64).reshape(-1, 3) if s.is_mesh() else None
            for s in scene.shapes()]


def _shares_vertex(faces, sa, pa, sb, pb) -> bool:
    if sa != sb or faces[sa] is None:
        return False
    return bool(set(faces[sa][pa]) & set(faces[sb][pb]))


def _on_edge(u, v, eps) -> bool:
    return min(u, v, 1.0 - u - v) <= eps


def hit_agreement(scene: mi.Scene, rays: list, a: backends.IntersectionBackend,
                  b: backends.IntersectionBackend, edge_eps: float = 1e-4,
                  max_examples: int = 20) -> dict:
    """Replay ``rays`` (from :func:`record_rays`) through backends ``a`` and ``b``.

    Returns ``rays`` (total), ``closest`` / ``shadow`` (counts), ``differ`` (rays answered
    differently), ``agreement`` (1 - differ / rays), ``classes`` (count per class of
    :data:`CLASSES`), ``by_kind`` and a few ``examples`` of each class.
    """
    a.prepare(scene)
    b.prepare(scene)
    bb = scene.bbox()
    tol = 1e-4 * float(dr.norm(bb.max - bb.min))
    faces = _faces(scene)
    classes = {c: 0 for c in CLASSES}
    examples = {c: [] for c in CLASSES}
    counts = {"closest": 0, "shadow": 0}
    differ_kind = {"closest": 0, "shadow": 0}

    def note(cls, kind, i, info):
        classes[cls] += 1
        differ_kind[kind] += 1
        if len(examples[cls]) < max_examples:
            examples[cls].append({"kind": kind, **info})

    for batch, (kind, o, d, t) in enumerate(rays):
        if len(o) == 0:
            continue
        counts[kind] += len(o)
        if kind == "closest":
            ha, hb = _closest(a, scene, o, d, t), _closest(b, scene, o, d, t)
            same = (ha["valid"] == hb["valid"]) & (ha["shape"] == hb["shape"]) & \
                (ha["prim"] == hb["prim"]) & (ha["instance"] == hb["instance"])
            dt = np.abs(np.where(ha["valid"], ha["t"], 0.0) - np.where(hb["valid"], hb["t"], 0.0))
            same_t = same & (~ha["valid"] | (dt <= tol))
            for i in np.nonzero(~same_t)[0]:
                info = {"batch": batch, "ray": int(i),
                        "a": [int(ha["shape"][i]), int(ha["prim"][i]), float(ha["t"][i])],
                        "b": [int(hb["shape"][i]), int(hb["prim"][i]), float(hb["t"][i])]}
                note(_classify_closest(ha, hb, i, tol, faces, edge_eps), kind, i, info)
        else:
            oa, ob = _occluded(a, scene, o, d, t), _occluded(b, scene, o, d, t)
            idx = np.nonzero(oa != ob)[0]
            if len(idx):
                # The occluder as each backend sees it (closest hit on the segment).
                sub = (o[idx], d[idx], t[idx])
                ha, hb = _closest(a, scene, *sub), _closest(b, scene, *sub)
                for j, i in enumerate(idx):
                    info = {"batch": batch, "ray": int(i), "a_occluded": bool(oa[i]),
                            "b_occluded": bool(ob[i]), "tmax": float(t[i]),
                            "a": [int(ha["shape"][j]), int(ha["prim"][j]), float(ha["t"][j])],
                            "b": [int(hb["shape"][j]), int(hb["prim"][j]), float(hb["t"][j])]}
                    note(_classify_shadow(ha, hb, j, float(t[i]), tol, edge_eps), kind, i,
                         info)
    total = counts["closest"] + counts["shadow"]
    differ = sum(classes.values())
    return {"rays": total, "closest": counts["closest"], "shadow": counts["shadow"],
            "differ": differ, "agreement": 1.0 - differ / max(total, 1),
            "differ_closest": differ_kind["closest"], "differ_shadow": differ_kind["shadow"],
            "classes": classes, "examples": {k: v for k, v in examples.items() if v},
            "tol": tol, "edge_eps": edge_eps, "a": a.name, "b": b.name}


def _instance(h, i) -> int:
    """The instance (registry id, 0 for a top-level shape) of hit ``i``; 0 where a record
    has no instances."""
    return int(h["instance"][i]) if "instance" in h else 0


def _classify_closest(ha, hb, i, tol, faces, edge_eps) -> str:
    va, vb = ha["valid"][i], hb["valid"][i]
    if va and vb:
        if ha["shape"][i] == hb["shape"][i] and ha["prim"][i] == hb["prim"][i] and \
                _instance(ha, i) == _instance(hb, i):
            return "t_only"
        if abs(ha["t"][i] - hb["t"][i]) <= tol:
            # Shape indices of instance hits count within the shape group: compare those
            # triangles' vertices only inside one instance.
            top = _instance(ha, i) == 0 and _instance(hb, i) == 0
            if top and _shares_vertex(faces, ha["shape"][i], ha["prim"][i], hb["shape"][i],
                                      hb["prim"][i]):
                return "tie_shared_edge"
            return "tie_same_distance"
    # One is nearer (or the only hit): it must lie on an edge of its triangle.
    near = ha if (va and (not vb or ha["t"][i] < hb["t"][i])) else hb
    if _on_edge(near["u"][i], near["v"][i], edge_eps):
        return "edge_graze"
    return "unexplained"


def _classify_shadow(ha, hb, j, tmax, tol, edge_eps) -> str:
    for h in (ha, hb):
        if h["valid"][j] and (h["t"][j] <= tol or h["t"][j] >= tmax - tol):
            return "endpoint_tie"
    for h in (ha, hb):
        if h["valid"][j] and _on_edge(h["u"][j], h["v"][j], edge_eps):
            return "edge_graze"
    return "unexplained"
