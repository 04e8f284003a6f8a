"""The accumulative Whitted integrator (``apit_whitted``), a Mitsuba 3 plugin.

Whitted's rule, per path vertex (docs/apit.md, section 6), asking the BSDF what it is
(``bsdf.flags()``, :mod:`.materials`) and never its class:

- **Emission**: a camera ray, or a ray after delta bounces, that hits an area emitter or
  escapes to the environment adds the emitted radiance (``si.emitter(scene).eval``).
- **Direct light at smooth components** (diffuse, glossy): for each delta light (point, spot,
  directional) one shadow ray, and for each area / environment light one
  ``emitter.sample_direction`` sample (:mod:`.lights`), each weighted by ``bsdf.eval`` of the
  non-delta components and tested through the backend's ``occluded``; with ``mis=true`` also
  one BSDF sample of those components, traced through the backend, that adds the radiance
  of the emitter it hits; the two are combined by the power heuristic, as Mitsuba's
  ``direct`` does. The path does not continue along smooth components.
- **Delta components** (mirror, glass, the coat of ``plastic``): the path follows them. A
  vertex with one delta lobe follows it with its weight; with two (reflection and
  transmission) the BSDF chooses one by its weight (``bsdf.sample`` restricted to the delta
  components: for a dielectric, reflection with probability R), or, for the first
  ``split_depth`` vertices, both branches are taken and weighted (the paper's option). A
  ``Null`` component (``thindielectric``'s transmission, ``mask``) counts as a delta
  transmission straight through. With
  ``fresnel='schlick'`` the paper's Schlick approximation replaces the Fresnel term of the
  smooth ``dielectric`` (:mod:`.fresnel`).

The accumulated sums of the paper (eq. 4 and the corrected eq. 7): with branches chosen at
random the factors R and 1 - R are absorbed into the choice, so a path adds ``beta * I(x_k)``
at each vertex, ``beta`` the product of the delta weights so far.

Intersection goes through :mod:`apit_mitsuba.intersection.backends` only; shading is Mitsuba's own
``compute_surface_interaction`` and BSDF / emitter interfaces, so images differ between
backends only where hits differ.

Depth follows Mitsuba's ``path``: ``max_depth`` counts path segments including the last
(shadow or emitter) one. ``max_depth = 1`` shows emitters only, ``2`` is direct light at
the first hit, every further unit one more delta bounce; ``-1`` is unbounded, with Russian
roulette from ``rr_depth`` on (as ``path``: continue with probability ``min(max(beta),
0.95)``). Bounded paths never play roulette, so the paper's images are deterministic given
their samples.

Radiance scaling by ``eta^2`` at refraction (Mitsuba's dielectric does it in radiance mode)
is not applied, as in the paper (delta lobes are sampled in importance mode); it cancels on
every path that leaves the dielectric again, which is every path that reaches a light
outside it.

Trace-time specialisation: :func:`.plan.plan_scene` inspects the scene once per frame and
the kernel contains only what the scene uses.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import drjit as dr
import mitsuba as mi

from apit_mitsuba.intersection.backends import BACKENDS, IntersectionBackend, make_backend
from .materials import DELTA, DELTA_TRANSMISSION, gather_weight, has_any
from .fresnel import FRESNEL_MODES, fresnel_exact, fresnel_schlick  # noqa: F401
from .wavefront import trace_paths
from .frozen import same_plan
from .plan import ScenePlan, UnsupportedSceneError, plan_scene  # noqa: F401

LOOP_MODES = ("symbolic", "evaluated", "wavefront")
#: The default backend of the integrator and of ``apit render``.
DEFAULT_BACKEND = "apit"

BF = mi.BSDFFlags


def mis_weight(pdf_a, pdf_b):
    """Power heuristic (as Mitsuba's integrators): ``a^2 / (a^2 + b^2)``, 0 where undefined."""
    a2 = dr.square(pdf_a)
    w = a2 / (a2 + dr.square(pdf_b))
    return dr.select(dr.isfinite(w), w, 0.0)


@dataclass
class _Vertex:
    """One path vertex: its hit, what it adds, and what the delta branches need."""
    si: object
    hit: object
    bsdf: object
    L: object           # emission + direct light at this vertex
    delta: object       # Bool: the path may continue along a delta component
    sig: object = None  # UInt32 hash of this vertex's hit and shadow answers (hit_signature)
    cost: object = None  # UInt32 frusta + fragments of this vertex's rays (complexity)


class _AnyVariant(type):
    """``isinstance(x, WhittedIntegrator)`` holds for the integrator of every variant."""

    def __instancecheck__(cls, obj):
        return isinstance(obj, tuple(_CLASSES.values())) or type.__instancecheck__(cls, obj)


class WhittedIntegrator(metaclass=_AnyVariant):
    r"""
    .. _integrator-apit_whitted:

    Accumulative Whitted ray tracing (:monosp:`apit_whitted`)
    ----------------------------------------------------------

    .. pluginparameters::

     * - backend
       - |string|
       - Ray intersection backend: ``mitsuba`` (Embree / OptiX), ``apit`` or ``abuffer``
         (the A-PIT structure and its tree-less baseline), ``apit_fast`` (beyond the paper), or
         ``bruteforce`` (tests). (Default: ``apit``, as ``apit render``)
     * - resolution
       - |int|
       - A-Buffer pixels per cube-face side (ignored by ``mitsuba``). (Default: 128)
     * - center
       - |point|
       - Centre of the A-PIT cube. (Default: the position of the sensor the frame is
         rendered through, ``mi.render``'s ``sensor``: the scene's first by default)
     * - max_depth
       - |int|
       - Longest path in segments, counting the final shadow or emitter segment, as in
         Mitsuba's ``path``: 1 shows emitters only, 2 is direct light, each further unit
         one more delta bounce; ``-1``: unbounded (Russian roulette). (Default: 8)
     * - rr_depth
       - |int|
       - Unbounded paths (``max_depth = -1``) play Russian roulette from this many
         segments on, as Mitsuba's ``path``. Must be >= 1. (Default: 5)
     * - mis
       - |bool|
       - Combine light sampling of area / environment lights with one BSDF sample by
         multiple importance sampling (as Mitsuba's ``direct``); ``false``: light sampling
         only. (Default: ``true``)
     * - fresnel
       - |string|
       - Fresnel term of the smooth ``dielectric``: ``schlick`` (the paper) or ``exact``
         (Mitsuba's own). Other BSDFs always use their own. (Default: ``schlick``)
     * - split_depth
       - |int|
       - Take both delta branches (reflection and transmission, each with its weight) at the
         first ``split_depth`` vertices and sample one branch after that. The kernel grows
         as 2^split_depth. (Default: 0)
     * - specialize
       - |bool|
       - Leave out of the kernel whatever the scene does not need (refraction, shadow rays,
         the bounce loop); ``false`` traces the full kernel, for comparison.
         (Default: ``true``)
     * - loop
       - |string|
       - Form of the bounce loop: ``symbolic`` (one kernel, the megakernel) or
         ``evaluated`` (Dr.Jit's evaluated loop), or ``wavefront`` (one bounce at a time,
         finished paths compacted away: :mod:`apit_mitsuba.integrator.wavefront`; the same image).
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
         the ray then counts as a miss. Shadow rays are not cut. ``0`` (default) turns it
         off.
     * - tessellate
       - |float|
       - Render analytic shapes (``sphere``, ``disk``, ``cylinder``) as triangle meshes whose
         circles lie within this fraction of their radius of the true ones
         (:mod:`apit_mitsuba.intersection.tessellate`), with every backend (``mitsuba`` included, so
         images compare like with like); the integrator traces a copy of the scene with
         the meshes in place of the shapes. ``0`` (default): analytic shapes are an error
         naming them and this option.
     * - complexity
       - |bool|
       - Add an AOV channel ``complexity``: per sample the paper's cost measure (Figure 6),
         frusta crossed plus fragments examined, summed over every ray of the path,
         averaged per pixel. 0 for backends without counters (``mitsuba``).
         (Default: ``false``)

    Scenes: triangle meshes (``rectangle``, ``cube``, ``ply``, ``obj``, in-memory
    ``mi.Mesh``) and instances of shape groups of them; any BSDF (nested ones included);
    any emitter. Analytic shapes need ``tessellate``; media are not rendered. Anything else is an
    :class:`UnsupportedSceneError` from :meth:`prepare`, naming the element and its type.

    .. tabs::

        .. code-tab:: python

            'type': 'apit_whitted',
            'backend': 'apit',
            'resolution': 128,
            'max_depth': 8
    """

    def __init__(self, props: mi.Properties):
        # The variant's base class (this body is copied into one class per variant; a
        # zero-argument super() would name the body, not that class).
        mi.SamplingIntegrator.__init__(self, props)
        self.backend_name = str(props.get("backend", DEFAULT_BACKEND))
        if self.backend_name not in BACKENDS:
            raise ValueError(f"apit_whitted: backend {self.backend_name!r} is not one of "
                             f"{sorted(BACKENDS)}")
        self.resolution = int(props.get("resolution", 128))
        if self.resolution < 1:
            raise ValueError(f"apit_whitted: resolution must be >= 1, got {self.resolution}")
        center = props.get("center", None)
        self.center = None if center is None else np.array(
            [float(center[0]), float(center[1]), float(center[2])])
        self.max_depth = int(props.get("max_depth", 8))
        if self.max_depth == 0 or self.max_depth < -1:
            raise ValueError(f"apit_whitted: max_depth must be >= 1, or -1 for unbounded "
                             f"paths (Russian roulette), got {self.max_depth}")
        self.rr_depth = int(props.get("rr_depth", 5))
        if self.rr_depth < 1:
            raise ValueError(f"apit_whitted: rr_depth must be >= 1, got {self.rr_depth}")
        self.mis = bool(props.get("mis", True))
        self.fresnel = str(props.get("fresnel", "schlick"))
        if self.fresnel not in FRESNEL_MODES:
            raise ValueError(f"apit_whitted: fresnel must be one of {FRESNEL_MODES}, got "
                             f"{self.fresnel!r}")
        self.split_depth = int(props.get("split_depth", 0))
        if self.split_depth < 0:
            raise ValueError(f"apit_whitted: split_depth must be >= 0, got {self.split_depth}")
        self.specialize = bool(props.get("specialize", True))
        self.loop = str(props.get("loop", "symbolic"))
        if self.loop not in LOOP_MODES:
            raise ValueError(f"apit_whitted: loop must be one of {LOOP_MODES}")
        if self.loop == "wavefront" and self.split_depth > 0:
            raise ValueError(f"apit_whitted: loop='wavefront' follows one branch per vertex; "
                             f"split_depth must be 0 with it, got {self.split_depth}")
        self.hit_signature = bool(props.get("hit_signature", False))
        self.complexity = bool(props.get("complexity", False))
        self.cutoff = float(props.get("cutoff", 0.0))
        if not self.cutoff >= 0.0:
            raise ValueError("apit_whitted: cutoff must be >= 0 (0 turns it off)")
        self.tessellate = float(props.get("tessellate", 0.0))
        if not (self.tessellate == 0.0 or 0.0 < self.tessellate < 1.0):
            raise ValueError(f"apit_whitted: tessellate must be in (0, 1) (relative to the "
                             f"radius), or 0 for off; got {self.tessellate}")
        core = _core_backend()
        jit = (mi.variant() or "").split("_")[0]
        if self.backend_name != "mitsuba" and core != jit:
            raise ValueError(
                f"apit_whitted: backend {self.backend_name!r} runs on the A-PIT core, whose "
                f"Dr.Jit backend is {core!r} (APIT_VARIANT), but the Mitsuba variant is "
                f"{mi.variant()!r}: set APIT_VARIANT={jit} before importing apit_mitsuba, "
                f"or use backend 'mitsuba'")
        self._proxy = None      # (scene, tessellated copy) when tessellate > 0
        self._sensor = None     # the sensor of the frame being rendered (see render)
        self.backend: IntersectionBackend = make_backend(
            self.backend_name, resolution=self.resolution, center=self.center)
        # The wavefront form queries evaluated rays outside any symbolic loop.
        self.backend.evaluated_queries = self.loop == "wavefront"
        self.plan: ScenePlan | None = None

    # --- Preparation (Python, before tracing) --------------------------------------------

    def render(self, scene: mi.Scene, sensor=0, seed=0, spp=0, develop=True,
               evaluate=True):
        """Mitsuba's own ``SamplingIntegrator.render``, told first which sensor the frame is
        rendered through (an index into ``scene.sensors()`` or a sensor object, which
        ``mi.render`` passes): the structures are centred on it (the default ``center``),
        also when it is not the scene's own."""
        self._sensor = sensor
        return mi.SamplingIntegrator.render(self, scene, sensor, seed, spp, develop, evaluate)

    def prepare(self, scene: mi.Scene, sensor=None) -> ScenePlan:
        """Plan the kernel for ``scene`` and build (or reuse) the backend's structure, centred
        (by default) on ``sensor`` (an index into ``scene.sensors()`` or a sensor object;
        None: the one :meth:`render` was last given, else the scene's first).

        Raises :class:`UnsupportedSceneError` for what the integrator cannot render.
        :meth:`sample` calls this itself; call it first to time the structure build apart
        and to get errors before ``mi.render``. A plan equal to the last one is not
        replaced: a frozen frame (:mod:`.frozen`) whose plan arrays were new every frame
        would be recorded again (Dr.Jit 1.5 did, at random, 2026-12-19).
        """
        scene = self.traced_scene(scene)
        plan = plan_scene(scene, self.max_depth, self.split_depth, self.specialize,
                          self.fresnel)
        if self.plan is None or not same_plan(self.plan, plan):
            self.plan = plan
        if sensor is None:
            sensor = self._sensor
        self.backend.prepare(scene, self.plan.parts, sensor)
        return self.plan

    def traced_scene(self, scene: mi.Scene) -> mi.Scene:
        """The scene the rays are traced in: ``scene`` itself, or with ``tessellate > 0`` its
        copy with analytic shapes as meshes (made once per scene)."""
        if self.tessellate <= 0.0:
            return scene
        if self._proxy is None or self._proxy[0] is not scene:
            from apit_mitsuba.intersection.tessellate import tessellate_scene

            self._proxy = (scene, tessellate_scene(scene, self.tessellate))
        return self._proxy[1]

    @property
    def left_out(self) -> list:
        """What the last planned kernel left out (empty before the first frame)."""
        return [] if self.plan is None else list(self.plan.left_out)

    # --- Depth rules ----------------------------------------------------------------

    def _below(self, segments, limit_offset: int = 0):
        """``segments + limit_offset < max_depth`` (always true for unbounded paths)."""
        if self.max_depth < 0:
            return True
        return segments + limit_offset < self.max_depth

    def _continues(self, plan, depth):
        """A bounce from vertex ``depth`` can still add something at the next vertex: its
        emission (one segment more) or its direct light (two)."""
        return self._below(depth, 1 if plan.emission else 2)

    # --- Rendering ----------------------------------------------------------------------

    def sample(self, scene: mi.Scene, sampler: mi.Sampler, ray: mi.RayDifferential3f,
               medium: mi.Medium = None, active: mi.Bool = True):
        """Radiance along ``ray``: one accumulative Whitted path (see the module docstring)."""
        if dr.flag(dr.JitFlag.FreezingScope) and self.plan is not None:
            # A frozen frame (:mod:`.frozen`): planned and built outside, just before (a
            # build reads arrays on the host, which a recording must not).
            plan = self.plan
        else:
            plan = self.prepare(scene)
        scene = self.traced_scene(scene)
        ray = self._full_width(ray, sampler)
        # Without Dr.Jit's loop optimisation (``JitFlag.OptimizeLoops``: constant propagation
        # and loop-invariant elimination, which trace a loop's body again once they find a
        # loop variable it does not change): the sampler's state has such a member, and so
        # have the walks' counters, so the bounce loop's whole body (every walk in it) and
        # the counted walks were traced twice, for no faster kernel. Measured 2026-12-20
        # (Intel Xeon, AVX-512, Armadillo 512^2 at N = 128): a frame's tracing took 78 ms
        # with it, 50 ms without, its kernels the same (75-78 ms). The frame is the same
        # bit for bit (``tests/test_trace_once.py`` counts the traces).
        with dr.scoped_set_flag(dr.JitFlag.OptimizeLoops, False):
            if self.loop == "wavefront":
                L, valid, sig, cost = trace_paths(self, scene, plan, sampler, mi.Ray3f(ray),
                                                  mi.Bool(active))
            else:
                L, valid, sig, cost = self._path(scene, plan, sampler, mi.Ray3f(ray),
                                                 mi.Bool(active), 0)
        aovs = [mi.Float(sig >> 8)] if self.hit_signature else []
        if self.complexity:
            aovs.append(mi.Float(cost))
        return L, valid, aovs

    @staticmethod
    def _full_width(ray, sampler):
        """``ray`` with origin and direction one entry per film sample.

        Sensors may give a value shared by all rays (an orthographic camera's direction, a
        ``radiancemeter``'s whole ray: Dr.Jit width 1). The paths start from it as from any
        ray, at the sampler's wavefront width, widened by ``dr.select`` (which keeps the
        sign of a zero component, as ``x + 0`` would not)."""
        width = max(dr.width(ray.o), dr.width(ray.d), sampler.wavefront_size())
        if dr.width(ray.o) == width and dr.width(ray.d) == width:
            return ray
        full = dr.full(mi.Bool, True, width)
        ray = mi.RayDifferential3f(ray)
        ray.o = dr.select(full, ray.o, ray.o)
        ray.d = dr.select(full, ray.d, ray.d)
        return ray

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
        whether its first ray hit anything, its hit signature and its cost.

        The paper's split (the first ``split_depth`` vertices) recurses in Python, one
        vertex at a time; every other path runs from its first vertex on in one symbolic
        loop (:meth:`_bounces`), a camera ray's path from the camera ray on."""
        if plan.split and depth < self.split_depth and plan.bounce \
                and self._continues(plan, depth):
            # --- The paper's split: both delta branches for the first split_depth vertices
            v = self._vertex(scene, plan, sampler, ray, active, depth, coherent=depth == 0)
            L = mi.Spectrum(v.L)
            sig = self._mix(mi.UInt32(2166136261), v.sig)
            cost = v.cost if self.complexity else mi.UInt32(0)
            for wo, w in self._branches(plan, sampler, v):
                sub = v.si.spawn_ray(v.si.to_world(wo))
                L_b, _, sig_b, cost_b = self._path(scene, plan, sampler, sub,
                                                   v.delta & (dr.max(w) > 0), depth + 1)
                L += w * L_b
                sig = self._mix(sig, sig_b)
                cost = cost + cost_b
            return L, v.hit, sig, cost
        if not plan.bounce or not self._continues(plan, depth):
            # --- One vertex, no bounce: no loop
            v = self._vertex(scene, plan, sampler, ray, active, depth, coherent=depth == 0)
            sig = self._mix(mi.UInt32(2166136261), v.sig)
            return mi.Spectrum(v.L), v.hit, sig, v.cost if self.complexity else mi.UInt32(0)
        return self._bounces(scene, plan, sampler, ray, active, depth)

    def _bounces(self, scene, plan, sampler, ray, active, depth: int):
        """:meth:`_path` of a path that samples one branch per vertex, from its first vertex
        ``depth`` on, in one symbolic loop whose every iteration is one vertex: its
        intersection, emission and direct light, then the delta branch it follows.

        A camera ray's first vertex is an iteration of the loop, not a copy of its body
        before the loop (until 2026-12-20): the body, with its walks, is traced once per
        frame instead of twice over (the camera's query and its shadow ray, then the
        bounces'). The first iteration (``depth`` equal to the path's start) tells the
        backend its rays are coherent (a mask, as Mitsuba's ``path`` does), keeps its
        hit as the path's ``valid``, and mixes its branch into the signature as every
        iteration but with ``cont`` not yet applied, as the peeled vertex did: same frames bit
        for bit.

        Loop state is only what the body changes: an unchanged loop variable (a disabled
        AOV's signature, a cost nothing counts) makes Dr.Jit trace the whole body twice,
        every walk in it included. The rays keep their origin, direction and ``maxt``
        (the camera ray's first, then ``spawn_ray``'s infinity); their time (and
        wavelengths) are the first ray's all along, as ``spawn_ray`` copies them."""
        keep_sig = self.hit_signature
        keep_cost = self.complexity and self.backend.counts_cost
        start = depth
        template = mi.Ray3f(ray)
        width = max(dr.width(ray.o), dr.width(ray.d), dr.width(active))
        sig0 = mi.UInt32(2166136261)
        cost0 = mi.UInt32(0)

        def pack(sig, cost):
            """The optional loop state: those of ``sig`` and ``cost`` that are kept."""
            return ((sig,) if keep_sig else ()) + ((cost,) if keep_cost else ())

        def unpack(rest, sig, cost):
            """``(sig, cost)`` from the optional loop state ``rest``; ``sig`` and ``cost``
            where they are not kept."""
            return rest[0] if keep_sig else sig, rest[-1] if keep_cost else cost

        def cond(sampler, o, d, maxt, beta, L, depth, valid, active, *rest):
            return active

        def body(sampler, o, d, maxt, beta, L, depth, valid, active, *rest):
            sig, cost = unpack(rest, None, None)
            first = depth == start
            ray = mi.Ray3f(template)
            ray.o, ray.d, ray.maxt = o, d, maxt
            v = self._vertex(scene, plan, sampler, ray, active, depth, coherent=first)
            L = L + beta * v.L
            valid = dr.select(first, v.hit, valid)
            sig = self._mix(sig, v.sig)
            if keep_cost:
                cost = self._add_cost(cost, v.cost)
            ray, beta, cont, reflect = self._choose(plan, sampler, v, beta)
            sig = self._mix(sig, dr.select(cont | first,
                                           dr.select(reflect, mi.UInt32(1), mi.UInt32(2)),
                                           mi.UInt32(0)))
            cont &= self._continues(plan, depth)
            beta, cont = self._roulette(sampler, beta, cont, depth)
            return (sampler, ray.o, ray.d, ray.maxt, beta, L, depth + 1, valid,
                    cont) + pack(sig, cost)

        state = dr.while_loop(
            (sampler, ray.o, ray.d, mi.Float(ray.maxt),
             dr.full(mi.Spectrum, 1.0, width), dr.zeros(mi.Spectrum, width),
             dr.full(mi.UInt32, depth, width), dr.zeros(mi.Bool, width), mi.Bool(active))
            + pack(sig0, cost0), cond, body, mode=self.loop, label="apit_whitted bounces")
        sig, cost = unpack(state[9:], sig0, cost0)
        return state[5], state[7], sig, cost

    def _roulette(self, sampler, beta, cont, depth):
        """Russian roulette for unbounded paths, as Mitsuba's ``path``: from ``rr_depth``
        segments on, go on with probability ``min(max(beta), 0.95)``."""
        if self.max_depth >= 0:
            return beta, cont
        rr_active = mi.Bool(depth + 1 >= self.rr_depth)
        rr_prob = dr.minimum(dr.max(beta), 0.95)
        survive = sampler.next_1d(cont) < rr_prob
        beta = dr.select(rr_active & cont, beta * dr.rcp(rr_prob), beta)
        return beta, cont & (~rr_active | survive)

    # --- Delta branches -------------------------------------------------------------

    def _schlick(self, plan, v: _Vertex):
        """Lanes at the paper's dielectric under Schlick: (mask, F, refracted wo, weights)."""
        t = plan.tables
        row = dr.reinterpret_array(mi.UInt32, v.bsdf)
        sch = v.delta & dr.gather(mi.Bool, t["schlick"], row, v.delta)
        eta = dr.gather(mi.Float, t["eta"], row, sch)
        F, cos_t, _, eta_ti = fresnel_schlick(mi.Frame3f.cos_theta(v.si.wi),
                                              dr.select(sch, eta, 1.5))
        wo_t = mi.refract(v.si.wi, cos_t, eta_ti)
        spec_r = gather_weight(t["spec_r"], row, sch)
        spec_t = gather_weight(t["spec_t"], row, sch)
        return sch, F, wo_t, spec_r, spec_t

    def _choose(self, plan, sampler, v: _Vertex, beta):
        """Next ray of a sampled path: the BSDF's delta lobes choose by their weight."""
        u = sampler.next_1d(v.delta) if plan.choice else mi.Float(0.5)
        ctx = mi.BSDFContext(mi.TransportMode.Importance)
        ctx.type_mask = DELTA
        bs, w = v.bsdf.sample(ctx, v.si, u, mi.Point2f(0.5, 0.5), v.delta)
        wo = bs.wo
        reflect = has_any(bs.sampled_type, BF.DeltaReflection)
        if plan.schlick:
            sch, F, wo_t, spec_r, spec_t = self._schlick(plan, v)
            r = u <= F
            wo = dr.select(sch, dr.select(r, mi.reflect(v.si.wi), wo_t), wo)
            w = dr.select(sch, dr.select(r, spec_r, spec_t), w)
            reflect = dr.select(sch, r, reflect)
        beta = beta * dr.select(v.delta, w, 0.0)
        cont = v.delta & (dr.max(beta) > 0)
        return v.si.spawn_ray(v.si.to_world(wo)), beta, cont, reflect

    def _branches(self, plan, sampler, v: _Vertex):
        """Both delta branches, ``[(wo_r, w_r), (wo_t, w_t)]`` with their full weights (R and
        1 - R included), for the paper's split."""
        out = []
        lobes = [BF.DeltaReflection] + ([DELTA_TRANSMISSION] if plan.refraction else [])
        # A BSDF choosing among children (blend, mask) needs a random choice to be unbiased.
        u = sampler.next_1d(v.delta) if plan.mixed else mi.Float(0.5)
        for lobe in lobes:
            ctx = mi.BSDFContext(mi.TransportMode.Importance)
            ctx.type_mask = lobe
            bs, w = v.bsdf.sample(ctx, v.si, u, mi.Point2f(0.5, 0.5), v.delta)
            out.append([bs.wo, dr.select(v.delta & (bs.pdf > 0), w, 0.0)])
        if plan.schlick:
            sch, F, wo_t, spec_r, spec_t = self._schlick(plan, v)
            out[0][0] = dr.select(sch, mi.reflect(v.si.wi), out[0][0])
            out[0][1] = dr.select(sch, F * spec_r, out[0][1])
            if plan.refraction:
                out[1][0] = dr.select(sch, wo_t, out[1][0])
                out[1][1] = dr.select(sch, (1.0 - F) * spec_t, out[1][1])
        return [tuple(b) for b in out]

    # --- One vertex -----------------------------------------------------------------

    def _trace(self, scene, ray, active, coherent, cost):
        """Closest hit through the backend (plus its cost for the complexity AOV)."""
        if self.complexity:
            pi, c = self.backend.intersect_cost(scene, ray, active, coherent=coherent)
            return self._settled(pi, cost + c)
        return self._settled(self.backend.intersect(scene, ray, active, coherent=coherent),
                             cost)

    def _occluded(self, scene, ray, active, cost, light=None):
        """Any hit through the backend; ``light``: the delta light the shadow ray goes to."""
        if self.complexity:
            blocked, c = self.backend.occluded_cost(scene, ray, active, light)
            return self._settled(blocked, cost + c)
        return self._settled(self.backend.occluded(scene, ray, active, light), cost)

    def _settled(self, answer, cost):
        """The wavefront form evaluates each query's answer at once: the bounce's later
        kernels (the sampler's masked draws run at the film's width) then read it instead
        of tracing the rays again. The loop forms keep everything in their kernel."""
        if self.loop == "wavefront":
            dr.eval(answer, cost)
        return answer, cost

    @staticmethod
    def _emitted(scene, si, ray, active):
        """Radiance emitted towards the ray's origin by what it hit (the environment where it
        hit nothing)."""
        si = mi.SurfaceInteraction3f(si)
        si.wi = dr.select(si.is_valid(), si.wi, -ray.d)
        return si.emitter(scene, active).eval(si, active)

    def _vertex(self, scene, plan: ScenePlan, sampler, ray, active, depth,
                coherent) -> _Vertex:
        """Intersect ``ray``, then the emission and direct light at its hit."""
        # --- Intersection (the backend) and Mitsuba's shared surface interaction ---
        cost = mi.UInt32(0) if self.complexity else None
        if self.cutoff > 0.0:
            ray = mi.Ray3f(ray)
            ray.maxt = dr.minimum(ray.maxt, self.cutoff)
        pi, cost = self._trace(scene, ray, active, coherent, cost)
        si = pi.compute_surface_interaction(ray, mi.RayFlags.All, active)
        hit = active & si.is_valid()
        bsdf = si.bsdf()
        sig = None
        if self.hit_signature:
            sig = dr.select(hit, pi.shape_index * 2654435761 + pi.prim_index + 1, mi.UInt32(0))

        # --- Emission seen directly or through delta bounces ---
        L = dr.zeros(mi.Spectrum)
        if plan.emission:
            L += self._emitted(scene, si, ray, active)

        flags = bsdf.flags()
        # --- Direct light at the smooth components ---
        if plan.shadow:
            rough = hit & has_any(flags, BF.Smooth) & self._below(depth, 1)
            Ld, sig, cost = self._direct(scene, plan, sampler, si, bsdf, rough, sig, cost)
            L += Ld

        delta = hit & has_any(flags, DELTA) if plan.bounce else mi.Bool(False)
        return _Vertex(si, hit, bsdf, L, delta, sig, cost)

    def _direct(self, scene, plan, sampler, si, bsdf, rough, sig, cost):
        """Direct light through the smooth components of ``bsdf`` at ``si`` (lanes ``rough``)."""
        ctx = mi.BSDFContext()
        ctx.type_mask = BF.Smooth
        L = dr.zeros(mi.Spectrum)

        # --- Delta lights: one shadow ray each ---
        for light in plan.lights.delta:
            ds, Li = light.sample_direction(si, mi.Point2f(0.5, 0.5), rough)
            f = bsdf.eval(ctx, si, si.to_local(ds.d), rough)
            # No shadow ray where nothing would arrive (the BSDF or the light gives 0).
            lit = rough & (ds.pdf > 0) & (dr.max(f * Li) > 0)
            blocked, cost = self._occluded(scene, si.spawn_ray_to(ds.p), lit, cost, light)
            if self.hit_signature:
                sig = sig * 3 + dr.select(lit, dr.select(blocked, mi.UInt32(2), mi.UInt32(1)),
                                          mi.UInt32(0))
            L += dr.select(lit & ~blocked, f * Li, 0.0)

        # --- Area and environment lights: one light sample each ---
        for light in plan.lights.sampled:
            ds, Li = light.sample_direction(si, sampler.next_2d(rough), rough)
            f, pdf_bsdf = bsdf.eval_pdf(ctx, si, si.to_local(ds.d), rough)
            lit = rough & (ds.pdf > 0) & (dr.max(f * Li) > 0)
            blocked, cost = self._occluded(scene, si.spawn_ray_to(ds.p), lit, cost)
            if self.hit_signature:
                sig = sig * 3 + dr.select(lit, dr.select(blocked, mi.UInt32(2), mi.UInt32(1)),
                                          mi.UInt32(0))
            w = mis_weight(ds.pdf, pdf_bsdf) if self.mis else 1.0
            L += dr.select(lit & ~blocked, f * Li * w, 0.0)

        # --- One BSDF sample that may hit an area light or the environment (MIS) ---
        if plan.lights.sampled and self.mis:
            bs, w_bsdf = bsdf.sample(ctx, si, sampler.next_1d(rough), sampler.next_2d(rough),
                                     rough)
            go = rough & (bs.pdf > 0) & (dr.max(w_bsdf) > 0)
            ray_b = si.spawn_ray(si.to_world(bs.wo))
            pi_b, cost = self._trace(scene, ray_b, go, False, cost)
            si_b = pi_b.compute_surface_interaction(ray_b, mi.RayFlags.All, go)
            if self.hit_signature:
                sig = self._mix(sig, dr.select(go & si_b.is_valid(),
                                               pi_b.shape_index * 2654435761 +
                                               pi_b.prim_index + 1, mi.UInt32(0)))
            si_e = mi.SurfaceInteraction3f(si_b)
            si_e.wi = dr.select(si_b.is_valid(), si_b.wi, -ray_b.d)
            emitter = si_e.emitter(scene, go)
            Le = emitter.eval(si_e, go)
            ds_b = mi.DirectionSample3f(scene, si_e, si)
            pdf_light = emitter.pdf_direction(si, ds_b, go)
            L += dr.select(go, w_bsdf * Le * mis_weight(bs.pdf, pdf_light), 0.0)
        return L, sig, cost

    def to_string(self):
        return (f"WhittedIntegrator[backend={self.backend_name}, resolution={self.resolution}, "
                f"max_depth={self.max_depth}, fresnel={self.fresnel}, "
                f"split_depth={self.split_depth}, specialize={self.specialize}, "
                f"cutoff={self.cutoff}, tessellate={self.tessellate}]")


def _core_backend() -> str:
    """The Dr.Jit backend (``llvm`` / ``cuda``) the A-PIT core's arrays live on."""
    import apit_drjit

    return apit_drjit.backend()


def variant_problem(variant: str | None) -> str | None:
    """Why ``apit_whitted`` cannot run in the Mitsuba variant ``variant``, or None if it can.

    It runs in every JIT variant (``llvm_*``, ``cuda_*``: Dr.Jit arrays its kernels and the
    A-PIT core share), RGB, spectral and mono alike: radiance is ``mi.Spectrum`` (3 RGB
    channels, 4 sampled wavelengths carried by each ray, or 1 luminance channel).
    Scalar variants (one ray at a time, no Dr.Jit kernels) and polarized ones (Mueller
    matrices, which the Whitted sums do not rotate between frames) cannot.
    """
    if variant is None:
        return "no Mitsuba variant is set"
    if variant.startswith("scalar_"):
        return (f"the Mitsuba variant {variant!r} is a scalar one; apit_whitted traces "
                f"whole wavefronts as Dr.Jit kernels and needs a JIT variant (llvm_ad_rgb, "
                f"llvm_ad_spectral, llvm_ad_mono, or their cuda_ forms)")
    if "polarized" in variant:
        return (f"the Mitsuba variant {variant!r} is polarized; apit_whitted sums "
                f"unpolarized radiance (its delta chains do not rotate Stokes frames): use "
                f"{variant.replace('_polarized', '')!r}")
    return None


_CLASSES: dict = {}


def integrator_class(variant: str | None = None):
    """The ``apit_whitted`` class of ``variant`` (default: the current one): this module's
    :class:`WhittedIntegrator`'s methods on that variant's ``mi.SamplingIntegrator``
    (Mitsuba's classes differ per variant and nanobind allows one base, so each variant
    gets its own class, made once)."""
    variant = variant or mi.variant()
    if variant not in _CLASSES:
        body = {k: v for k, v in vars(WhittedIntegrator).items()
                if k not in ("__dict__", "__weakref__")}
        _CLASSES[variant] = type("WhittedIntegrator", (mi.SamplingIntegrator,), body)
    return _CLASSES[variant]


def register() -> None:
    """Register ``apit_whitted`` with Mitsuba for the current variant (idempotent).

    In a variant it cannot run in (:func:`variant_problem`) the name is registered too, so
    that loading it is that clear error rather than Mitsuba's "plugin not found".
    """
    variant = mi.variant()
    problem = variant_problem(variant)
    if problem is None:
        cls = integrator_class(variant)
        mi.register_integrator("apit_whitted", lambda props: cls(props))
        return

    def refuse(props):
        raise RuntimeError(f"apit_whitted: {problem}")

    mi.register_integrator("apit_whitted", refuse)
