"""What geometry a scene holds, as the integrator and the backends need to know it.

:func:`scene_parts` walks a loaded ``mi.Scene`` and returns one :class:`Part` per triangle
mesh a ray can hit: each top-level mesh, and each mesh of each ``instance`` of a
``shapegroup`` (with the instance's ``to_world``). The custom backends build their structure
from the parts' world-space triangles (:func:`part_triangles`) and map a hit back to the part,
so that Mitsuba's ``compute_surface_interaction`` (and so the shading) sees the instanced
mesh, its BSDF and its instance, exactly as after an Embree hit.

Anything a ray could hit that is not a triangle mesh is a :class:`SceneElementError` naming
the element (:func:`name_of`: its id; an XML element without one has an id made of its type
and file position, ``'sphere (scene_xml:12:5)'``, given by
:func:`apit_mitsuba.scenes.load_scene`) and its type, raised before anything is rendered: analytic shapes (``sphere``,
``disk``, ``cylinder``) name the ``tessellate`` option that turns them into meshes
(:mod:`.tessellate`); curves, SDF grids and ellipsoids have no meaning here. Participating
media are an error too (the Whitted integrator traces surfaces in vacuum).

Order: parts come in the order of ``scene.shapes()`` (which varies between processes), and
within an instance in the shape group's own order; nothing repeatable depends on it.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

import drjit as dr
import mitsuba as mi

#: Analytic shapes that :mod:`.tessellate` turns into meshes, by ``mi.ShapeType`` name.
ANALYTIC = ("Sphere", "Disk", "Cylinder")


class SceneElementError(ValueError):
    """An element of the scene (shape, BSDF, emitter, medium) the integrator cannot render."""


@dataclass
class Part:
    """One triangle mesh as a ray meets it: a top-level mesh, or a mesh of an instance."""
    mesh: object                 # the mi.Mesh (its BSDF and emitter shade the hit)
    instance: object = None      # the mi.Shape instance, or None for a top-level mesh
    shape_index: int = 0         # index of the mesh inside its shape group (instances)
    to_world: np.ndarray = None  # 4x4 instance transform (None: identity)

    @property
    def label(self) -> str:
        if self.instance is None:
            return name_of(self.mesh)
        return f"{name_of(self.mesh)} of instance {name_of(self.instance)}"


class _Collect(mi.TraversalCallback):
    """Children of one Mitsuba object as ``(name, object)`` pairs (objects only)."""

    def __init__(self):
        super().__init__()
        self.objects = []

    def put(self, name, value, *rest):
        if isinstance(value, mi.Object):
            self.objects.append((str(name), value))


def name_of(obj) -> str:
    """How errors name a scene element: its id, quoted (XML elements without one get an id
    from their type and file position when loaded by :func:`apit_mitsuba.scenes.load_scene`:
    ``'sphere (scene_xml:12:5)'``); an element made without an id (Python dictionaries,
    ``mi.load_dict`` of one object) is named by its type and, for a shape, its bounding
    box."""
    ident = obj.id() if hasattr(obj, "id") else ""
    if ident:
        return repr(ident)
    what = f"an unnamed {obj.class_name()}"
    if isinstance(obj, mi.Shape):
        try:
            box = obj.bbox()
            lo = ", ".join(f"{float(x):.3g}" for x in box.min)
            hi = ", ".join(f"{float(x):.3g}" for x in box.max)
            what += f" with bounding box ({lo}) to ({hi})"
        except Exception:
            pass
    return what


def children(obj) -> list:
    """``(name, child)`` for every Mitsuba object ``obj`` traverses (shapes, groups, ...)."""
    cb = _Collect()
    obj.traverse(cb)
    return cb.objects


def shape_kind(shape) -> str:
    """``'mesh'``, ``'instance'``, or the ``mi.ShapeType`` name (``'Sphere'``, ...)."""
    if shape.is_mesh():
        return "mesh"
    if shape.class_name() == "Instance":
        return "instance"
    try:
        return mi.ShapeType(shape.shape_type()).name
    except ValueError:
        return shape.class_name()


def group_of(instance, groups: dict):
    """The shape group an instance refers to (Mitsuba names it in the instance's string)."""
    m = re.search(r'name\s*=\s*"([^"]*)"', str(instance))
    if m is None or m.group(1) not in groups:
        raise SceneElementError(
            f"instance {name_of(instance)}: cannot find its shape group among "
            f"{sorted(groups)}")
    return groups[m.group(1)]


def _check_media(shape, label: str):
    for side in ("interior", "exterior"):
        medium = getattr(shape, f"{side}_medium")()
        if medium is not None:
            raise SceneElementError(
                f"shape {label} has an {side} medium {name_of(medium)} "
                f"({medium.class_name()}); apit_whitted renders surfaces in vacuum, without "
                f"participating media")


def _check_shape(shape, label: str):
    kind = shape_kind(shape)
    if kind == "mesh":
        _check_media(shape, label)
        return
    if kind in ANALYTIC:
        raise SceneElementError(
            f"shape {label} is an analytic {kind.lower()}, not a triangle mesh; the A-PIT "
            f"backends intersect "
            f"triangles, so apit_whitted renders triangle meshes only (with every backend, so "
            f"that images compare like with like); tessellate it: the integrator's "
            f"tessellate=1e-3, `apit render ... --tessellate 1e-3`, or "
            f"apit_mitsuba.intersection.tessellate.tessellate_scene(scene, 1e-3)"
            + (f" (its BSDF is {name_of(shape.bsdf())})" if shape.bsdf() is not None else ""))
    raise SceneElementError(
        f"shape {label} is a {kind} ({shape.class_name()}); apit_whitted renders triangle "
        f"meshes (and instances of them) only, and has no tessellation for this type")


def scene_parts(scene: mi.Scene) -> list:
    """Every triangle mesh a ray can hit, as :class:`Part` s (see the module docstring).

    Raises :class:`SceneElementError` for any other shape or a shape with a medium.
    """
    groups = {name: obj for name, obj in children(scene)
              if isinstance(obj, mi.Shape) and obj.class_name().startswith("ShapeGroup")}
    members = {}
    parts = []
    for shape in scene.shapes():
        kind = shape_kind(shape)
        if kind != "instance":
            _check_shape(shape, name_of(shape))
            parts.append(Part(mesh=shape))
            continue
        group = group_of(shape, groups)
        if id(group) not in members:
            inner = [obj for _, obj in children(group) if isinstance(obj, mi.Shape)]
            for s in inner:
                _check_shape(s, f"{name_of(s)} (in shape group {name_of(group)})")
            members[id(group)] = inner
        m = np.asarray(mi.traverse(shape)["to_world"].matrix, np.float64).reshape(4, 4)
        for k, mesh in enumerate(members[id(group)]):
            parts.append(Part(mesh=mesh, instance=shape, shape_index=k, to_world=m))
    return parts


def part_triangles(part: Part) -> tuple[np.ndarray, np.ndarray]:
    """World-space vertices float32 ``(V, 3)`` and faces int64 ``(F, 3)`` of one part."""
    v = np.asarray(part.mesh.vertex_positions_buffer(), dtype=np.float64).reshape(-1, 3)
    f = np.asarray(part.mesh.faces_buffer(), dtype=np.int64).reshape(-1, 3)
    if part.to_world is not None:
        v = v @ part.to_world[:3, :3].T + part.to_world[:3, 3]
    return v.astype(np.float32), f


def registry_id(obj, ptr_type) -> int:
    """Dr.Jit registry id of a Mitsuba object (what a ``ShapePtr`` / ``BSDFPtr`` holds)."""
    return int(np.asarray(dr.reinterpret_array(mi.UInt32, ptr_type([obj]))).ravel()[0])
