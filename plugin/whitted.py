"""The accumulative Whitted integrator (``apit_whitted``), a Mitsuba 3 plugin.

One path per sample (docs/apit.md, section 6): at a mirror the path reflects; at a dielectric
it reflects with probability R (Fresnel) and refracts with probability 1 - R, drawn from the
sampler; at a diffuse surface it ends with the direct light of the scene's point lights, each
tested with a shadow ray. Averaging samples converges to the full Whitted tree, and for the
first ``split_depth`` bounces the integrator can take both branches instead (the paper's
option), weighting them by R and 1 - R.

The accumulated sums of the paper (eq. 4 and the corrected eq. 7), per vertex ``x_k``:
``R_k = R_{k-1} R(x_k)`` and ``L_k = L_{k-1} + R_{k-1} (1 - R(x_k)) I(x_k)``; with the branch
chosen at random, the factors R and 1 - R are absorbed into the choice, so a path adds
``beta * I(x_k)`` once, at its diffuse end, where ``beta`` is the product of the specular
weights (conductor Fresnel times its reflectance; a dielectric's specular reflectance or
transmittance).

Intersection goes through :mod:`.backends` only; shading is Mitsuba's own
``compute_surface_interaction``, so images differ between backends only where hits differ.

Depth follows Mitsuba's ``path`` integrator: ``max_depth`` counts path segments including the
last (shadow) one. ``max_depth = 2`` is direct light at the first hit only; every further unit
allows one more specular bounce. Direct light at vertex ``j`` (0 = the camera ray's hit) needs
``j + 1 < max_depth``; a bounce from vertex ``j`` is traced only when ``j + 2 < max_depth``
(the next vertex could not contribute otherwise).

Trace-time specialisation: :func:`plan_scene` inspects the scene once per frame (in Python,
before the kernel is traced) and the kernel contains only what the scene uses; what it left out
is listed in :attr:`WhittedIntegrator.left_out` and measured by the CLI as Dr.Jit operation
counts against the kernel traced with ``specialize=false``.

Radiance scaling by ``eta^2`` at refraction (Mitsuba's dielectric does it in radiance mode) is
not applied, as in the paper; it cancels on every path that leaves the dielectric again, which
is every path that reaches a light outside it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import drjit as dr
import mitsuba as mi

from .backends import IntersectionBackend, make_backend, BACKENDS

# Material kinds in the per-material tables (0: no material / miss).
NONE, DIFFUSE, CONDUCTOR, DIELECTRIC = 0, 1, 2, 3

#: Mitsuba BSDF classes the integrator understands, by the kind it maps them to.
SUPPORTED_BSDFS = {"SmoothDiffuse": DIFFUSE, "SmoothConductor": CONDUCTOR,
                   "SmoothDielectric": DIELECTRIC}

FRESNEL_MODES = ("schlick", "exact")
LOOP_MODES = ("symbolic", "evaluated")


class UnsupportedSceneError(ValueError):
    """The scene uses a material, light or shape that the Whitted integrator does not handle."""


# --------------------------------------------------------------------------------------
# Fresnel
# --------------------------------------------------------------------------------------

def fresnel_schlick(cos_theta_i, eta):
    """Schlick's approximation with Mitsuba's conventions (the paper's choice).

    ``cos_theta_i`` is the local cosine of the incident direction (positive on the side the
    normal points to), ``eta`` the relative index ``n_inside / n_outside``. Returns
    ``(F, cos_theta_t, eta_it, eta_ti)`` like ``mi.fresnel``: ``F = R0 + (1 - R0)(1 - c)^5``
    with ``R0 = ((eta - 1) / (eta + 1))^2`` and ``c`` the cosine on the side of the less
    dense medium, and ``F = 1`` under total internal reflection; ``cos_theta_t`` carries the
    sign opposite to ``cos_theta_i``, as ``mi.refract`` expects.
    """
    outside = cos_theta_i >= 0
    eta_it = dr.select(outside, eta, dr.rcp(eta))
    eta_ti = dr.select(outside, dr.rcp(eta), eta)
    cos_i = dr.abs(cos_theta_i)
    cos_t_sqr = 1.0 - eta_ti * eta_ti * (1.0 - cos_i * cos_i)
    tir = cos_t_sqr <= 0
    cos_t = dr.safe_sqrt(cos_t_sqr)
    r0 = dr.square((eta - 1.0) / (eta + 1.0))
    # eta_it > 1: travelling into the denser medium, so the incident side is the less dense.
    c = dr.select(eta_it > 1.0, cos_i, cos_t)
    f = r0 + (1.0 - r0) * dr.power(1.0 - c, 5)
    f = dr.select(tir, 1.0, f)
    cos_theta_t = dr.select(outside, -cos_t, cos_t)
    return f, cos_theta_t, eta_it, eta_ti


def fresnel_exact(cos_theta_i, eta):
    """Mitsuba's unpolarized dielectric Fresnel (what its ``dielectric`` BSDF uses)."""
    return mi.fresnel(cos_theta_i, eta)


# --------------------------------------------------------------------------------------
# What the scene needs (trace-time, in Python)
# --------------------------------------------------------------------------------------

@dataclass
class Material:
    """One BSDF instance as the integrator sees it."""
    index: int                  # row in the material tables (1-based; 0 is "none")
    kind: int
    bsdf: object
    shapes: list
    albedo: tuple = (0.0, 0.0, 0.0)   # diffuse constant reflectance
    textured: bool = False            # diffuse reflectance is not a constant
    eta: float = 1.0                  # dielectric n_inside / n_outside
    spec_r: tuple = (1.0, 1.0, 1.0)   # dielectric specular reflectance
    spec_t: tuple = (1.0, 1.0, 1.0)   # dielectric specular transmittance


@dataclass
class ScenePlan:
    """Everything the kernel is specialised on, computed before tracing."""
    materials: list
    lights: list
    refraction: bool
    shadow: bool
    bounce: bool
    texture: bool
    split: bool
    left_out: list = field(default_factory=list)
    # Dr.Jit tables (filled by _tables)
    shape_material: object = None
    kind: object = None
    albedo: object = None
    eta: object = None
    spec_r: object = None
    spec_t: object = None
    textured: object = None

    def features(self) -> dict:
        return {"refraction": self.refraction, "shadow_rays": self.shadow,
                "bounce_loop": self.bounce, "texture_lookups": self.texture,
                "split_branches": self.split}


def _rgb(value) -> tuple:
    a = np.asarray(value, dtype=np.float64).ravel()
    if a.size == 1:
        a = np.repeat(a, 3)
    if a.size != 3:
        raise UnsupportedSceneError(f"expected a scalar or RGB value, got {a.size} numbers")
    return tuple(float(x) for x in a)


def _describe(shape, bsdf, index) -> Material:
    name = bsdf.class_name()
    if name not in SUPPORTED_BSDFS:
        raise UnsupportedSceneError(
            f"shape {shape.id()!r} has a BSDF of type {name} (id {bsdf.id()!r}); apit_whitted "
            f"supports 'diffuse' (constant or textured reflectance), smooth 'conductor' (a "
            f"mirror) and smooth 'dielectric' only")
    kind = SUPPORTED_BSDFS[name]
    params = mi.traverse(bsdf)
    keys = set(params.keys())
    m = Material(index=index, kind=kind, bsdf=bsdf, shapes=[shape])
    if kind == DIFFUSE:
        if keys == {"reflectance.value"}:
            m.albedo = _rgb(params["reflectance.value"])
        else:
            m.textured = True
    elif kind == DIELECTRIC:
        m.eta = float(np.asarray(params["eta"]).ravel()[0])
        for attr, key in (("spec_r", "specular_reflectance"), ("spec_t", "specular_transmittance")):
            sub = {k for k in keys if k.startswith(key + ".")}
            if sub == {key + ".value"}:
                setattr(m, attr, _rgb(params[key + ".value"]))
            elif sub:
                raise UnsupportedSceneError(
                    f"shape {shape.id()!r}: dielectric {bsdf.id()!r} has a textured {key}; "
                    f"apit_whitted supports constant dielectric weights only")
    return m


def plan_scene(scene: mi.Scene, max_depth: int, split_depth: int = 0,
               specialize: bool = True) -> ScenePlan:
    """Inspect ``scene`` and decide which parts of the integrator its kernel needs.

    Raises :class:`UnsupportedSceneError` naming the shape and its BSDF type for a material
    other than diffuse / smooth conductor / smooth dielectric, and for lights that are not
    point-like (area, environment, directional).
    """
    materials: dict[int, Material] = {}
    for shape in scene.shapes():
        if shape.emitter() is not None:
            raise UnsupportedSceneError(
                f"shape {shape.id()!r} is an area emitter; apit_whitted lights scenes with "
                f"point lights ('point', 'spot') only")
        bsdf = shape.bsdf()
        key = id(bsdf)
        if key in materials:
            materials[key].shapes.append(shape)
        else:
            materials[key] = _describe(shape, bsdf, len(materials) + 1)
    mats = list(materials.values())

    lights = []
    for e in scene.emitters():
        if not mi.has_flag(e.flags(), mi.EmitterFlags.DeltaPosition):
            raise UnsupportedSceneError(
                f"emitter {e.id()!r} is a {e.class_name()}; apit_whitted supports point-like "
                f"lights ('point', 'spot') only")
        lights.append(e)

    kinds = {m.kind for m in mats}
    need = {
        "refraction": DIELECTRIC in kinds,
        "shadow": bool(lights) and DIFFUSE in kinds and max_depth >= 2,
        "bounce": bool(kinds & {CONDUCTOR, DIELECTRIC}) and max_depth >= 3,
        "texture": any(m.textured for m in mats),
        "split": split_depth > 0 and bool(kinds & {CONDUCTOR, DIELECTRIC}) and max_depth >= 3,
    }
    why = {
        "refraction": "refraction (no dielectric BSDF)",
        "shadow": ("shadow rays and direct light (no point light)" if not lights else
                   "shadow rays and direct light (no diffuse BSDF)" if DIFFUSE not in kinds else
                   "shadow rays and direct light (max_depth < 2)"),
        "bounce": ("bounce loop beyond the first hit (no mirror or dielectric)"
                   if not kinds & {CONDUCTOR, DIELECTRIC} else
                   "bounce loop beyond the first hit (max_depth < 3)"),
        "texture": "texture lookups (no textured diffuse BSDF)",
    }
    # Without lights there is nothing to shadow-test, specialised or not.
    have = dict(need) if specialize else {k: True for k in need}
    if not specialize:
        have["shadow"] = bool(lights) and max_depth >= 2
        have["split"] = split_depth > 0 and max_depth >= 3
    # split_depth is the caller's choice, not a need of the scene: never listed as left out.
    left_out = [why[k] for k in why if not have[k]]
    plan = ScenePlan(materials=mats, lights=lights, refraction=have["refraction"],
                     shadow=have["shadow"], bounce=have["bounce"], texture=have["texture"],
                     split=have["split"], left_out=left_out)
    _tables(scene, plan)
    return plan


def _tables(scene, plan: ScenePlan) -> None:
    """Per-material rows (row 0 = "no material") and a shape registry id -> row table.

    Every table has at least two rows so that Dr.Jit stores it in memory rather than as a
    literal baked into the kernel: a changed albedo then reuses the compiled kernel.
    """
    n = len(plan.materials) + 1
    kind = np.zeros(max(n, 2), np.uint32)
    albedo = np.zeros((max(n, 2), 3), np.float32)
    eta = np.ones(max(n, 2), np.float32)
    spec_r = np.ones((max(n, 2), 3), np.float32)
    spec_t = np.ones((max(n, 2), 3), np.float32)
    textured = np.zeros(max(n, 2), bool)
    for m in plan.materials:
        textured[m.index] = m.textured
        kind[m.index] = m.kind
        albedo[m.index] = m.albedo
        eta[m.index] = m.eta
        spec_r[m.index] = m.spec_r
        spec_t[m.index] = m.spec_t
    ids = np.asarray(dr.reinterpret_array(mi.UInt32, scene.shapes_dr()), np.int64).ravel()
    shape_row = {}
    for m in plan.materials:
        for s in m.shapes:
            shape_row[id(s)] = m.index
    table = np.zeros(max(int(ids.max(initial=0)) + 1, 2), np.uint32)
    for reg, s in zip(ids, scene.shapes()):
        table[reg] = shape_row[id(s)]
    plan.shape_material = mi.UInt32(table)
    plan.kind = mi.UInt32(kind)
    plan.albedo = mi.Color3f(*[mi.Float(albedo[:, c]) for c in range(3)])
    plan.eta = mi.Float(eta)
    plan.spec_r = mi.Color3f(*[mi.Float(spec_r[:, c]) for c in range(3)])
    plan.spec_t = mi.Color3f(*[mi.Float(spec_t[:, c]) for c in range(3)])
    plan.textured = mi.Bool(textured)


# --------------------------------------------------------------------------------------
# The integrator
# --------------------------------------------------------------------------------------

@dataclass
class _Vertex:
    """What one path vertex hands to the next: its direct light and specular branches."""
    si: object
    hit: object
    L: object           # direct light I(x) at diffuse vertices (0 elsewhere)
    specular: object    # Bool: the path may continue (mirror or dielectric)
    R: object           # probability of reflection (1 at mirrors)
    wo_r: object        # local reflected direction and its weight
    w_r: object
    wo_t: object        # local refracted direction and its weight (dielectrics)
    w_t: object
    sig: object = None  # UInt32 hash of this vertex's hit and shadow answers (hit_signature)
    cost: object = None  # UInt32 frusta + fragments of this vertex's rays (complexity)


class WhittedIntegrator(mi.SamplingIntegrator):
    r"""
    .. _integrator-apit_whitted:

    Accumulative Whitted ray tracing (:monosp:`apit_whitted`)
    ----------------------------------------------------------

    .. pluginparameters::

     * - backend
       - |string|
       - Ray intersection backend: ``mitsuba`` (Embree / OptiX), ``apit`` or ``abuffer``
         (the A-PIT structure and its tree-less baseline), or ``bruteforce`` (tests).
         (Default: ``mitsuba``)
     * - resolution
       - |int|
       - A-Buffer pixels per cube-face side (ignored by ``mitsuba``). (Default: 128)
     * - center
       - |point|
       - Centre of the A-PIT cube. (Default: the position of the scene's first sensor)
     * - max_depth
       - |int|
       - Longest path in segments, counting the final shadow segment, as in Mitsuba's
         ``path``: 2 is direct light only, each further unit one more specular bounce.
         Must be >= 1. (Default: 8)
     * - fresnel
       - |string|
       - Dielectric Fresnel term: ``schlick`` (the paper) or ``exact`` (Mitsuba's
         ``dielectric``). (Default: ``schlick``)
     * - split_depth
       - |int|
       - Take both branches (reflection and refraction, weighted by R and 1 - R) at the
         first ``split_depth`` vertices and sample one branch after that. The kernel grows
         as 2^split_depth. (Default: 0)
     * - specialize
       - |bool|
       - Leave out of the kernel whatever the scene does not need (refraction, shadow rays,
         the bounce loop, texture lookups); ``false`` traces the full kernel, for
         comparison. (Default: ``true``)
     * - loop
       - |string|
       - Dr.Jit mode of the bounce loop: ``symbolic`` (one kernel) or ``evaluated``.
         (Default: ``symbolic``)
     * - hit_signature
       - |bool|
       - Add an AOV channel ``hit_signature``: per sample a 24-bit hash of every hit's
         (shape, triangle), every shadow ray's answer and every branch choice along the
         path, averaged per pixel like the image. Two renders with the same seed have equal
         signatures exactly where all their rays found the same hits, which separates
         "a hit differs" from rounding. (Default: ``false``)
     * - cutoff
       - |float|
       - The paper's cut-off: a closest-hit ray (camera or bounce) stops looking for a hit
         farther than this distance from its origin (world units; ``ray.maxt`` is clamped),
         on the premise that light from so far is negligible; the ray then counts as a
         miss. Shadow rays are not cut. Applies to every backend alike. ``0`` (default)
         turns it off.
     * - complexity
       - |bool|
       - Add an AOV channel ``complexity``: per sample the paper's cost measure (Figure 6),
         frusta crossed plus fragments examined, summed over every ray of the path (camera,
         bounce and shadow rays), averaged per pixel. 0 for backends without counters
         (``mitsuba``). (Default: ``false``)

    Materials: ``diffuse`` (constant or textured reflectance), smooth ``conductor`` (a mirror,
    weighted by its Fresnel reflectance) and smooth ``dielectric``; lights: ``point`` and
    ``spot``. Anything else is an :class:`UnsupportedSceneError` naming the shape and type.

    .. tabs::

        .. code-tab:: python

            'type': 'apit_whitted',
            'backend': 'apit',
            'resolution': 128,
            'max_depth': 8
    """

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        self.backend_name = str(props.get("backend", "mitsuba"))
        if self.backend_name not in BACKENDS:
            raise ValueError(f"apit_whitted: backend {self.backend_name!r} is not one of "
                             f"{sorted(BACKENDS)}")
        self.resolution = int(props.get("resolution", 128))
        if self.resolution < 1:
            raise ValueError("apit_whitted: resolution must be >= 1")
        center = props.get("center", None)
        self.center = None if center is None else np.array(
            [float(center[0]), float(center[1]), float(center[2])])
        self.max_depth = int(props.get("max_depth", 8))
        if self.max_depth < 1:
            raise ValueError("apit_whitted: max_depth must be >= 1 (paths are not unbounded: "
                             "two facing mirrors would never end)")
        self.fresnel = str(props.get("fresnel", "schlick"))
        if self.fresnel not in FRESNEL_MODES:
            raise ValueError(f"apit_whitted: fresnel must be one of {FRESNEL_MODES}")
        self.split_depth = int(props.get("split_depth", 0))
        if self.split_depth < 0:
            raise ValueError("apit_whitted: split_depth must be >= 0")
        self.specialize = bool(props.get("specialize", True))
        self.loop = str(props.get("loop", "symbolic"))
        self.hit_signature = bool(props.get("hit_signature", False))
        self.complexity = bool(props.get("complexity", False))
        self.cutoff = float(props.get("cutoff", 0.0))
        if not self.cutoff >= 0.0:
            raise ValueError("apit_whitted: cutoff must be >= 0 (0 turns it off)")
        if self.loop not in LOOP_MODES:
            raise ValueError(f"apit_whitted: loop must be one of {LOOP_MODES}")
        self.backend: IntersectionBackend = make_backend(
            self.backend_name, resolution=self.resolution, center=self.center)
        self.plan: ScenePlan | None = None

    # --- Preparation (Python, before tracing) --------------------------------------------

    def prepare(self, scene: mi.Scene) -> ScenePlan:
        """Plan the kernel for ``scene`` and build (or reuse) the backend's structure.

        :meth:`sample` calls this itself; call it first to time the structure build apart.
        """
        self.plan = plan_scene(scene, self.max_depth, self.split_depth, self.specialize)
        self.backend.prepare(scene)
        return self.plan

    @property
    def left_out(self) -> list:
        """What the last planned kernel left out (empty before the first frame)."""
        return [] if self.plan is None else list(self.plan.left_out)

    # --- Rendering ----------------------------------------------------------------------

    def sample(self, scene: mi.Scene, sampler: mi.Sampler, ray: mi.RayDifferential3f,
               medium: mi.Medium = None, active: mi.Bool = True):
        """Radiance along ``ray``: one accumulative Whitted path (see the module docstring)."""
        plan = self.prepare(scene)
        L, valid, sig, cost = self._path(scene, plan, sampler, mi.Ray3f(ray), mi.Bool(active),
                                         0)
        aovs = [mi.Float(sig >> 8)] if self.hit_signature else []
        if self.complexity:
            aovs.append(mi.Float(cost))
        return L, valid, aovs

    def aov_names(self):
        return (["hit_signature"] if self.hit_signature else []) + \
            (["complexity"] if self.complexity else [])

    def _add_cost(self, cost, value):
        """``cost + value`` when the complexity AOV is on (else stays None)."""
        return cost + value if self.complexity else cost

    def _mix(self, sig, value):
        """FNV-style mixing of ``value`` (UInt32) into the path signature ``sig``."""
        if not self.hit_signature:
            return sig
        return (sig ^ mi.UInt32(value)) * 16777619

    def _path(self, scene, plan, sampler, ray, active, depth: int):
        """Radiance of the path that starts with ``ray`` at vertex ``depth`` (a Python int),
        whether its first ray hit anything, and its hit signature."""
        # --- First vertex of this (sub)path ---
        v = self._vertex(scene, plan, ray, active, depth, coherent=depth == 0)
        L = mi.Color3f(v.L)
        sig = self._mix(mi.UInt32(2166136261), v.sig)
        cost = v.cost if self.complexity else mi.UInt32(0)
        if not plan.bounce or depth + 2 >= self.max_depth:
            return L, v.hit, sig, cost

        # --- The paper's split: both branches for the first split_depth vertices ---
        if plan.split and depth < self.split_depth:
            ray_r = v.si.spawn_ray(v.si.to_world(v.wo_r))
            L_r, _, sig_r, cost_r = self._path(scene, plan, sampler, ray_r,
                                               v.specular & (v.R > 0), depth + 1)
            L += v.R * v.w_r * L_r
            sig = self._mix(sig, sig_r)
            cost = cost + cost_r
            if plan.refraction:
                ray_t = v.si.spawn_ray(v.si.to_world(v.wo_t))
                L_t, _, sig_t, cost_t = self._path(scene, plan, sampler, ray_t,
                                                   v.specular & (v.R < 1), depth + 1)
                L += (1.0 - v.R) * v.w_t * L_t
                sig = self._mix(sig, sig_t)
                cost = cost + cost_t
            return L, v.hit, sig, cost

        # --- One sampled branch per vertex from here on ---
        ray_n, beta, cont, reflect = self._choose(plan, sampler, v, mi.Color3f(1.0))
        sig = self._mix(sig, dr.select(reflect, mi.UInt32(1), mi.UInt32(2)))
        depth_n = mi.UInt32(depth + 1)

        def cond(sampler, ray, beta, L, depth, sig, cost, active):
            return active

        def body(sampler, ray, beta, L, depth, sig, cost, active):
            v = self._vertex(scene, plan, ray, active, depth, coherent=False)
            L = L + beta * v.L
            sig = self._mix(sig, v.sig)
            cost = self._add_cost(cost, v.cost)
            ray, beta, cont, reflect = self._choose(plan, sampler, v, beta)
            sig = self._mix(sig, dr.select(cont, dr.select(reflect, mi.UInt32(1), mi.UInt32(2)),
                                                mi.UInt32(0)))
            cont &= depth + 2 < self.max_depth
            return sampler, ray, beta, L, depth + 1, sig, cost, cont

        state = dr.while_loop((sampler, ray_n, beta, L, depth_n, sig, cost, cont), cond, body,
                              mode=self.loop, label="apit_whitted bounces")
        return state[3], v.hit, state[5], state[6]

    def _choose(self, plan, sampler, v: _Vertex, beta):
        """Next ray of a sampled path: reflect with probability R, else refract."""
        if plan.refraction:
            u = sampler.next_1d(v.specular)
            reflect = u <= v.R
            wo = dr.select(reflect, v.wo_r, v.wo_t)
            w = dr.select(reflect, v.w_r, v.w_t)
        else:
            wo, w = v.wo_r, v.w_r
            reflect = mi.Bool(True)
        beta = beta * w
        cont = v.specular & (dr.max(beta) > 0)
        return v.si.spawn_ray(v.si.to_world(wo)), beta, cont, reflect

    def _vertex(self, scene, plan: ScenePlan, ray, active, depth, coherent) -> _Vertex:
        """Intersect ``ray``, then the direct light and specular branches at its hit."""
        # --- Intersection (the backend) and Mitsuba's shared surface interaction ---
        cost = None
        if self.cutoff > 0.0:
            ray = mi.Ray3f(ray)
            ray.maxt = dr.minimum(ray.maxt, self.cutoff)
        if self.complexity:
            pi, cost = self.backend.intersect_cost(scene, ray, active, coherent=coherent)
        else:
            pi = self.backend.intersect(scene, ray, active, coherent=coherent)
        si = pi.compute_surface_interaction(ray, mi.RayFlags.All, active)
        hit = active & si.is_valid()
        reg = dr.reinterpret_array(mi.UInt32, si.shape)
        mat = dr.gather(mi.UInt32, plan.shape_material, reg, hit)
        kind = dr.gather(mi.UInt32, plan.kind, mat, hit)
        cos_i = mi.Frame3f.cos_theta(si.wi)
        sig = None
        if self.hit_signature:
            sig = dr.select(hit, pi.shape_index * 2654435761 + pi.prim_index + 1, mi.UInt32(0))

        # --- Direct light from point lights, through shadow rays (diffuse vertices) ---
        L = mi.Color3f(0.0)
        if plan.shadow:
            diffuse = hit & (kind == DIFFUSE) & (depth + 1 < self.max_depth)
            albedo = dr.gather(mi.Color3f, plan.albedo, mat, diffuse)
            if plan.texture:
                # Textured reflectance through the BSDF's own lookup (one virtual call over
                # the scene's BSDFs); constant ones come from the table above.
                textured = diffuse & dr.gather(mi.Bool, plan.textured, mat, diffuse)
                albedo = dr.select(textured, si.bsdf().eval_diffuse_reflectance(si, textured),
                                   albedo)
            for light in plan.lights:
                ds, Li = light.sample_direction(si, mi.Point2f(0.5, 0.5), diffuse)
                cos_o = mi.Frame3f.cos_theta(si.to_local(ds.d))
                lit = diffuse & (cos_i > 0) & (cos_o > 0) & (ds.pdf > 0)
                if self.complexity:
                    blocked, c = self.backend.occluded_cost(scene, si.spawn_ray_to(ds.p), lit)
                    cost = cost + c
                else:
                    blocked = self.backend.occluded(scene, si.spawn_ray_to(ds.p), lit)
                if self.hit_signature:
                    sig = sig * 3 + dr.select(lit, dr.select(blocked, mi.UInt32(2), mi.UInt32(1)),
                                              mi.UInt32(0))
                L += dr.select(lit & ~blocked, albedo * dr.inv_pi * cos_o * Li, 0.0)

        # --- Specular branches: mirror reflection, dielectric reflection / refraction ---
        zero3 = mi.Vector3f(0.0)
        specular, R = mi.Bool(False), mi.Float(0.0)
        wo_r, w_r, wo_t, w_t = zero3, mi.Color3f(0.0), zero3, mi.Color3f(0.0)
        if plan.bounce:
            wo_r = mi.reflect(si.wi)
            mirror = hit & (kind == CONDUCTOR)
            ctx = mi.BSDFContext()
            for m in plan.materials:
                if m.kind == CONDUCTOR:
                    sel = mirror & (mat == m.index)
                    _, weight = m.bsdf.sample(ctx, si, 0.0, mi.Point2f(0.5, 0.5), sel)
                    w_r = dr.select(sel, weight, w_r)
            specular = mirror
            R = dr.select(mirror, 1.0, 0.0)
            if plan.refraction:
                glass = hit & (kind == DIELECTRIC)
                eta = dr.gather(mi.Float, plan.eta, mat, glass)
                fresnel = fresnel_schlick if self.fresnel == "schlick" else fresnel_exact
                F, cos_t, _, eta_ti = fresnel(cos_i, dr.select(glass, eta, 1.5))
                R = dr.select(glass, F, R)
                w_r = dr.select(glass, dr.gather(mi.Color3f, plan.spec_r, mat, glass), w_r)
                w_t = dr.select(glass, dr.gather(mi.Color3f, plan.spec_t, mat, glass), w_t)
                wo_t = mi.refract(si.wi, cos_t, eta_ti)
                specular = specular | glass
        return _Vertex(si, hit, L, specular, R, wo_r, w_r, wo_t, w_t, sig, cost)

    def to_string(self):
        return (f"WhittedIntegrator[backend={self.backend_name}, resolution={self.resolution}, "
                f"max_depth={self.max_depth}, fresnel={self.fresnel}, "
                f"split_depth={self.split_depth}, specialize={self.specialize}, "
                f"cutoff={self.cutoff}]")


def register() -> None:
    """Register ``apit_whitted`` with Mitsuba for the current variant (idempotent)."""
    mi.register_integrator("apit_whitted", lambda props: WhittedIntegrator(props))
