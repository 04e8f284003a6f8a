"""The wavefront form of ``apit_whitted``'s path loop (``loop='wavefront'``).

The megakernel form (``loop='symbolic'``) traces every bounce of every path in one kernel:
lanes whose path has ended stay in the SIMD packet, idle, until the packet's longest path
ends. The wavefront form runs one bounce at a time, from Python:

1. the live paths' state (ray, throughput ``beta``, signature, cost, and ``lane``: the
   index of the film sample the path belongs to) is evaluated;
2. the rays are intersected and shaded (the integrator's own ``_vertex``: the same
   emission, direct light and shadow rays as the megakernel);
3. what the vertex adds is scatter-added to the sample's radiance at ``lane``;
4. the paths that go on are compacted (``dr.compress``): the next bounce's kernels run on
   live paths only.

It works for every backend (``mitsuba`` included: the comparison stays fair) and gives
the megakernel's image: each film sample draws the same random numbers in the same order
(:class:`CompactSampler` draws at the film's full width, masked to the live lanes, and
gathers; a masked draw does not advance a lane's state), so every path follows the same
rays. Only floating-point rounding may differ between the two kernels.

Each query's answer is evaluated as soon as it is traced (``WhittedIntegrator._settled``),
so the bounce's later kernels (the sampler's masked draws run at the film's full width)
read it instead of tracing again; and the backends are told their queries are evaluated
(``IntersectionBackend.evaluated_queries``), so ``apit_fast`` refills its lanes
(``Accel.intersect(..., refill=True)``), which the megakernel cannot.

Measured on the 2-core CPU (2026-12-16, ``experiments/bench_wavefront.py``,
``reports/bench_wavefront.md``): the form is slower than the megakernel there for
``mitsuba`` (Dr.Jit's LLVM backend already skips finished SIMD packets, and each bounce
pays launches, Python tracing, full-width sampler draws and memory round trips) and pays
for the A-PIT backends only where bounces are expensive (the glass Buddha). Sorting each
bounce's live rays (direction octant, origin Morton code) before tracing, tried the same
day on three scenes, made a frame take 0.87-1.40x the time of the unsorted wavefront with
``apit_fast`` and 0.99-1.07x with ``mitsuba``; it bought nothing and was removed.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

#: FNV offset basis: the hit signature of a path before its first vertex.
SIGNATURE_START = 2166136261


class CompactSampler:
    """A view of ``sampler`` (one lane per film sample, ``width`` lanes) for a compacted
    wavefront whose entry ``k`` belongs to film sample ``lane[k]``.

    ``next_1d`` / ``next_2d`` draw at full width, masked to the lanes present (and active),
    and return the compacted lanes' values: a film sample's sequence of random numbers is
    the same as in the megakernel, whatever the order or the number of live paths.
    ``lane`` must not repeat an index.
    """

    def __init__(self, sampler: mi.Sampler, lane: mi.UInt32, width: int):
        self.sampler = sampler
        self.lane = lane
        self.width = int(width)

    def _full_mask(self, active) -> mi.Bool:
        m = dr.zeros(mi.Bool, self.width)
        value = mi.Bool(active) & dr.full(mi.Bool, True, dr.width(self.lane))
        dr.scatter(m, value, self.lane)
        return m

    def next_1d(self, active=True) -> mi.Float:
        return dr.gather(mi.Float, self.sampler.next_1d(self._full_mask(active)), self.lane)

    def next_2d(self, active=True) -> mi.Point2f:
        return dr.gather(mi.Point2f, self.sampler.next_2d(self._full_mask(active)), self.lane)


def trace_paths(integrator, scene: mi.Scene, plan, sampler: mi.Sampler, ray: mi.Ray3f,
                active: mi.Bool):
    """The integrator's paths for the film samples ``ray`` (one per lane), one bounce at a
    time: ``(L, hit, sig, cost)`` per lane, as the megakernel's ``_path`` returns them.

    ``integrator`` is the :class:`~apit_mitsuba.integrator.whitted.WhittedIntegrator` (its ``_vertex``,
    ``_choose``, ``_roulette``, ``_continues``, ``_mix`` and options). Sets
    ``integrator.wavefront_sizes``: the number of live paths traced at each bounce.
    """
    width = max(dr.width(ray.o), dr.width(ray.d), dr.width(active))
    act = dr.full(mi.Bool, True, width) & active
    L_full = dr.zeros(mi.Spectrum, width)
    hit_full = dr.zeros(mi.Bool, width)
    sig_full = dr.full(mi.UInt32, SIGNATURE_START, width)
    cost_full = dr.zeros(mi.UInt32, width)
    dr.eval(act)

    ray = _widen(ray, width)
    lane = dr.compress(act)
    ray_c = dr.gather(mi.Ray3f, ray, lane)
    beta = dr.full(mi.Spectrum, 1.0, dr.width(lane))
    sig = dr.full(mi.UInt32, SIGNATURE_START, dr.width(lane))
    cost = dr.zeros(mi.UInt32, dr.width(lane))
    depth = 0
    integrator.wavefront_sizes = []
    while dr.width(lane) > 0:
        integrator.wavefront_sizes.append(dr.width(lane))
        dr.schedule(sampler)
        dr.eval(lane, ray_c, beta, sig, cost)
        view = CompactSampler(sampler, lane, width)
        live = dr.full(mi.Bool, True, dr.width(lane))
        v = integrator._vertex(scene, plan, view, ray_c, live, depth, coherent=depth == 0)
        dr.scatter_add(L_full, beta * v.L, lane)
        if depth == 0:
            dr.scatter(hit_full, v.hit, lane)
        sig = integrator._mix(sig, v.sig)
        if integrator.complexity:
            cost = cost + v.cost
        goes_on = integrator._continues(plan, depth)
        # As the megakernel: the first vertex chooses a branch only if a path can go on from
        # it; a later one always chooses, and the depth limit ends the path after that.
        chooses = plan.bounce and (depth > 0 or goes_on)
        if chooses:
            ray_n, beta, cont, reflect = integrator._choose(plan, view, v, beta)
            code = dr.select(reflect, mi.UInt32(1), mi.UInt32(2))
            # The choice at the first vertex is mixed in unconditionally, a later one where
            # the path could go on (0 elsewhere).
            sig = integrator._mix(sig, code if depth == 0 else dr.select(cont, code, 0))
        if chooses and goes_on:
            beta, cont = integrator._roulette(view, beta, cont, depth)
        # Every live path leaves its signature and cost; the ones that go on are compacted.
        _store(integrator, sig_full, cost_full, sig, cost, lane)
        if not (chooses and goes_on):
            break
        # One kernel for the whole bounce (trace, shade, scatters, next rays): what is not
        # evaluated together here would be traced again by each later kernel that reads it.
        dr.schedule(sampler)
        dr.eval(ray_n, beta, cont, sig, cost)
        keep = dr.compress(cont)
        lane = dr.gather(mi.UInt32, lane, keep)
        ray_c = dr.gather(mi.Ray3f, ray_n, keep)
        beta = dr.gather(mi.Spectrum, beta, keep)
        sig = dr.gather(mi.UInt32, sig, keep)
        cost = dr.gather(mi.UInt32, cost, keep)
        depth += 1
    # Evaluated here: Mitsuba's film code must not meet the scatters' pending writes.
    dr.eval(L_full, hit_full, sig_full, cost_full)
    return L_full, hit_full, sig_full, cost_full


def _widen(ray: mi.Ray3f, width: int) -> mi.Ray3f:
    """``ray`` with every field ``width`` lanes wide (a gather needs a full-width source)."""
    zero = dr.zeros(mi.Float, width)
    out = mi.Ray3f(ray)
    out.o = ray.o + zero
    out.d = ray.d + zero
    out.maxt = ray.maxt + zero
    out.time = ray.time + zero
    if mi.is_spectral:
        out.wavelengths = ray.wavelengths + zero   # one set of wavelengths per film sample
    return out


def _store(integrator, sig_full, cost_full, sig, cost, lane):
    """Write the live paths' signature and cost back to their film samples."""
    if integrator.hit_signature:
        dr.scatter(sig_full, sig, lane)
    if integrator.complexity:
        dr.scatter(cost_full, cost, lane)
