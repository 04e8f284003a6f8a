"""Ray-intersection backends behind one small interface.

The integrator asks a backend two questions and never learns which backend answers:

- :meth:`IntersectionBackend.intersect`: closest hit, as a ``mi.PreliminaryIntersection3f``;
  the caller turns it into a full ``SurfaceInteraction3f`` with
  ``pi.compute_surface_interaction(ray)``, so shading code is shared by every backend.
- :meth:`IntersectionBackend.occluded`: any hit in ``[0, ray.maxt)`` (shadow rays).

Backends (:data:`BACKENDS`, :func:`make_backend`):

- ``mitsuba``: the scene's own accelerator (``scene.ray_intersect_preliminary`` /
  ``scene.ray_test``): Embree on LLVM variants, OptiX on CUDA variants.
- ``apit`` and ``abuffer``: the A-PIT structure of :mod:`apit_drjit` (methods ``"pit"`` and
  ``"abuffer"``), built from the scene's triangle meshes.
- ``apit_fast``: this project's exact A-PIT beyond the paper (method ``"fast"``: empty
  tiles leapt over per-tile depth-slice masks, node lists sorted for early exit); the
  fastest structure here (``reports/bench_fast.md``).
- ``bruteforce``: every ray against every triangle (:mod:`.bruteforce`); a reference for tests
  on small scenes, and a proof that a backend is one class here and no shading code.

Conventions: a ray is ``o + t d`` with ``t`` in units of ``d`` (Mitsuba's ``spawn_ray`` /
``spawn_ray_to`` already offset the origin, so ``tmin = 0``); hits count for
``0 < t < ray.maxt``. Barycentrics are Mitsuba's: ``p = (1 - u - v) p0 + u p1 + v p2``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import inspect
import time
from typing import Callable

import numpy as np

import drjit as dr
import mitsuba as mi

from .shapes import SceneElementError, part_triangles, registry_id, scene_parts


class BackendError(RuntimeError):
    """A backend cannot handle this scene (e.g. a shape that is not a triangle mesh)."""


class IntersectionBackend:
    """The interface every backend implements.

    :meth:`prepare` is called by the integrator before each frame is traced (outside any
    symbolic loop); it builds or refreshes whatever the backend needs and must be cheap when
    nothing changed. :meth:`intersect` and :meth:`occluded` are called while the frame's
    kernel is traced and must be Dr.Jit code that can sit inside a symbolic loop.
    """

    #: Name used by :func:`make_backend`, the CLI and reports.
    name = "abstract"

    def prepare(self, scene: mi.Scene, parts: list | None = None, sensor=None) -> None:
        """Build (or rebuild, when the scene's geometry changed) the backend's structure
        from ``parts`` (:func:`.shapes.scene_parts`, which the integrator has already
        computed; default: computed here). ``sensor``: the sensor the frame is rendered
        through (an object or an index into ``scene.sensors()``; None: the scene's first),
        whose position is a structure's default centre."""

    #: Closest-hit rays since the last reset that stopped at a step cap (0 without a cap).
    capped = 0

    #: Set by the integrator's wavefront form: queries run outside any symbolic loop, on
    #: evaluated rays, so a structure may use query forms that evaluate (the ``fast``
    #: walk's lane refill). The loop forms leave it False.
    evaluated_queries = False

    def reset_capped(self) -> None:
        """Start counting capped rays afresh (no-op without a cap)."""

    def intersect(self, scene: mi.Scene, ray: mi.Ray3f, active: mi.Bool,
                  coherent: bool = False) -> mi.PreliminaryIntersection3f:
        """Closest hit of ``ray`` in ``(0, ray.maxt)``; ``valid`` is False on a miss."""
        raise NotImplementedError

    def occluded(self, scene: mi.Scene, ray: mi.Ray3f, active: mi.Bool,
                 light: mi.Emitter | None = None) -> mi.Bool:
        """True where anything is hit in ``(0, ray.maxt)`` (and ``active``). ``light``: the
        emitter the shadow ray goes to, when the caller knows it (the Whitted integrator's
        rays from ``spawn_ray_to`` a delta light's sample: a point, spot or projector
        light's position, a directional light's far point); a backend may answer such rays
        from a structure of that light's own. The answer must not depend on it."""
        raise NotImplementedError

    @property
    def counts_cost(self) -> bool:
        """Whether :meth:`intersect_cost` and :meth:`occluded_cost` count anything on the
        prepared scene (else they report a constant 0)."""
        return False

    def intersect_cost(self, scene: mi.Scene, ray: mi.Ray3f, active: mi.Bool,
                       coherent: bool = False):
        """:meth:`intersect` plus the ray's cost in the paper's complexity measure (Figure 6):
        ``(pi, UInt32 frusta crossed + fragments examined)``. Backends without such
        counters (``mitsuba``, ``bruteforce``) report 0."""
        return self.intersect(scene, ray, active, coherent), mi.UInt32(0)

    def occluded_cost(self, scene: mi.Scene, ray: mi.Ray3f, active: mi.Bool,
                      light: mi.Emitter | None = None):
        """:meth:`occluded` plus its cost, as :meth:`intersect_cost`."""
        return self.occluded(scene, ray, active, light), mi.UInt32(0)

    @property
    def stats(self) -> dict:
        """Structure statistics for reports (empty for backends without a structure)."""
        return {}

    @property
    def build_ms(self) -> float:
        """Wall time of the last structure build in milliseconds (0 without a structure)."""
        return 0.0


# --------------------------------------------------------------------------------------
# mitsuba: Embree (LLVM) / OptiX (CUDA)
# --------------------------------------------------------------------------------------

class MitsubaBackend(IntersectionBackend):
    """The scene's own accelerator; Mitsuba rebuilds it itself when parameters change."""

    name = "mitsuba"

    def intersect(self, scene, ray, active, coherent=False):
        return scene.ray_intersect_preliminary(ray, coherent=coherent, active=active)

    def occluded(self, scene, ray, active, light=None):
        return scene.ray_test(ray, active)


# --------------------------------------------------------------------------------------
# Structures built from the scene's triangles (apit, abuffer, bruteforce)
# --------------------------------------------------------------------------------------

def scene_triangles(scene: mi.Scene, parts: list | None = None) -> dict:
    """World-space triangles of every mesh a ray can hit, concatenated.

    ``parts`` (default :func:`.shapes.scene_parts`) are the top-level meshes and the meshes
    of every instance. Returns a dict with ``vertices`` float32 ``(V, 3)``, ``faces`` int32
    ``(F, 3)`` (indices into the concatenated vertices), ``prim_part`` uint32 ``(F,)`` (index
    of the triangle's part in ``parts``), ``prim_local`` uint32 ``(F,)`` (the triangle's index
    inside its own mesh) and ``parts``.

    Shapes that are not triangle meshes are a :class:`BackendError` naming the shape (see
    :mod:`.shapes`).
    """
    if parts is None:
        try:
            parts = scene_parts(scene)
        except SceneElementError as e:
            raise BackendError(str(e)) from None
    # A repeatable order, whatever order scene.shapes() had in this process (it varies
    # between processes, and the triangle order is the trees' insertion order): by the
    # part's world-space content, then its names.
    tris_of = [part_triangles(p) for p in parts]
    order = sorted(range(len(parts)), key=lambda k: _part_key(parts[k], *tris_of[k]))
    parts = [parts[k] for k in order]
    tris_of = [tris_of[k] for k in order]
    verts, faces, prim_part, prim_local = [], [], [], []
    offset = 0
    for index, (part, (v, f)) in enumerate(zip(parts, tris_of)):
        verts.append(v)
        faces.append(f + offset)
        prim_part.append(np.full(len(f), index, np.uint32))
        prim_local.append(np.arange(len(f), dtype=np.uint32))
        offset += len(v)
    if not faces or offset == 0:
        # No triangle at all (an environment map alone): every ray misses, as in Mitsuba.
        return {"vertices": np.zeros((0, 3), np.float32), "faces": np.zeros((0, 3), np.int32),
                "prim_part": np.zeros(0, np.uint32), "prim_local": np.zeros(0, np.uint32),
                "parts": parts}
    return {
        "vertices": np.concatenate(verts),
        "faces": np.concatenate(faces).astype(np.int32),
        "prim_part": np.concatenate(prim_part),
        "prim_local": np.concatenate(prim_local),
        "parts": parts,
    }


def _part_key(part, v, f) -> tuple:
    """Sort key of a part: a digest of its world-space vertices and faces, then the mesh's
    and the instance's ids (equal geometry under two names keeps a fixed order too)."""
    h = hashlib.sha1(np.ascontiguousarray(v).tobytes())
    h.update(np.ascontiguousarray(f, np.int64).tobytes())
    inst = "" if part.instance is None else str(part.instance.id())
    return (h.hexdigest(), str(part.mesh.id()), inst, part.shape_index)


def sensor_position(scene: mi.Scene, sensor=0) -> np.ndarray:
    """World-space position of a sensor (the default A-PIT cube centre): ``sensor`` is an
    index into ``scene.sensors()`` or a sensor object, which need not belong to the scene
    (``mi.render(scene, sensor=camera)`` renders a scene through any sensor)."""
    if not isinstance(sensor, (int, np.integer)):
        p = sensor.world_transform() @ mi.Point3f(0.0, 0.0, 0.0)
        return np.array(p, dtype=np.float64).reshape(-1)[:3]
    sensors = scene.sensors()
    if not sensors:
        raise BackendError("the scene has no sensor, so the A-PIT centre must be given "
                           "(the integrator's center, or render with mi.render(scene, "
                           "sensor=...))")
    if not 0 <= int(sensor) < len(sensors):
        raise BackendError(f"sensor index {int(sensor)} is out of range: the scene has "
                           f"{len(sensors)} sensor(s)")
    p = sensors[int(sensor)].world_transform() @ mi.Point3f(0.0, 0.0, 0.0)
    return np.array(p, dtype=np.float64).reshape(-1)[:3]


def parallel_direction(scene: mi.Scene, sensor=0, rel: float = 1e-6):
    """The unit direction (float64) of a sensor whose rays are all parallel (an orthographic
    camera), asked of the sensor itself: its ``sample_ray`` at the film's centre and near
    its four corners; None when those directions differ by more than ``rel`` (a perspective
    or thinlens camera), or for a sensor that cannot be asked."""
    if isinstance(sensor, (int, np.integer)):
        sensors = scene.sensors()
        if not 0 <= int(sensor) < len(sensors):
            return None
        sensor = sensors[int(sensor)]
    xy = np.array([[0.5, 0.5], [0.01, 0.01], [0.99, 0.01], [0.01, 0.99], [0.99, 0.99]])
    try:
        ray, _ = sensor.sample_ray(mi.Float(0.0), mi.Float(0.5),
                                   mi.Point2f(*(mi.Float(xy[:, k]) for k in range(2))),
                                   mi.Point2f(0.5, 0.5))
    except Exception:   # (a sensor without rays of its own)
        return None
    d = np.broadcast_to(np.array(ray.d, np.float64).reshape(3, -1).T, (len(xy), 3))
    if not np.isfinite(d).all():
        return None
    d = d / np.linalg.norm(d, axis=1)[:, None]
    if np.abs(d - d[0]).max() > rel:
        return None
    return d[0]


def light_position(emitter: mi.Emitter) -> np.ndarray:
    """World-space position of a delta-position emitter (point, spot, projector), asked of
    the emitter itself: the point its ``sample_direction`` returns."""
    it = dr.zeros(mi.Interaction3f)
    ds, _ = emitter.sample_direction(it, mi.Point2f(0.5, 0.5))
    return np.array(ds.p, dtype=np.float64).reshape(-1)[:3]


def light_toward(emitter: mi.Emitter, scene: mi.Scene) -> np.ndarray:
    """Unit vector (float64) from the scene towards a directional (delta-direction) emitter,
    asked of the emitter itself: the direction its ``sample_direction`` returns at the
    scene's centre (the same at every point)."""
    it = dr.zeros(mi.Interaction3f)
    it.p = scene.bbox().center()
    ds, _ = emitter.sample_direction(it, mi.Point2f(0.5, 0.5))
    d = np.array(ds.d, dtype=np.float64).reshape(-1)[:3]
    return d / np.linalg.norm(d)


def mirror_planes(part, tris, index: int, rel: float = 1e-6,
                  min_share: float = None, tries: int = None) -> list:
    """The planes of the top-level part ``index`` that hold a mirror: ``[(unit normal,
    offset, area)]`` of the planes ``n . p = offset``, largest area first, when the part's
    BSDF reflects only, through delta lobes; else ``[]``.

    One part can hold several mirrors: Mitsuba's loader merges the meshes that share a BSDF
    into one (the paper bunny's two mirror walls are one mesh with an empty id). A plane is
    seeded by the part's largest triangle not yet placed and takes every triangle whose three
    corners lie on it (within ``rel`` of the part's size or its distance from the origin);
    at most ``tries`` (:data:`MIRROR_TRIES`) planes are tried per part, so a tessellated
    curved mirror costs a bounded search, and a plane is kept only when it holds at least
    ``min_share`` (:data:`MIRROR_MIN_SHARE`) of the part's area (a facet of a curved mirror
    is not worth a structure). Degenerate triangles belong to no plane."""
    from apit_mitsuba.integrator.materials import DELTA_TRANSMISSION
    min_share = MIRROR_MIN_SHARE if min_share is None else float(min_share)
    tries = MIRROR_TRIES if tries is None else int(tries)
    if part.instance is not None:
        return []
    bsdf = part.mesh.bsdf()
    flags = int(bsdf.flags()) if bsdf is not None else 0
    BF = mi.BSDFFlags
    if not flags & int(BF.DeltaReflection) or flags & (int(BF.Smooth) | DELTA_TRANSMISSION):
        return []
    f = tris["faces"][tris["prim_part"] == index]
    v = tris["vertices"].astype(np.float64)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(p1 - p0, p2 - p0)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    total = float(area.sum())
    if not len(f) or total <= 0.0:
        return []
    pts = v[np.unique(f)]
    size = float(np.ptp(pts, axis=0).max()) or 1.0
    tol = rel * max(size, float(np.abs(pts).max()))
    left = area > 0.0
    planes = []
    for _ in range(tries):
        if not left.any():
            break
        k = int(np.argmax(np.where(left, area, -1.0)))
        n = cross[k] / np.linalg.norm(cross[k])
        offset = float(n @ p0[k])
        on = left & (np.abs(p0 @ n - offset) <= tol) & (np.abs(p1 @ n - offset) <= tol) & \
            (np.abs(p2 @ n - offset) <= tol)
        on[k] = True
        left &= ~on
        share = float(area[on].sum())
        if share >= min_share * total:
            planes.append((n, offset, share))
    return sorted(planes, key=lambda q: (-q[2], tuple(q[0]), q[1]))


def _light_structure(entries, light):
    """The structure of ``light`` among ``entries`` (``(emitter, where, structure,
    build_ms)`` tuples), or None (also for ``light=None``)."""
    if light is not None:
        for emitter, _, accel, _ in entries:
            if emitter is light or emitter == light:
                return accel
    return None


def _through(o, d, point):
    """The rays whose line passes through ``point`` within 1e-3 rad, leaving it
    (:data:`ROUTE_SIN2`): those routed to a mirror image centred there."""
    q = o - point
    along = dr.dot(q, d)
    qq = dr.squared_norm(q) * dr.squared_norm(d)
    return (along > 0) & (qq - dr.square(along) <= ROUTE_SIN2 * qq)


def _merge_hits(parts):
    """One :class:`apit_drjit.accel.Hits` from ``[(mask, hits), ..., (_, base)]``: ``base``
    where no earlier mask holds, else the hits of the mask that holds (the masks disjoint:
    the routed queries of :meth:`StructureBackend._routed`, each lane answered by the
    structure it was routed to, or :meth:`StructureBackend._imaged`'s)."""
    if len(parts) == 1:
        return parts[0][1]
    from apit_drjit.accel import Hits
    mask0, base = parts[-1]
    out = Hits(base.t, base.prim, base.u, base.v, base.capped, dict(base.counters))
    for mask, h in parts[:-1]:
        out.t = dr.select(mask, h.t, out.t)
        out.prim = dr.select(mask, h.prim, out.prim)
        out.u = dr.select(mask, h.u, out.u)
        out.v = dr.select(mask, h.v, out.v)
        out.capped = dr.select(mask, h.capped, out.capped)
        for k in out.counters:
            out.counters[k] = dr.select(mask, h.counters[k], out.counters[k])
    return out


def geometry_key(scene: mi.Scene) -> tuple:
    """Identifies the scene's current geometry without reading it.

    Mitsuba replaces a mesh's vertex / face buffers with new Dr.Jit variables when its
    parameters are updated (``params.update()``), so the tuple of the buffers' variable
    indices changes exactly when a rebuild is needed. The backend keeps references to the
    buffers it built from, so their indices cannot be reused by other variables meanwhile.
    """
    key = []
    for shape in scene.shapes():
        if shape.is_mesh():
            vb, fb = shape.vertex_positions_buffer(), shape.faces_buffer()
            key.append((vb.index, dr.width(vb), fb.index, dr.width(fb)))
        else:
            # Instances: their transform may change; the group's meshes are read again.
            key.append((shape.class_name(), id(shape), str(shape)))
    return tuple(key)


def _core_build(method: str, fast_options: dict | None = None, **options) -> Callable:
    """``build_fn`` of :class:`StructureBackend` for ``apit_drjit.build(..., method,
    **options)``; ``fast_options``: ``FastOptions`` arguments (``method="fast"``)."""
    def build(vertices, faces, center, resolution, max_bytes=None):
        import apit_drjit
        from apit_drjit.accel import FastOptions

        kw = dict(options)
        if fast_options is not None:
            kw["fast"] = FastOptions(**fast_options)
        if max_bytes is not None:
            kw["max_bytes"] = int(max_bytes)
        return apit_drjit.build(vertices, faces, center, resolution=resolution, method=method,
                                **kw)

    return build


def _build_within(build_fn, vertices, faces, center, resolution, max_bytes):
    """``build_fn(vertices, faces, center, resolution)``, given ``max_bytes`` as well when it
    takes that keyword (:func:`_core_build`'s do; a caller's own may not)."""
    try:
        takes = "max_bytes" in inspect.signature(build_fn).parameters
    except (TypeError, ValueError):
        takes = False
    if takes:
        return build_fn(vertices, faces, center, resolution, max_bytes=max_bytes)
    return build_fn(vertices, faces, center, resolution)


def _bytes_of(accel) -> int:
    """The bytes a structure reports (its ``stats["bytes"]``; 0 when it reports none)."""
    return int((getattr(accel, "stats", None) or {}).get("bytes", 0))


#: The "structure" of a scene without triangles (an environment map alone): no build, every
#: ray misses and no shadow ray is blocked, as with Mitsuba's own (empty) accelerator.
_NO_GEOMETRY = object()


def _rays(ray: mi.Ray3f, active):
    """``(origins, directions, tmax, active)`` of ``ray``, all as wide as the widest.

    Sensors may give one value for all rays (an orthographic camera's direction, a
    perspective camera's ``maxt``: Dr.Jit width 1); the core wants one entry per ray. Widened
    by ``dr.select``, which keeps the sign of a zero component (``x + 0`` would turn
    ``-0`` into ``+0`` and flip ``1 / d``). Inactive lanes get ``tmax = 0``, an empty
    interval: the walk stops before its first frustum.
    """
    active = mi.Bool(active)
    width = max(dr.width(ray.o), dr.width(ray.d), dr.width(ray.maxt), dr.width(active))
    full = dr.full(mi.Bool, True, width)
    o = dr.select(full, ray.o, ray.o)
    d = dr.select(full, ray.d, ray.d)
    return o, d, dr.select(active & full, ray.maxt, 0.0), active


def _misses(width: int) -> mi.PreliminaryIntersection3f:
    """``width`` preliminary intersections that hit nothing."""
    pi = dr.zeros(mi.PreliminaryIntersection3f, width)
    pi.t = dr.full(mi.Float, dr.inf, width)
    return pi


class StructureBackend(IntersectionBackend):
    """A backend whose structure is built from the scene's world-space triangles.

    ``build_fn(vertices, faces, center, resolution)`` returns an object with the
    :mod:`apit_drjit` accelerator contract: ``intersect(origins, directions, tmax)`` giving
    ``.t`` (inf on a miss), ``.prim`` (Int32 global triangle index, -1 on a miss), ``.u``,
    ``.v``; ``occluded(origins, directions, tmax)`` giving a Bool; and a ``stats`` dict.

    The structure is built once per scene on the first :meth:`prepare` and reused for every
    later frame; it is rebuilt when :func:`geometry_key` changes (the meshes were edited)
    or when the centre or the scene object changes.
    """

    def __init__(self, name: str, build_fn: Callable, resolution: int = 128,
                 center=None, light_resolution: int | None = None,
                 mirror_centres: bool = False, parallel_resolution: int | None = None,
                 light_build_fn: Callable | None = None, camera_buffer: bool = True):
        self.name = name
        #: Build a structure around the observer's mirror image in each planar mirror (a
        #: plane of a mesh whose BSDF only reflects, deltas only: :func:`mirror_planes`, at
        #: most :data:`MAX_MIRROR_IMAGES`): the first reflection of a camera ray in it
        #: passes through that point, so it takes the direct path there. Closest-hit rays
        #: are routed to it by their line (see :meth:`intersect`).
        self.mirror_centres = bool(mirror_centres)
        self._mirrors = []  # [(centre, accel, build_ms, centre as opaque Point3f)]
        #: Pixels per cube-face side of the structures centred on the scene's delta-position
        #: lights (point, spot, projector); None: no light-centred structures, every shadow
        #: ray goes to the observer's.
        self.light_resolution = None if light_resolution is None else int(light_resolution)
        self._lights = []   # [(emitter, position, accel, build_ms)]
        #: Builds those structures (as ``build_fn``; default ``build_fn`` itself): they
        #: answer any-hit rays only, so ``apit_fast``'s leaves out what serves closest-hit
        #: rays alone (:data:`LIGHT_FAST`).
        self._light_build_fn = build_fn if light_build_fn is None else light_build_fn
        #: Cells per side of the parallel light buffer (:mod:`apit_drjit.parallel`) built for
        #: each directional light ("auto": :func:`apit_drjit.parallel.suggested_resolution` of
        #: the scene's triangle count); None: none, those shadow rays go to the observer's.
        self.parallel_resolution = (parallel_resolution if parallel_resolution in (None, "auto")
                                    else int(parallel_resolution))
        self._parallel = []  # [(emitter, toward, ParallelAccel, build_ms)]
        #: With :attr:`parallel_resolution` set, a sensor whose rays are all parallel (an
        #: orthographic camera: :func:`parallel_direction`) gets a parallel buffer towards
        #: it, which answers its camera rays (the integrator's coherent closest-hit rays)
        #: from one or two cells each; rays it does not take go to the observer's structure.
        self._camera_par = None  # (toward, ParallelAccel, build_ms)
        #: Build that buffer (off only to measure what it buys: experiments/bench_ortho.py).
        self.camera_buffer = bool(camera_buffer)
        self._camera_dir_key, self._camera_dir = None, None
        self._build_fn = build_fn
        #: Bytes that all of this backend's structures together may take (default
        #: :func:`apit_drjit.accel.default_max_bytes`): the observer's gets all of it; each
        #: light's, directional light's and mirror image's only what is left, and is left out
        #: (its rays traced in the observer's structure, as exact) when it would not fit or
        #: when :data:`MAX_LIGHT_STRUCTURES` / :data:`MAX_MIRROR_IMAGES` are reached.
        self.max_bytes = None
        self._skipped = []  # [{"kind", "at", "reason"}] of the extra structures left out
        self.resolution = int(resolution)
        self.center = None if center is None else np.asarray(center, np.float64).reshape(3)
        self._accel = None
        self._key = None
        self._kept = None   # buffers the structure was built from (see geometry_key)
        self._build_ms = 0.0
        self.builds = 0     # how many times a structure was built (tests check reuse)

    # --- Build --------------------------------------------------------------------

    def prepare(self, scene, parts: list | None = None, sensor=None):
        """Build the structure from ``parts`` (default: :func:`.shapes.scene_parts`), or keep
        the one built for the same geometry and centre (see
        :meth:`IntersectionBackend.prepare` for ``sensor``)."""
        # The default centre is the sensor the frame is rendered through: a camera that
        # moved, or another sensor, gets a structure around its position (the old one would
        # still be exact, only slower).
        center = (self.center if self.center is not None
                  else sensor_position(scene, 0 if sensor is None else sensor))
        camera_dir = self._camera_direction(scene, 0 if sensor is None else sensor, center)
        key = (id(scene), geometry_key(scene), tuple(float(x) for x in center),
               self._light_key(scene),
               None if camera_dir is None else tuple(float(x) for x in camera_dir))
        if self._accel is not None and key == self._key:
            return
        tris = scene_triangles(scene, parts)
        t0 = time.perf_counter()
        if len(tris["faces"]):
            accel = _build_within(self._build_fn, tris["vertices"], tris["faces"], center,
                                  self.resolution, self._total_budget())
        else:
            accel = _NO_GEOMETRY
        dr.eval()
        dr.sync_thread()
        self._build_ms = (time.perf_counter() - t0) * 1e3
        self._accel = accel
        self._camera_par = None     # (rebuilt below, after the lights: see _budget)
        self._counted = hasattr(accel, "occluded_counted")
        parts = tris["parts"] or []
        # Per triangle (global index), what Mitsuba's preliminary intersection names, as an
        # Embree hit reports it: its index in its mesh, the mesh's index (inside its shape
        # group for an instance), and the registry ids of the mesh that shades the hit and of
        # its instance (0: a top-level mesh). One record of 4 UInt32 per triangle, read by
        # one packet gather per hit (:meth:`_preliminary`) instead of five scattered gathers
        # from five tables: the same answers; camera rays followed by
        # ``compute_surface_interaction`` ran at the same speed either way (2026-12-19,
        # Intel Xeon, AVX-512, 512^2 rays of the default and Armadillo scenes, interleaved
        # kernel times: 13.37 -> 13.00 and 18.31 -> 18.47 ms).
        shape_id = np.array([registry_id(p.mesh, mi.ShapePtr) for p in parts], np.uint32)
        inst_id = np.array([0 if p.instance is None else registry_id(p.instance, mi.ShapePtr)
                            for p in parts], np.uint32)
        index_of = {id(s): k for k, s in enumerate(scene.shapes())}
        part_index = np.array([index_of.get(id(p.mesh), 0) if p.instance is None
                               else p.shape_index for p in parts], np.uint32)
        pp = np.asarray(tris["prim_part"], np.int64)
        rec = np.zeros((len(pp), 4), np.uint32)
        if len(pp):
            rec[:, 0] = np.asarray(tris["prim_local"], np.uint32)
            rec[:, 1], rec[:, 2], rec[:, 3] = part_index[pp], shape_id[pp], inst_id[pp]
        self._prim_record = mi.UInt32(rec.ravel())
        self._triangles = len(tris["faces"])
        self._instances = sum(p.instance is not None for p in parts)
        self._center_used = np.asarray(center, np.float64)
        # The lights' structures do not depend on the observer: a camera that moved keeps them.
        # (what depends on the observer is decided again below)
        self._skipped = [s for s in self._skipped
                         if s["kind"] not in ("mirror image", "orthographic camera")]
        if accel is _NO_GEOMETRY:
            self._lights, self._mirrors, self._parallel = [], [], []
        elif self._key is None or self._key[:2] != key[:2] or self._key[3] != key[3]:
            self._build_lights(scene, tris)
        else:
            self._lights = [(e, p, a, 0.0) for e, p, a, _ in self._lights]
            self._parallel = [(e, w, a, 0.0) for e, w, a, _ in self._parallel]
        if accel is not _NO_GEOMETRY:
            self._build_mirrors(tris, center)
            self._build_camera_buffer(tris, camera_dir)
        self._key = key
        self._kept = [(p.mesh.vertex_positions_buffer(), p.mesh.faces_buffer()) for p in parts]
        self.builds += 1
        self.reset_capped()

    def _build_lights(self, scene, tris):
        """One structure centred on each delta-position light (point, spot, projector), for
        the shadow rays that go to it: they start at a surface and aim at the centre, so they
        take the ``fast`` walk's direct path (one pixel, its fragments by depth). Built only
        when :attr:`light_resolution` is set and the scene has such lights."""
        self._lights, self._mirrors, self._skipped = [], [], []  # (mirrors: rebuilt next)
        self._build_parallel(scene, tris)
        if self.light_resolution is None:
            return
        # By position, never by the scene's emitter order (not repeatable between processes).
        lights = sorted(((tuple(light_position(e)), k, e) for k, e in enumerate(scene.emitters())
                         if mi.has_flag(e.flags(), mi.EmitterFlags.DeltaPosition)),
                        key=lambda q: q[:2])
        for position, _, emitter in lights:
            position = np.asarray(position, np.float64)
            built = len(self._lights) + len(self._parallel)
            if built >= MAX_LIGHT_STRUCTURES:
                self._skip("light", position, f"more than MAX_LIGHT_STRUCTURES = "
                           f"{MAX_LIGHT_STRUCTURES} lights with a structure of their own")
                continue
            t0 = time.perf_counter()
            accel = self._extra(lambda left: _build_within(
                self._light_build_fn, tris["vertices"], tris["faces"], position,
                self.light_resolution, left), "light", position)
            if accel is not None:
                self._lights.append((emitter, position, accel,
                                     (time.perf_counter() - t0) * 1e3))

    def _total_budget(self) -> int:
        """:attr:`max_bytes`, or its default."""
        from apit_drjit.accel import default_max_bytes
        return default_max_bytes() if self.max_bytes is None else int(self.max_bytes)

    def _budget(self) -> int:
        """The bytes left for another structure (see :attr:`max_bytes`)."""
        total = self._total_budget()
        used = _bytes_of(self._accel) + \
            sum(_bytes_of(a) for _, _, a, _ in self._lights) + \
            sum(_bytes_of(a) for _, _, a, _ in self._parallel) + \
            sum(_bytes_of(m[1]) for m in self._mirrors) + \
            (_bytes_of(self._camera_par[1]) if self._camera_par is not None else 0)
        return max(total - used, 0)

    def _skip(self, kind: str, at, reason: str):
        """Leave out an extra structure: recorded in ``stats["skipped_structures"]`` and said
        once in Mitsuba's log; its rays are traced in the observer's structure."""
        at = [float(x) for x in np.asarray(at, np.float64).reshape(-1)]
        self._skipped.append({"kind": kind, "at": at, "reason": reason})
        mi.Log(mi.LogLevel.Warn, f"backend {self.name!r}: no structure of its own for the "
               f"{kind} at {at} ({reason}); its rays are traced in the observer's structure "
               f"(the same answers, more time)")

    def _extra(self, build, kind: str, at):
        """``build(bytes left)`` for an extra structure, or None (and :meth:`_skip`) when it
        would not fit in what :attr:`max_bytes` leaves."""
        from apit_drjit.accel import BudgetError
        from apit_drjit.parallel import ParallelBudgetError
        left = self._budget()
        try:
            accel = build(left)
            dr.eval()
            dr.sync_thread()
        except (BudgetError, ParallelBudgetError) as e:
            self._skip(kind, at, f"it would not fit in the {left:,} bytes that max_bytes "
                       f"leaves: {str(e).splitlines()[0]}")
            return None
        if _bytes_of(accel) > left:
            self._skip(kind, at, f"it took {_bytes_of(accel):,} bytes, more than the {left:,} "
                       f"that max_bytes leaves")
            return None
        return accel

    def _build_parallel(self, scene, tris):
        """One parallel light buffer (:func:`apit_drjit.parallel.build_parallel`) per
        directional light, for the shadow rays that go to it: all parallel, each answered
        from the lists of the at most 2 x 2 cells it crosses. Built only when :attr:`parallel_resolution` is set and the
        scene has such lights."""
        from apit_drjit.parallel import build_parallel
        self._parallel = []
        if self.parallel_resolution is None:
            return
        res = self._parallel_cells(tris)
        lights = sorted(((tuple(light_toward(e, scene)), k, e) for k, e in enumerate(scene.emitters())
                         if mi.has_flag(e.flags(), mi.EmitterFlags.DeltaDirection)),
                        key=lambda q: q[:2])
        for toward, _, emitter in lights:
            toward = np.asarray(toward, np.float64)
            if len(self._parallel) >= MAX_LIGHT_STRUCTURES:
                self._skip("directional light", toward, f"more than MAX_LIGHT_STRUCTURES = "
                           f"{MAX_LIGHT_STRUCTURES} lights with a structure of their own")
                continue
            t0 = time.perf_counter()
            accel = self._extra(lambda left: build_parallel(
                tris["vertices"], tris["faces"], toward, res, max_bytes=left),
                "directional light", toward)
            if accel is not None:
                self._parallel.append((emitter, toward, accel, (time.perf_counter() - t0) * 1e3))

    def _build_mirrors(self, tris, center):
        """One structure around the observer's image in each planar mirror (see
        :attr:`mirror_centres`)."""
        self._mirrors = []
        if not self.mirror_centres:
            return
        c = np.asarray(center, np.float64)
        scale = max(float(np.abs(tris["vertices"]).max(initial=0.0)), float(np.abs(c).max()), 1.0)
        found = [q for k in range(len(tris["parts"]))
                 for q in mirror_planes(tris["parts"][k], tris, k)]
        # The largest first, ties by the plane itself: never by the scene's shape order,
        # which varies between processes.
        found.sort(key=lambda q: (-q[2], tuple(q[0]), q[1]))
        images = []
        for n, offset, _ in found:
            image = c - 2.0 * (float(n @ c) - offset) * n
            # Two mirrors in one plane share the image; an observer on the plane is its own.
            if np.linalg.norm(image - c) <= 1e-6 * scale or any(
                    np.linalg.norm(image - im) <= 1e-6 * scale for im in images):
                continue
            if len(images) == MAX_MIRROR_IMAGES:
                self._skip("mirror image", image, f"more than MAX_MIRROR_IMAGES = "
                           f"{MAX_MIRROR_IMAGES} mirror planes")
                continue
            images.append(image)
            t0 = time.perf_counter()
            accel = self._extra(lambda left: _build_within(
                self._build_fn, tris["vertices"], tris["faces"], image, self.resolution, left),
                "mirror image", image)
            if accel is None:
                continue
            # Opaque: a literal would compile a new render kernel for every camera position.
            image_o = mi.Point3f(*(dr.opaque(mi.Float, float(x)) for x in image))
            self._mirrors.append((image, accel, (time.perf_counter() - t0) * 1e3, image_o))

    def _camera_direction(self, scene, sensor, center):
        """:func:`parallel_direction` of ``sensor``, asked once per scene, sensor and centre
        (a frame's :meth:`prepare` would otherwise launch a kernel and read it back, ~1 ms).
        A sensor that only turned keeps its buffer: its rays, no longer along it, are then
        not taken and go to the observer's structure (the same answers)."""
        if self.parallel_resolution is None or not self.camera_buffer:
            return None
        key = (id(scene), sensor if isinstance(sensor, (int, np.integer)) else id(sensor),
               tuple(float(x) for x in center))
        if self._camera_dir_key != key:
            self._camera_dir_key, self._camera_dir = key, parallel_direction(scene, sensor)
        return self._camera_dir

    def _parallel_cells(self, tris) -> int:
        """Cells per side of a parallel buffer (:attr:`parallel_resolution`, "auto": from
        the scene's triangle count)."""
        from apit_drjit.parallel import suggested_resolution
        return (suggested_resolution(len(tris["faces"])) if self.parallel_resolution == "auto"
                else int(self.parallel_resolution))

    def _build_camera_buffer(self, tris, camera_dir):
        """The parallel buffer of an orthographic sensor's rays (see :attr:`_camera_par`)."""
        if camera_dir is None:
            return
        from apit_drjit.parallel import build_parallel
        res = self._parallel_cells(tris)
        toward = -np.asarray(camera_dir, np.float64)
        t0 = time.perf_counter()
        accel = self._extra(lambda left: build_parallel(
            tris["vertices"], tris["faces"], toward, res, max_bytes=left),
            "orthographic camera", toward)
        if accel is not None:
            self._camera_par = (toward, accel, (time.perf_counter() - t0) * 1e3)

    def _routed(self, o, d, tmax, query, observer=None):
        """``query(accel, tmax)`` for every structure, each on the rays routed to it: rays whose
        line passes through a mirror image of the observer (within 1e-3 rad, leaving it) go to
        that image's structure, the others (and the lanes ``observer``, camera rays) to the
        observer's. The answer does not depend on the routing (every structure is exact for
        every ray), only its cost does. (Closest hits in the loop forms take :meth:`_imaged`.)"""
        if not self._mirrors:
            return [(None, query(self._accel, tmax))]
        images, rest = self._routes(o, d, dr.width(tmax), observer)
        out = [(mine, query(accel, dr.select(mine, tmax, 0.0))) for accel, mine in images]
        out.append((rest, query(self._accel, dr.select(rest, tmax, 0.0))))
        return out

    def _routes(self, o, d, width: int, observer=None):
        """``([(accel, mine), ...], rest)``: each mirror image's structure with the rays
        routed to it (their line through the image, :func:`_through`; a ray goes to the first
        image it passes through; never the lanes ``observer``), and the rays left to the
        observer's structure (``observer`` included)."""
        rest = dr.full(mi.Bool, True, width)
        if observer is not None:
            rest = rest & ~observer
        images = []
        for _, accel, _, image_o in self._mirrors:
            mine = rest & _through(o, d, image_o)
            rest &= ~mine
            images.append((accel, mine))
        return images, rest if observer is None else rest | observer

    def _for_light(self, light):
        """The structure that answers shadow rays to ``light`` (its own, else the observer's)."""
        return _light_structure(self._lights, light) or self._accel

    def _handed_on(self, o, d, tmax, rest, occ):
        """``occ``, or'ed with the observer's answer on the lanes ``rest`` (the rays a light
        buffer did not take), in a branch that SIMD packets without such a lane skip (in
        the loop forms; a wavefront query evaluates it as Dr.Jit evaluates branches).
        The taken lanes of a packet that runs it trace with ``tmax = 0`` (no work)."""
        def walk(occ):
            tm = dr.select(rest, tmax, 0.0)
            return (occ | mi.Bool(self._accel.occluded(o, d, tm)),)
        (occ,) = dr.if_stmt(args=(mi.Bool(occ),), cond=rest, true_fn=walk,
                            false_fn=lambda occ: (occ,))
        return occ

    def _parallel_for(self, light):
        """The parallel light buffer of the directional ``light``, or None."""
        return _light_structure(self._parallel, light)

    def _light_key(self, scene) -> tuple:
        """The delta-position lights' positions and the directional lights' directions (a
        light that moved or turned gets a new structure)."""
        pos = () if self.light_resolution is None else tuple(
            tuple(float(x) for x in light_position(e)) for e in scene.emitters()
            if mi.has_flag(e.flags(), mi.EmitterFlags.DeltaPosition))
        par = () if self.parallel_resolution is None else tuple(
            tuple(float(x) for x in light_toward(e, scene)) for e in scene.emitters()
            if mi.has_flag(e.flags(), mi.EmitterFlags.DeltaDirection))
        return pos + par

    def _require(self):
        if self._accel is None:
            raise BackendError(f"backend {self.name!r}: prepare(scene) was not called")

    # --- Capped rays ----------------------------------------------------------------

    def reset_capped(self):
        """Zero the count of rays that reached the walk's frustum-step cap. The counter is
        an evaluated array, never a literal: a frozen frame (:mod:`..integrator.frozen`)
        takes it as an input, and a literal that became evaluated would record the frame
        again."""
        self._capped = dr.opaque(mi.UInt32, 0, 1)

    @property
    def capped(self) -> int:
        """Closest-hit rays traced since :meth:`reset_capped` that stopped at the walk's
        frustum-step cap (``apit_drjit`` flags them ``Hits.capped``): their answer may be a
        miss or a farther hit than the true one. Should be 0."""
        return int(self._capped[0])

    def _count_capped(self, hits, active):
        flag = getattr(hits, "capped", None)
        if flag is None:
            return
        dr.scatter_add(self._capped, mi.UInt32(1), mi.UInt32(0), active & mi.Bool(flag))

    # --- Queries ------------------------------------------------------------------

    def _query_kw(self, coherent: bool = False) -> dict:
        """Extra query arguments: lane refill for the ``fast`` walk where queries are
        evaluated (:attr:`evaluated_queries`), except for coherent rays (camera rays: their
        packets are full already and refill measured 0.64-1.24x there, 2026-12-16)."""
        if (self.evaluated_queries and not coherent
                and getattr(self._accel, "method", None) == "fast"):
            return {"refill": True}
        return {}

    def intersect(self, scene, ray, active, coherent=False):
        self._require()
        o, d, tmax, active = _rays(ray, active)
        if self._accel is _NO_GEOMETRY:
            return _misses(dr.width(tmax))
        return self._preliminary(scene, self._closest(o, d, tmax, coherent), active)

    def _closest(self, o, d, tmax, coherent, **kw):
        """The structures' closest hits of the rays, each routed (:meth:`_routed`) but
        coherent ones: those are the camera's, which pass through the observer, not an
        image. ``coherent``: a Python bool for the whole query, or a mask of the camera's
        rays among others (the bounce loop's first iteration, :meth:`WhittedIntegrator.
        _bounces`). ``kw``: further arguments of ``Accel.intersect`` (``counters``)."""
        if not isinstance(coherent, bool):
            camera = mi.Bool(coherent)
            kw.update(self._query_kw(False))

            def routed(tm):
                return self._routed_hits(o, d, tm, kw, camera)
            if self._camera_par is not None and not kw.get("counters"):
                return self._camera_hits(o, d, tmax, routed, camera)
            return routed(tmax)
        kw.update(self._query_kw(coherent))
        if coherent and self._camera_par is not None and not kw.get("counters"):
            return self._camera_hits(o, d, tmax, lambda tm: self._accel.intersect(o, d, tm, **kw))
        if coherent:
            return self._accel.intersect(o, d, tmax, **kw)
        return self._routed_hits(o, d, tmax, kw)

    def _routed_hits(self, o, d, tmax, kw, observer=None):
        """The routed closest hits (:meth:`_routed`, the lanes ``observer`` kept with the
        observer's structure): by :meth:`_imaged` where :meth:`_images_share_walk`, else
        each structure's own query, merged."""
        if self._images_share_walk(kw):
            return self._imaged(o, d, tmax, kw, observer)
        return _merge_hits(self._routed(o, d, tmax, lambda a, tm: a.intersect(o, d, tm, **kw),
                                        observer))

    def _images_share_walk(self, kw) -> bool:
        """Whether closest hits routed to mirror images take :meth:`_imaged` (each image's
        direct path in a branch, the rest walked by the observer's structure): in the loop
        forms, for queries without counters, when every image's structure has a direct path
        (``fast``). Measured 2026-12-20 (Intel Xeon, Armadillo 512^2, N = 128, frame
        kernels, old / new integrator interleaved in one process, medians of 9): with the
        camera's rays in the bounce loop, the image's whole query unbranched cost 65.6 ms
        against 62.0 before, branched 61.6 against 61.6."""
        return (bool(self._mirrors) and not kw.get("counters") and not self.evaluated_queries
                and all(hasattr(m[1], "intersect_direct") for m in self._mirrors))

    def _imaged(self, o, d, tmax, kw, observer=None):
        """Closest hits with mirror images (:meth:`_images_share_walk`): the rays routed to an image
        (as :meth:`_routed`; never the lanes ``observer``) are answered by its structure's
        direct path alone, in a branch that SIMD packets without such a ray skip
        (:meth:`apit_drjit.accel.FastAccel.intersect_direct`); those it leaves unfinished
        join the observer's walk with their hit so far as ``tmax``, so a frame traces one
        walk for all of them instead of one per image. Exact: the observer's structure finds
        the closest hit below that bound, and where it finds none the image's hit stands."""
        from apit_drjit.accel import Hits
        w = dr.width(tmax)
        images, rest = self._routes(o, d, w, observer)
        parts, tm_obs, walked = [], mi.Float(tmax), dr.zeros(mi.Bool, w)
        for accel, mine in images:
            def direct(t, prim, u, v, left, accel=accel, mine=mine):
                h, left = accel.intersect_direct(o, d, dr.select(mine, tmax, 0.0))
                return mi.Float(h.t), mi.Int32(h.prim), mi.Float(h.u), mi.Float(h.v), mi.Bool(left)

            t, prim, u, v, left = dr.if_stmt(
                args=(dr.zeros(mi.Float, w), dr.full(mi.Int32, -1, w), dr.zeros(mi.Float, w),
                      dr.zeros(mi.Float, w), dr.zeros(mi.Bool, w)),
                cond=mine, true_fn=direct, false_fn=lambda *a: a)
            left = mine & left
            parts.append((mine, left, Hits(t, prim, u, v, dr.zeros(mi.Bool, w))))
            tm_obs = dr.select(left & (prim >= 0), t, tm_obs)
            walked |= left
        out = self._accel.intersect(o, d, dr.select(rest | walked, tm_obs, 0.0), **kw)
        # an image's answer stands where the observer's walk found nothing nearer
        return _merge_hits([(mine & ~(left & (out.prim >= 0)), h) for mine, left, h in parts]
                           + [(rest | walked, out)])

    def _camera_hits(self, o, d, tmax, others, camera=None):
        """An orthographic camera's rays (all of them, or the lanes ``camera``): the camera
        buffer's closest hits where it takes the ray; the others traced by ``others(tmax)``
        (the observer's structure, or the routed structures) in a branch that SIMD packets
        without such a lane skip (as :meth:`_handed_on`)."""
        from apit_drjit.accel import Hits
        tm_c = tmax if camera is None else dr.select(camera, tmax, 0.0)
        taken, t, prim, u, v, _ = self._camera_par[1].intersect(o, d, tm_c)
        rest = ~taken if camera is None else ~(taken & camera)

        def walk(t, prim, u, v, capped):
            h = others(dr.select(rest, tmax, 0.0))
            return mi.Float(h.t), mi.Int32(h.prim), mi.Float(h.u), mi.Float(h.v), mi.Bool(h.capped)

        out = dr.if_stmt(args=(mi.Float(t), mi.Int32(prim), mi.Float(u), mi.Float(v),
                               dr.zeros(mi.Bool, dr.width(t))),
                         cond=rest, true_fn=walk, false_fn=lambda *a: a)
        return Hits(*out)

    @property
    def counts_cost(self) -> bool:
        return bool(getattr(self, "_counted", False))

    def intersect_cost(self, scene, ray, active, coherent=False):
        self._require()
        if not self._counted:
            return super().intersect_cost(scene, ray, active, coherent)
        o, d, tmax, active = _rays(ray, active)
        if self._accel is _NO_GEOMETRY:
            return _misses(dr.width(tmax)), mi.UInt32(0)
        hits = self._closest(o, d, tmax, coherent, counters=True)
        cost = mi.UInt32(hits.counters["frusta"]) + mi.UInt32(hits.counters["fragments"])
        return self._preliminary(scene, hits, active), dr.select(active, cost, 0)

    def _preliminary(self, scene, hits, active):
        """The structure's hits as Mitsuba's ``PreliminaryIntersection3f`` (instance hits
        as Embree reports them: the instance, the mesh's index in its group)."""
        self._count_capped(hits, active)
        prim = mi.Int32(hits.prim)
        valid = active & (prim >= 0) & dr.isfinite(mi.Float(hits.t))
        gprim = mi.UInt32(dr.select(valid, prim, 0))
        rec = dr.gather(mi.Array4u, self._prim_record, gprim, valid)
        pi = dr.zeros(mi.PreliminaryIntersection3f)
        pi.valid = valid
        pi.t = dr.select(valid, mi.Float(hits.t), dr.inf)
        pi.prim_uv = mi.Point2f(dr.select(valid, mi.Float(hits.u), 0.0),
                                dr.select(valid, mi.Float(hits.v), 0.0))
        pi.prim_index = rec[0]
        pi.shape_index = rec[1]
        pi.shape = dr.reinterpret_array(mi.ShapePtr, rec[2])
        pi.instance = dr.reinterpret_array(mi.ShapePtr, rec[3])
        return pi

    def occluded(self, scene, ray, active, light=None):
        self._require()
        o, d, tmax, active = _rays(ray, active)
        if self._accel is _NO_GEOMETRY:
            return mi.Bool(False)
        par = self._parallel_for(light)
        if par is not None:
            # The light buffer answers the rays it takes; the others (not parallel enough,
            # outside its grid) go to the observer's structure, the taken ones with tmax 0
            # (no work there).
            taken, occ = par.occluded(o, d, tmax)
            return active & self._handed_on(o, d, tmax, active & ~taken, occ)
        accel = self._for_light(light)
        return active & mi.Bool(accel.occluded(o, d, tmax, **self._query_kw()))

    def occluded_cost(self, scene, ray, active, light=None):
        self._require()
        if not self._counted:
            return super().occluded_cost(scene, ray, active, light)
        o, d, tmax, active = _rays(ray, active)
        if self._accel is _NO_GEOMETRY:
            return mi.Bool(False), mi.UInt32(0)
        par = self._parallel_for(light)
        if par is not None:
            taken, occ_p, cnt_p = par.occluded_counted(o, d, tmax)
            occ, cnt = self._accel.occluded_counted(o, d, dr.select(taken, 0.0, tmax),
                                                    **self._query_kw())
            cost = dr.select(taken, mi.UInt32(1) + mi.UInt32(cnt_p["fragments"]),
                             mi.UInt32(cnt["frusta"]) + mi.UInt32(cnt["fragments"]))
            return active & (occ_p | (~taken & mi.Bool(occ))), dr.select(active, cost, 0)
        accel = self._for_light(light)
        occ, cnt = accel.occluded_counted(o, d, tmax, **self._query_kw())
        cost = mi.UInt32(cnt["frusta"]) + mi.UInt32(cnt["fragments"])
        return active & mi.Bool(occ), dr.select(active, cost, 0)

    # --- Reporting ----------------------------------------------------------------

    @property
    def build_ms(self):
        """The last build: the observer's structure, every light's and every mirror image's."""
        return (self._build_ms + sum(b for *_, b in self._lights)
                + sum(b for *_, b in self._parallel) + sum(m[2] for m in self._mirrors)
                + (self._camera_par[2] if self._camera_par is not None else 0.0))

    @property
    def stats(self):
        if self._accel is None:
            return {}
        if self._accel is _NO_GEOMETRY:
            return {"triangles": 0, "instanced_meshes": 0, "resolution": self.resolution,
                    "builds": self.builds}
        out = {"triangles": int(self._triangles), "instanced_meshes": int(self._instances),
               "resolution": self.resolution,
               "center": [float(c) for c in self._center_used], "builds": self.builds}
        out.update(_plain(getattr(self._accel, "stats", {}) or {}))
        if self._lights:
            out["observer_build_ms"] = float(self._build_ms)
            out["lights"] = [{"light": emitter.class_name(), "position": [float(x) for x in p],
                              "resolution": self.light_resolution, "build_ms": float(b),
                              "fragments": int(accel.stats.get("fragments", 0)),
                              "bytes": int(accel.stats.get("bytes", 0))}
                             for emitter, p, accel, b in self._lights]
        if self._parallel:
            out.setdefault("observer_build_ms", float(self._build_ms))
            out["directional_lights"] = [
                {"light": emitter.class_name(), "toward": [float(x) for x in w],
                 "resolution": accel.resolution, "build_ms": float(b),
                 "entries": int(accel.stats["entries"]), "bytes": int(accel.stats["bytes"])}
                for emitter, w, accel, b in self._parallel]
        if self._camera_par is not None:
            toward, accel, b = self._camera_par
            out["camera_buffer"] = {"toward": [float(x) for x in toward],
                                    "resolution": accel.resolution, "build_ms": float(b),
                                    "entries": int(accel.stats["entries"]),
                                    "bytes": int(accel.stats["bytes"])}
        if self._skipped:
            out["skipped_structures"] = [dict(s) for s in self._skipped]
        if self._mirrors:
            out["mirror_images"] = [{"position": [float(x) for x in c], "build_ms": float(b),
                                     "fragments": int(accel.stats.get("fragments", 0)),
                                     "bytes": _bytes_of(accel)}
                                    for c, accel, b, _ in self._mirrors]
        return out


def _plain(value):
    """``value`` with NumPy / Dr.Jit scalars and arrays (and dataclasses) turned into
    JSON-friendly Python. Anything else is a ``TypeError`` naming its type (a statistic that
    cannot be written is a bug to see, not a ``repr`` to find in a report later)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (str, bool, int, float)) or value is None:
        return value
    if isinstance(value, np.generic):
        return value.item()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _plain(dataclasses.asdict(value))
    try:
        arr = np.asarray(value)
    except Exception as e:
        raise TypeError(f"statistic of type {type(value).__name__} is not JSON-friendly: "
                        f"NumPy cannot convert it ({e})") from e
    if arr.dtype == object:
        raise TypeError(f"statistic of type {type(value).__name__} is not JSON-friendly "
                        f"(not a number, string, array or dataclass)")
    return arr.item() if arr.ndim == 0 else arr.tolist()


# --------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------

def _bruteforce_build(vertices, faces, center, resolution):
    from .bruteforce import BruteForceAccel

    return BruteForceAccel(vertices, faces)


#: Rays whose line passes within this angle (squared sine) of a mirror image of the observer
#: are routed to its structure. The spawn offset moves a reflected ray's origin off the
#: mirror, so its line misses the image by ~5e-5 rad (Armadillo scene); routing decides the
#: cost only, never the answer.
ROUTE_SIN2 = 1e-6
#: At most this many mirror-image structures per scene (the mirror planes of largest area):
#: each is a whole structure (its build time and memory), built once per observer position.
MAX_MIRROR_IMAGES = 4
#: A plane of a mirror mesh gets a structure only when it holds at least this share of the
#: mesh's area (:func:`mirror_planes`), and at most this many planes are tried per mesh.
MIRROR_MIN_SHARE = 0.1
MIRROR_TRIES = 16
#: At most this many light structures per scene in all (directional lights' buffers first,
#: then point / spot lights' structures, each kind by position, never by the scene's
#: order): each is a whole structure, its build time and memory; the shadow rays to the
#: other lights are traced in the observer's structure (the same answers).
MAX_LIGHT_STRUCTURES = 8
#: ``apit_fast``'s light-centred structures: pixels per cube-face side.
LIGHT_RESOLUTION = 128
#: ``apit_fast``'s light-centred structures answer shadow rays (any hit) only, and the
#: direct path's coverage masks and sub-cell lists serve closest-hit rays only: built
#: without them, the Armadillo's and the Buddha's light structures took 212 / 475 ms and
#: 41 / 76 MB instead of 323 / 658 ms and 104 / 203 MB, their shadow rays as fast within
#: 1 % (2026-12-18, AMD EPYC, N = 128, kernel times, one interleaved run).
LIGHT_FAST = dict(cover=False, sub_lists=False)
#: ``apit_fast``'s parallel light buffers (directional lights): cells per side ("auto": from
#: the scene's triangle count, :func:`apit_drjit.parallel.suggested_resolution`).
PARALLEL_RESOLUTION = "auto"

#: name -> factory(resolution, center) of every backend. Adding a backend is one entry here.
BACKENDS: dict[str, Callable[..., IntersectionBackend]] = {
    "mitsuba": lambda resolution=128, center=None: MitsubaBackend(),
    "apit": lambda resolution=128, center=None: StructureBackend(
        "apit", _core_build("pit"), resolution, center),
    "abuffer": lambda resolution=128, center=None: StructureBackend(
        "abuffer", _core_build("abuffer"), resolution, center),
    "apit_fast": lambda resolution=128, center=None: StructureBackend(
        "apit_fast", _core_build("fast"), resolution, center,
        light_resolution=LIGHT_RESOLUTION, mirror_centres=True,
        parallel_resolution=PARALLEL_RESOLUTION,
        light_build_fn=_core_build("fast", fast_options=LIGHT_FAST)),
    "bruteforce": lambda resolution=128, center=None: StructureBackend(
        "bruteforce", _bruteforce_build, resolution, center),
}


def make_backend(name: str, resolution: int = 128, center=None) -> IntersectionBackend:
    """A new backend called ``name`` (one of :data:`BACKENDS`).

    ``resolution`` is the A-Buffer's pixels per cube-face side and ``center`` the cube's
    centre (default: the sensor's position); the ``mitsuba`` backend ignores both.
    """
    try:
        factory = BACKENDS[name]
    except KeyError:
        raise ValueError(f"unknown backend {name!r}; expected one of {sorted(BACKENDS)}") from None
    return factory(resolution=resolution, center=center)
