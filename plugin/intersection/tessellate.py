"""Analytic shapes (``sphere``, ``disk``, ``cylinder``) turned into triangle meshes.

The A-PIT backends intersect triangles, and ``apit_whitted`` renders triangle meshes only
with every backend, Embree's included, so that the images of different backends show the
same geometry. :func:`tessellate_scene` gives a scene in which each analytic shape is a
mesh in its place, with its BSDF, its area emitter (a new ``area`` emitter with the same
radiance texture) and smooth shading normals and texture coordinates of the analytic
shape, wherever the shape is: at the top level or inside a ``shapegroup`` (whose instances
are then made again over the tessellated group); everything else (meshes, sensors, lights,
the scene's own integrator, ids) is carried over as it is, once.

Accuracy ``eps`` is relative to the shape's radius: every circle of the shape is cut into
``n = ceil(pi / acos(1 - eps))`` (at least 3) straight segments, so that each segment lies
within ``eps * radius`` of the true circle (its chord sag ``r (1 - cos(pi / n))``); all
vertices lie on the surface. A sphere has ``n`` segments around and ``ceil(n / 2)`` rings;
the diagonals of its quads are longer than the segments and lie within ``2 eps * radius``.
``eps = 1e-3`` gives 71 segments per circle (a sphere of 5,112 triangles).

``apit render --tessellate EPS`` and ``render_to_files(..., tessellate=EPS)``
(:mod:`apit_mitsuba.integrator.render`) apply it after loading, the integrator's
``tessellate`` parameter before tracing.
"""
from __future__ import annotations

import math

import numpy as np

import mitsuba as mi

from .shapes import ANALYTIC, SceneElementError, children, group_of, name_of, shape_kind


def segments(eps: float) -> int:
    """Segments per full circle for a relative chord sag of at most ``eps``."""
    if not 0.0 < eps < 1.0:
        raise ValueError(f"tessellate accuracy must be in (0, 1) (relative to the radius), "
                         f"got {eps}")
    return max(3, math.ceil(math.pi / math.acos(1.0 - eps)))


def sphere_mesh(n: int):
    """Unit sphere: vertices, normals, uv (Mitsuba's: phi / 2pi, theta / pi), faces."""
    rings = max(2, math.ceil(n / 2))
    theta = np.linspace(0.0, np.pi, rings + 1)
    phi = np.linspace(0.0, 2 * np.pi, n + 1)          # the seam is duplicated for uv
    t, p = np.meshgrid(theta, phi, indexing="ij")
    v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    uv = np.stack([p / (2 * np.pi), t / np.pi], -1).reshape(-1, 2)
    idx = np.arange((rings + 1) * (n + 1)).reshape(rings + 1, n + 1)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, :-1], idx[1:, 1:]
    # Outward winding (counter-clockwise seen from outside); drop the pole slivers.
    f1 = np.stack([a, c, d], -1)[1:].reshape(-1, 3)
    f2 = np.stack([a, d, b], -1)[:-1].reshape(-1, 3)
    return v, v.copy(), uv, np.concatenate([f1, f2])


def disk_mesh(n: int):
    """Unit disk in the plane z = 0, normal +z: a fan around the centre."""
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], -1)
    v = np.concatenate([np.zeros((1, 3)), ring])
    uv = np.concatenate([[[0.0, 0.0]], np.stack([np.ones(n), phi / (2 * np.pi)], -1)])
    k = np.arange(n)
    faces = np.stack([np.zeros(n, int), 1 + k, 1 + (k + 1) % n], -1)
    normals = np.tile([0.0, 0.0, 1.0], (n + 1, 1))
    return v, normals, uv, faces


def cylinder_mesh(n: int):
    """Unit cylinder around z from z = 0 to 1, no caps, normals outward."""
    phi = np.linspace(0.0, 2 * np.pi, n + 1)
    ring = np.stack([np.cos(phi), np.sin(phi)], -1)
    v = np.concatenate([np.c_[ring, np.zeros(n + 1)], np.c_[ring, np.ones(n + 1)]])
    normals = np.c_[np.concatenate([ring, ring]), np.zeros(2 * (n + 1))]
    uv = np.concatenate([np.c_[phi / (2 * np.pi), np.zeros(n + 1)],
                         np.c_[phi / (2 * np.pi), np.ones(n + 1)]])
    k = np.arange(n)
    top = k + n + 1
    faces = np.concatenate([np.stack([k, k + 1, top + 1], -1), np.stack([k, top + 1, top], -1)])
    return v, normals, uv, faces


