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

from typing import NamedTuple

import numpy as np

import drjit as dr
import mitsuba as mi

from apit_mitsuba.intersection import backends

CLASSES = ("tie_shared_edge", "tie_same_distance", "edge_graze", "endpoint_tie", "t_only",
           "unexplained")


class RecordingBackend(backends.IntersectionBackend):
    """Passes queries to ``inner`` and keeps every ray batch it was asked about."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []
        self.name = inner.name

    def prepare(self, scene, parts=None, sensor=None):
        self.inner.prepare(scene, parts, sensor)

    def _keep(self, kind, ray, active, light=None):
        ray, active = mi.Ray3f(ray), mi.Bool(active)
        # Evaluated with the frame's own kernels: read back later, the rays would otherwise
        # be recomputed one variable at a time (in evaluated loops only; see record_rays).
        if not dr.flag(dr.JitFlag.SymbolicScope):
            dr.schedule(ray.o, ray.d, ray.maxt, active)
        self.calls.append((kind, ray, active, light))

    def intersect(self, scene, ray, active, coherent=False):
        self._keep("closest", ray, active)
        return self.inner.intersect(scene, ray, active, coherent)

    def occluded(self, scene, ray, active, light=None):
        self._keep("shadow", ray, active, light)
        return self.inner.occluded(scene, ray, active, light)


class RayBatch(NamedTuple):
    """One ray batch the integrator traced: ``kind`` (``"closest"`` or ``"shadow"``), the
    active rays' ``o``, ``d`` (R, 3) float32 and ``tmax`` (R,), and ``lane``, each ray's
    position in the frame's wavefront (lane ``i`` is sample ``i % spp`` of pixel ``i // spp``,
    row-major, as Mitsuba's ``SamplingIntegrator.render`` lays them out); ``light``: the
    delta light a shadow batch goes to (None: not known), passed on when it is replayed."""
    kind: str
    o: np.ndarray
    d: np.ndarray
    tmax: np.ndarray
    lane: np.ndarray
    light: object = None


def record_rays(scene: mi.Scene, backend: str = "mitsuba", max_depth: int = 8, seed: int = 0,
                spp: int = 1, split_depth: int = 0, resolution: int = 128,
                fresnel: str = "schlick") -> list[RayBatch]:
    """Every active ray of one frame (``mi.render`` with ``seed`` and ``spp``), as
    :class:`RayBatch` es in the order the integrator traced them, with the path that
    ``backend`` finds (its hits decide the bounce rays). The bounce loop runs in evaluated
    mode so that each bounce is one batch; the other settings are the integrator's."""
    integ = mi.load_dict({"type": "apit_whitted", "backend": backend,
                          "resolution": int(resolution), "max_depth": int(max_depth),
                          "split_depth": int(split_depth), "fresnel": fresnel,
                          "loop": "evaluated"})
    integ.prepare(scene)
    rec = RecordingBackend(integ.backend)
    integ.backend = rec
    img = mi.render(scene, integrator=integ, spp=spp, seed=seed)
    dr.eval(img)
    out = []
    for kind, ray, active, light in rec.calls:
        n = dr.width(ray.o)
        act = np.broadcast_to(np.array(active, bool), (n,))
        o = np.array(ray.o, np.float32).reshape(3, -1).T
        d = np.array(ray.d, np.float32).reshape(3, -1).T
        t = np.broadcast_to(np.array(ray.maxt, np.float32), (n,))
        o, d = np.broadcast_to(o, (n, 3)), np.broadcast_to(d, (n, 3))
        out.append(RayBatch(kind, o[act], d[act], t[act].copy(), np.nonzero(act)[0], light))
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
            # A miss has no barycentrics: NaN, whatever the backend left there (0 from ours,
            # anything from another), so that no miss can ever pass for an edge graze.
            "u": np.where(valid, _floats(pi.prim_uv.x), np.nan),
            "v": np.where(valid, _floats(pi.prim_uv.y), np.nan)}