_BUILD = {"Sphere": sphere_mesh, "Disk": disk_mesh, "Cylinder": cylinder_mesh}


def tessellate_shape(shape, eps: float) -> mi.Mesh:
    """One analytic shape as an ``mi.Mesh`` (see the module docstring)."""
    kind = shape_kind(shape)
    if kind not in ANALYTIC:
        raise SceneElementError(f"shape {name_of(shape)} is a {kind}, not one of the analytic "
                                f"shapes {ANALYTIC} that can be tessellated")
    v, n, uv, f = _BUILD[kind](segments(eps))
    m = np.asarray(mi.traverse(shape)["to_world"].matrix, np.float64).reshape(4, 4)
    v = v @ m[:3, :3].T + m[:3, 3]
    n = n @ np.linalg.inv(m[:3, :3])          # normals by the inverse transpose
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    if shape.has_flipped_normals():
        f = f[:, ::-1]
        n = -n
    props = mi.Properties()
    if shape.bsdf() is not None:
        props["bsdf"] = shape.bsdf()
    if shape.emitter() is not None:
        radiance = dict(children(shape.emitter())).get("radiance")
        if radiance is None:
            raise SceneElementError(f"shape {name_of(shape)}: its emitter "
                                    f"{shape.emitter().class_name()} has no radiance to carry "
                                    f"over to the tessellated mesh")
        props["emitter"] = mi.load_dict({"type": "area", "radiance": radiance})
    mesh = mi.Mesh(shape.id(), len(v), len(f), props=props, has_vertex_normals=True,
                   has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(v.astype(np.float32).ravel())
    params["vertex_normals"] = mi.Float(n.astype(np.float32).ravel())
    params["vertex_texcoords"] = mi.Float(uv.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(f.astype(np.uint32).ravel())
    params.update()
    return mesh


def _is_group(obj) -> bool:
    return isinstance(obj, mi.Shape) and obj.class_name().startswith("ShapeGroup")


def _has_analytic(obj) -> bool:
    return isinstance(obj, mi.Shape) and shape_kind(obj) in ANALYTIC


def _tessellated_group(group, eps: float):
    """A new shape group holding ``group``'s shapes, the analytic ones as meshes."""
    d = {"type": "shapegroup"}
    for name, obj in children(group):
        if isinstance(obj, mi.Shape):
            d[obj.id() or name] = tessellate_shape(obj, eps) if _has_analytic(obj) else obj
    return mi.load_dict(d)


def tessellate_scene(scene: mi.Scene, eps: float) -> mi.Scene:
    """``scene`` with every analytic shape replaced by its mesh: top-level shapes, and shapes
    inside shape groups (each instance of such a group is made again, with its id and
    ``to_world``, over the new group). Returns the same scene object when it has none.

    Everything else is carried over as the same object, once: the scene's integrator (a
    file's own ``<integrator>`` included), sensors, emitters, meshes, and the ids of all.
    """
    segments(eps)
    objs = children(scene)
    groups = [o for _, o in objs if _is_group(o)]
    changed = {id(g): g for g in groups
               if any(_has_analytic(o) for _, o in children(g))}
    if not changed and not any(_has_analytic(o) for _, o in objs):
        return scene
    new_group = {k: _tessellated_group(g, eps) for k, g in changed.items()}
    d = {"type": "scene"}
    for name, obj in objs:
        key = obj.id() or name
        if _has_analytic(obj):
            d[key] = tessellate_shape(obj, eps)
        elif id(obj) in new_group:
            d[key] = new_group[id(obj)]
        elif isinstance(obj, mi.Shape) and shape_kind(obj) == "instance":
            group = group_of(obj, {n: g for n, g in objs if _is_group(g)})
            if id(group) in new_group:
                to_world = mi.traverse(obj)["to_world"]
                d[key] = mi.load_dict({"type": "instance", "group": new_group[id(group)],
                                       "to_world": mi.ScalarTransform4f(
                                           np.asarray(to_world.matrix, np.float64)
                                           .reshape(4, 4))})
            else:
                d[key] = obj
        else:
            d[key] = obj
    return mi.load_dict(d)