def _floats(x) -> np.ndarray:
    """``x`` as float64, without the floating-point "invalid" warning that a signalling NaN
    left in a miss's lane (uninitialised memory: another backend's) raises when widened;
    every such lane is replaced by the caller."""
    with np.errstate(invalid="ignore"):
        return np.array(x, np.float64)


def _occluded(backend, scene, o, d, t, light=None):
    ray = mi.Ray3f(mi.Point3f(*o.T), mi.Vector3f(*d.T))
    ray.maxt = mi.Float(t)
    return np.array(backend.occluded(scene, ray, mi.Bool(True), light), bool)


def _faces(scene):
    return [np.asarray(s.faces_buffer(), np.int64).reshape(-1, 3) if s.is_mesh() else None
            for s in scene.shapes()]


def _shares_vertex(faces, sa, pa, sb, pb) -> bool:
    if sa != sb or faces[sa] is None:
        return False
    return bool(set(faces[sa][pa]) & set(faces[sb][pb]))


def _on_edge(u, v, eps) -> bool:
    """The smallest barycentric coordinate is within ``eps`` of 0 (False for a miss's NaN)."""
    return bool(min(u, v, 1.0 - u - v) <= eps) if np.isfinite(u) and np.isfinite(v) else False


def hit_agreement(scene: mi.Scene, rays: list, a: backends.IntersectionBackend,
                  b: backends.IntersectionBackend, edge_eps: float = 1e-4,
                  max_examples: int = 20) -> dict:
    """Replay ``rays`` (from :func:`record_rays`) through backends ``a`` and ``b``.

    Returns ``rays`` (total), ``closest`` / ``shadow`` (counts), ``differ`` (rays answered
    differently), ``agreement`` (1 - differ / rays), ``classes`` (count per class of
    :data:`CLASSES`), ``by_kind``, a few ``examples`` of each class, and ``differences``:
    ``(batch, ray, class)`` for every ray answered differently (indices into ``rays``).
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
    differences = []

    def note(cls, kind, i, info):
        classes[cls] += 1
        differ_kind[kind] += 1
        differences.append((info["batch"], int(i), cls))
        if len(examples[cls]) < max_examples:
            examples[cls].append({"kind": kind, **info})

    for batch, (kind, o, d, t, *_) in enumerate(rays):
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
            light = rays[batch].light
            oa, ob = _occluded(a, scene, o, d, t, light), _occluded(b, scene, o, d, t, light)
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
            "differences": differences,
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


# --------------------------------------------------------------------------------------
# Differing pixels of two renders, explained by their rays
# --------------------------------------------------------------------------------------

#: Pixel classes beyond the ray classes of :data:`CLASSES`, for a differing pixel none of
#: whose rays the two backends answer differently:
#:
#: - ``branch_choice``: the two paths part at a vertex where one backend's path reflects and
#:   the other's refracts (the sampled ``u`` fell between the two backends' Fresnel ``R``,
#:   which differ by rounding), every earlier ray answered alike; checked from the rays: the
#:   same origin, one direction on each side of the surface, both in the plane of the
#:   incoming ray and the normal that the reflection implies;
#: - ``rounding_flip``: no differing answer; the two paths' rays differ by float rounding only
#:   (the same triangles hit, hit points a few ulps apart), and that rounding alone flips the
#:   reference's own answer at one ray: the reference backend answers the two nearly equal
#:   rays differently, and the classifier calls that pair a tie or a graze (a shadow ray
#:   starting on its surface, a ray through an edge);
#: - ``rounding_drift``: no differing answer; the two paths' rays drift apart by float
#:   rounding along a specular path: every ray up to where they part hits the same triangle
#:   (checked with the reference), and their directions first differ by more than
#:   :data:`DRIFT_START` radians at a gap of at most :data:`DRIFT_JUMP` (a drift that
#:   starts at rounding level and grows, not a jump);
#: - ``same_path``: both paths are the same rays and every ray is answered alike, yet the
#:   pixel differs (a shading bug, or a hit attribute other than triangle and ``t``);
#: - ``path_diverges``: the paths part without a differing answer and not as a branch choice.
PIXEL_CLASSES = CLASSES + ("branch_choice", "rounding_flip", "rounding_drift", "same_path",
                           "path_diverges")
#: Angles (radians) that tell a rounding drift from a jump: directions that first differ by
#: more than DRIFT_START must do so by at most DRIFT_JUMP.
DRIFT_START, DRIFT_JUMP = 1e-6, 1e-4
#: Two branches of one vertex part by more than this (radians): below it, two nearly equal
#: directions would pass the reflection / refraction test by accident.
BRANCH_GAP = 1e-2
#: One line per class, for reports.
CLASS_TEXT = {
    "tie_shared_edge": "both hit, different triangles sharing an edge or vertex, same t (a ray "
                       "through the shared edge)",
    "tie_same_distance": "both hit, different unconnected triangles at the same t",
    "edge_graze": "one hits (the nearer hit) on an edge of its triangle, the other misses or "
                  "hits farther",
    "endpoint_tie": "a shadow ray whose occluder lies within tol of the segment's start or end",
    "t_only": "same triangle, t differs beyond tol (a bug)",
    "unexplained": "a differing answer none of the above (a bug)",
    "branch_choice": "no differing answer; the paths part at a vertex where one reflects and "
                     "the other refracts (sampled u between the two Fresnel R)",
    "rounding_flip": "no differing answer; the two paths' rays differ by rounding only, and "
                     "the reference answers the two nearly equal rays differently, a tie or a "
                     "graze (e.g. a shadow ray that starts on its own surface)",
    "rounding_drift": "no differing answer; the paths' rays drift apart by float rounding "
                      "along a specular path (same triangles until they part; the directions "
                      f"first differ by at most {DRIFT_JUMP:g} rad, then the gap grows)",
    "same_path": "no differing answer and the same path, yet the pixel differs (a bug)",
    "path_diverges": "no differing answer; the paths part otherwise (a bug)",
}
#: The classes that explain a differing pixel: either answer is right there.
EXPLAINED = ("tie_shared_edge", "tie_same_distance", "edge_graze", "endpoint_tie",
             "branch_choice", "rounding_flip", "rounding_drift")


def _restrict(rays: list[RayBatch], lanes: np.ndarray) -> list[RayBatch]:
    """The rays of ``rays`` whose lane is in ``lanes`` (sorted)."""
    out = []
    for b in rays:
        keep = np.isin(b.lane, lanes)
        out.append(RayBatch(b.kind, b.o[keep], b.d[keep], b.tmax[keep], b.lane[keep], b.light))
    return out


def _ray_of(batch: RayBatch, lane: int):
    i = np.searchsorted(batch.lane, lane)
    if i < len(batch.lane) and batch.lane[i] == lane:
        return batch.o[i].astype(np.float64), batch.d[i].astype(np.float64)
    return None


def _unit(x):
    return x / max(np.linalg.norm(x), 1e-30)


def _path_divergence(ref: list[RayBatch], got: list[RayBatch], lane: int, tol: float) -> dict:
    """Where the paths of ``lane`` in two recordings first part, and how (see
    :data:`PIXEL_CLASSES`); ``{"class": "same_path"}`` when they never do."""
    last_closest = None  # the incoming ray of the vertex the next closest-hit ray leaves
    first_gap = None     # the first angle between the two paths' directions > DRIFT_START
    for k in range(max(len(ref), len(got))):
        ra = _ray_of(ref[k], lane) if k < len(ref) else None
        rb = _ray_of(got[k], lane) if k < len(got) else None
        kind = (ref[k] if k < len(ref) else got[k]).kind
        if ra is None and rb is None:
            continue
        if ra is None or rb is None:
            return {"class": "path_diverges", "batch": k, "why": "active in one path only"}
        (oa, da), (ob, db) = ra, rb
        ua, ub = _unit(da), _unit(db)
        gap = float(np.arccos(np.clip(ua @ ub, -1.0, 1.0)))
        if first_gap is None and gap > DRIFT_START:
            first_gap = gap
        if np.linalg.norm(oa - ob) <= tol and float(ua @ ub) >= 1 - 1e-9:
            if kind == "closest":
                last_closest = ua
            continue
        if (kind == "closest" and last_closest is not None and np.linalg.norm(oa - ob) <= tol
                and gap > BRANCH_GAP):
            # Reflection and refraction at one vertex: with d_in the incoming direction, the
            # reflection d_r implies the normal n ~ d_r - d_in; the refraction lies on the
            # other side (sign of d . n) in the plane of d_in and n.
            for d_r, d_t in ((ua, ub), (ub, ua)):
                n = _unit(d_r - last_closest)
                coplanar = abs(float(np.linalg.det(np.stack([last_closest, n, d_t])))) <= 1e-3
                if coplanar and float(d_r @ n) > 0 > float(d_t @ n):
                    return {"class": "branch_choice", "batch": k}
        if first_gap is not None and first_gap <= DRIFT_JUMP:
            return {"class": "rounding_drift", "batch": k,
                    "why": f"directions first {first_gap:.2g} rad apart, {gap:.2g} here"}
        return {"class": "path_diverges", "batch": k,
                "why": f"origins {np.linalg.norm(oa - ob):.3g} apart, directions {gap:.3g} rad: "
                       "neither a reflection against a refraction nor a rounding drift"}
    return {"class": "same_path"}


def _frame_images(scene, backend, frames, seed, spp_per_frame, settings):
    """Each frame of a :func:`~apit_mitsuba.integrator.render.render_progressive` render as its own
    image (the same seeds), to find the frames in which a pixel differs."""
    from apit_mitsuba.integrator.render import frame_seed

    integ = mi.load_dict({"type": "apit_whitted", "backend": backend, **settings})
    integ.prepare(scene)
    out = []
    for f in range(frames):
        img = mi.render(scene, integrator=integ, seed=frame_seed(seed, f), spp=spp_per_frame)
        out.append(np.array(img, np.float32)[..., :3])
    return out


def _rounding_flip(scene, be_ref, ref, got, lane, tol, faces, edge_eps=1e-4):
    """The first ray where the two recordings of ``lane`` hold nearly equal rays (origins
    within ``tol``, directions within rounding) that ``be_ref`` answers differently, as
    ``{"class": "rounding_flip" or "path_diverges", "sub": the classifier's class of that
    pair, "batch": k}``; None when there is none before the paths part."""
    pairs = []
    for k in range(min(len(ref), len(got))):
        ra, rb = _ray_of(ref[k], lane), _ray_of(got[k], lane)
        if ra is None and rb is None:
            continue
        if ra is None or rb is None:
            break
        (oa, da), (ob, db) = ra, rb
        if np.linalg.norm(oa - ob) > tol or float(_unit(da) @ _unit(db)) < 1 - 1e-9:
            break
        ia = int(np.searchsorted(ref[k].lane, lane))
        ib = int(np.searchsorted(got[k].lane, lane))
        pairs.append((k, ref[k].kind, oa, da, float(ref[k].tmax[ia]), ob, db,
                      float(got[k].tmax[ib]), ref[k].light))
    for kind, light in [("closest", None)] + [("shadow", b.light) for b in
                                              {id(r.light): r for r in ref}.values()]:
        sel = [x for x in pairs if x[1] == kind and (kind == "closest" or x[8] is light)]
        if not sel:
            continue
        arr = lambda i: np.array([x[i] for x in sel], np.float32)  # noqa: E731
        ha = _closest(be_ref, scene, arr(2), arr(3), arr(4))
        hb = _closest(be_ref, scene, arr(5), arr(6), arr(7))
        if kind == "closest":
            same = (ha["valid"] == hb["valid"]) & (ha["shape"] == hb["shape"]) & \
                (ha["prim"] == hb["prim"])
        else:
            same = _occluded(be_ref, scene, arr(2), arr(3), arr(4), light) == \
                _occluded(be_ref, scene, arr(5), arr(6), arr(7), light)
        for j in np.nonzero(~same)[0]:
            sub = (_classify_closest(hb, ha, j, tol, faces, edge_eps) if kind == "closest"
                   else _classify_shadow(hb, ha, j, float(sel[j][7]), tol, edge_eps))
            return {"class": "rounding_flip" if sub in EXPLAINED else "path_diverges",
                    "sub": sub, "batch": sel[j][0], "kind": kind}
    return None


def explain_differing_pixels(scene: mi.Scene, mask: np.ndarray, backend: str,
                             reference: str = "mitsuba", frames: int = 1, seed: int = 0,
                             spp_per_frame: int = 1, max_depth: int = 8, split_depth: int = 0,
                             resolution: int = 128, fresnel: str = "schlick",
                             max_examples: int = 10, all_frames: bool = False) -> dict:
    """Why the pixels of ``mask`` differ between renders by ``backend`` and ``reference``
    (:func:`~apit_mitsuba.integrator.render.render_progressive` with these settings), from their rays.

    First each frame (seed ``frame_seed(seed, f)``) is rendered alone by both backends, to
    find the frames in which a differing pixel's own samples differ (the pixel rule of
    :func:`.image_metrics.differing_mask` on the frame; a pixel whose accumulated difference
    no single frame crosses keeps its frame of largest difference). In those frames the
    rays of the pixel's samples on the reference's path are replayed through both backends
    and each ray they answer differently is classified (:func:`hit_agreement`). A pixel
    none of whose reference-path rays differ is replayed again on ``backend``'s own path;
    if no ray differs there either, the two paths are compared ray by ray
    (:data:`PIXEL_CLASSES`). Needs a film with a box filter (a sample counts in its own
    pixel only). ``all_frames=True`` replays every frame of every pixel instead (for a mask
    of differing hit signatures, which need not differ in value).

    :returns: ``pixels`` (differing), ``explained_pixels``, ``unexplained_pixels``,
        ``pixel_classes`` (pixels per class; a pixel counts once under each class its rays
        show), ``ray_classes`` (differing rays per class), ``rays_replayed``,
        ``frames`` (rendered), ``frames_replayed`` (frames whose rays were recorded),
        ``examples`` (pixel (x, y), frame, class).
    """
    from .image_metrics import differing_mask
    from apit_mitsuba.integrator.render import frame_seed

    film = scene.sensors()[0].film()
    rfilter = film.rfilter()
    if not rfilter.is_box_filter() or rfilter.radius() > 0.5 + 1e-6:
        raise ValueError(f"explain_differing_pixels: the film's filter is "
                         f"{rfilter.class_name()} (radius {rfilter.radius():g}); a sample "
                         f"must count in its own pixel only (a box filter)")
    h, w = mask.shape
    pix = np.flatnonzero(mask)
    bb = scene.bbox()
    tol = 1e-4 * float(dr.norm(bb.max - bb.min))
    settings = dict(max_depth=int(max_depth), split_depth=int(split_depth),
                    resolution=int(resolution), fresnel=fresnel)
    per_pixel = {int(p): set() for p in pix}
    ray_classes = {c: 0 for c in CLASSES}
    examples, replayed, replayed_frames = [], 0, set()

    def lanes_of(pixels):
        p = np.asarray(sorted(pixels), np.int64)
        return np.sort((p[:, None] * spp_per_frame + np.arange(spp_per_frame)).ravel())

    # --- The frames in which each differing pixel's samples differ ---
    frames_of = {}
    if len(pix) and all_frames:
        frames_of = {int(p): list(range(frames)) for p in pix}
    elif len(pix):
        fa = _frame_images(scene, backend, frames, seed, spp_per_frame, settings)
        fb = _frame_images(scene, reference, frames, seed, spp_per_frame, settings)
        per_frame = np.stack([differing_mask(a, b).reshape(-1)[pix] for a, b in zip(fa, fb)])
        size = np.stack([np.abs(a - b).max(-1).reshape(-1)[pix] for a, b in zip(fa, fb)])
        for j, p in enumerate(pix):
            fs = np.flatnonzero(per_frame[:, j])
            frames_of[int(p)] = [int(f) for f in fs] or [int(np.argmax(size[:, j]))]
    by_frame = {}
    for p, fs in frames_of.items():
        for f in fs:
            by_frame.setdefault(f, set()).add(p)

    be_ref = backends.make_backend(reference, resolution)
    faces = _faces(scene)
    be_got = backends.make_backend(backend, resolution)

    def replay(rays, frame, path):
        nonlocal replayed
        replayed += sum(len(b.lane) for b in rays)
        r = hit_agreement(scene, rays, be_got, be_ref, max_examples=0)
        for batch, i, cls in r["differences"]:
            p = int(rays[batch].lane[i]) // spp_per_frame
            per_pixel[p].add(cls)
            ray_classes[cls] += 1
            if len(examples) < max_examples:
                examples.append({"pixel": [p % w, p // w], "frame": frame, "path": path,
                                 "kind": rays[batch].kind, "class": cls})

    # --- Pass 1: the reference's path ---
    ref_paths = {}
    for f, pixels in sorted(by_frame.items()):
        rays = _restrict(record_rays(scene, reference, seed=frame_seed(seed, f),
                                     spp=spp_per_frame, **settings), lanes_of(pixels))
        ref_paths[f] = rays
        replayed_frames.add(f)
        replay(rays, f, reference)
    # --- Pass 2: the backend's own path, then the two paths side by side ---
    todo = {p for p in per_pixel if not per_pixel[p]}
    for f, pixels in sorted(by_frame.items()):
        pixels = pixels & todo
        if not pixels:
            continue
        lanes = lanes_of(pixels)
        got = _restrict(record_rays(scene, backend, seed=frame_seed(seed, f),
                                    spp=spp_per_frame, **settings), lanes)
        before = {p: set(per_pixel[p]) for p in pixels}
        replay(got, f, backend)
        ref = _restrict(ref_paths[f], lanes)
        for p in sorted(pixels):
            if per_pixel[p] != before[p]:
                continue
            for lane in range(p * spp_per_frame, (p + 1) * spp_per_frame):
                div = (_rounding_flip(scene, be_ref, ref, got, lane, tol, faces)
                       or _path_divergence(ref, got, lane, tol))
                if div["class"] != "same_path":
                    per_pixel[p].add(div["class"])
                    if len(examples) < max_examples:
                        examples.append({"pixel": [p % w, p // w], "frame": f, "path": "both",
                                         **div})
    for p in todo:
        if not per_pixel[p]:
            per_pixel[p].add("same_path")
    pixel_classes = {c: 0 for c in PIXEL_CLASSES}
    unexplained = 0
    for cls in per_pixel.values():
        for c in cls:
            pixel_classes[c] += 1
        unexplained += bool(cls - set(EXPLAINED))
    return {"backend": backend, "reference": reference, "pixels": len(pix),
            "explained_pixels": len(pix) - unexplained, "unexplained_pixels": unexplained,
            "pixel_classes": pixel_classes, "ray_classes": ray_classes,
            "rays_replayed": replayed, "frames": frames,
            "frames_replayed": sorted(replayed_frames), "tol": tol, "examples": examples}
