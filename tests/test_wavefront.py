"""The wavefront form of ``apit_whitted`` (``loop='wavefront'``, :mod:`apit_mitsuba.integrator.wavefront`)
against the megakernel (``loop='symbolic'``), the independent reference here: both forms
follow the same paths with the same random numbers, so with the same seed the frames and
their hit signatures (every hit, shadow answer and branch choice of every path) must be
equal bit for bit for the project's own backends (their answer for a ray does not depend on
which rays share its SIMD packet); a difference there means a path that took another branch,
drew another random number, or lost a contribution.

The ``mitsuba`` (Embree) backend is held to less, because Embree is not ours to pin down: its
kernels are chosen at run time for the CPU's instruction set (SSE, AVX2, AVX-512), and its
packet traversal switches to single-ray traversal when few lanes of a packet are active, which
the wavefront's compaction changes. Measured equal bit for bit on one CPU (2026-12-16); on
another, a ray at an edge or a tie may round the other way. So for ``mitsuba``: at most 1 %
of the pixels (and at least one) may have paths that found other hits, and every pixel whose
hits agree must agree to float rounding (a lost contribution is far larger).

The scenes cover what the wavefront must keep: delta chains of different lengths (the
built-in scene: glass and mirrors, point lights), rough / plastic / thin-dielectric
materials with an environment map and MIS (``env_materials``), an area light
(``cornell``), instances, unbounded paths with Russian roulette, and the complexity AOV.
"""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import numpy as np
import pytest

import mitsuba as mi

from apit_mitsuba import scenes
from apit_mitsuba.integrator.render import make_integrator


def _frames(scene, backend, spp=2, seed=5, **kw):
    out = {}
    for loop in ("symbolic", "wavefront"):
        integ = make_integrator(backend, resolution=16, loop=loop, hit_signature=True, **kw)
        out[loop] = (np.array(mi.render(scene, integrator=integ, spp=spp, seed=seed)), integ)
    return out


#: The ``mitsuba`` backend's allowance (module docstring): pixels whose paths found other hits
#: in one form than in the other, and the difference allowed where every hit agrees.
EMBREE_DIFFERING_PIXELS = 0.01
EMBREE_ROUNDING = 1e-5


def _assert_same(frames, what, spp=2, backend=None):
    (a, _), (b, integ) = frames["symbolic"], frames["wavefront"]
    assert a.shape == b.shape
    assert np.isfinite(b).all(), f"{what}: NaN or inf in the wavefront frame"
    assert float(a[..., :3].max()) > 0, f"{what}: black frame"
    sig_a, sig_b = a[..., 3], b[..., 3]
    differ = int(np.count_nonzero(sig_a != sig_b))
    if backend == "mitsuba":
        allowed = max(1, int(EMBREE_DIFFERING_PIXELS * sig_a.size))
        assert differ <= allowed, (f"{what}: {differ} pixels whose paths found other hits, "
                                   f"{allowed} allowed for Embree's rounding")
        same = sig_a == sig_b
        err = float(np.abs(a - b)[same].max())
        scale = max(float(np.abs(a[..., :3]).max()), 1.0)
        assert err <= EMBREE_ROUNDING * scale, (
            f"{what}: frames differ by {err} where every hit agrees")
    else:
        assert differ == 0, f"{what}: {differ} pixels whose paths found other hits"
        assert np.array_equal(a, b), (f"{what}: frames differ, max |diff| "
                                      f"{float(np.abs(a - b).max())}")
    sizes = integ.wavefront_sizes
    pixels = a.shape[0] * a.shape[1]
    assert sizes[0] == pixels * spp, f"{what}: the first bounce traced {sizes[0]} paths"
    assert all(x >= y for x, y in zip(sizes, sizes[1:])), sizes


@pytest.mark.parametrize("backend", ["mitsuba", "apit", "abuffer", "apit_fast"])
def test_wavefront_equals_megakernel_on_the_builtin_scene(backend):
    scene = scenes.load_scene("default", 24)
    frames = _frames(scene, backend)
    _assert_same(frames, f"default / {backend}", backend=backend)
    # Glass and mirrors: paths end at different depths, so the wavefront shrinks.
    assert len(frames["wavefront"][1].wavefront_sizes) >= 3
    # The wavefront's evaluated queries let the fast walk refill its lanes; the megakernel's
    # symbolic ones cannot.
    if backend == "apit_fast":
        assert frames["wavefront"][1].backend._query_kw() == {"refill": True}
        assert frames["symbolic"][1].backend._query_kw() == {}


@pytest.mark.parametrize("name", ["env_materials", "cornell", "instances"])
@pytest.mark.parametrize("backend", ["mitsuba", "apit_fast"])
def test_wavefront_equals_megakernel_on_stock_scenes(name, backend):
    scene = scenes.load_scene(name, 20)
    _assert_same(_frames(scene, backend), f"{name} / {backend}", backend=backend)


def test_wavefront_with_russian_roulette_and_complexity():
    """Unbounded paths (``max_depth = -1``): the roulette draws must come in the same order;
    the complexity AOV (frusta + fragments of every ray) sums the same costs."""
    scene = scenes.load_scene("default", 20)
    frames = _frames(scene, "apit", spp=2, max_depth=-1, rr_depth=2, complexity=True)
    _assert_same(frames, "default / apit / max_depth -1")
    assert float(frames["wavefront"][0][..., 4].max()) > 0     # the complexity channel


def test_wavefront_rejects_the_split():
    # mi.load_dict reports the plugin's ValueError as a RuntimeError with its message.
    with pytest.raises((ValueError, RuntimeError), match="split_depth must be 0"):
        make_integrator("mitsuba", loop="wavefront", split_depth=1)


@pytest.mark.parametrize("sampler", ["stratified", "ldsampler"])
def test_wavefront_equals_megakernel_with_other_samplers(sampler):
    """Samplers that count dimensions (not only the independent one) give each film sample
    the same numbers in both forms: the wavefront draws at the film's width, in the
    megakernel's order."""
    d = scenes.scene_dict("env_materials", 16)
    d["sensor"] = dict(d["sensor"], sampler={"type": sampler, "sample_count": 4})
    scene = mi.load_dict(d)
    _assert_same(_frames(scene, "mitsuba", spp=4, max_depth=-1, rr_depth=2),
                 f"env_materials / {sampler}", spp=4, backend="mitsuba")


def test_cli_renders_with_the_wavefront_loop(tmp_path):
    """``apit render --loop wavefront`` writes the megakernel's image; with the split it
    is one line naming both options and exit 2."""
    from apit_mitsuba.cli import main as cli_main
    from apit_mitsuba.comparison.images import read_image

    out = {}
    for loop in ("symbolic", "wavefront"):
        path = tmp_path / f"{loop}.exr"
        assert cli_main(["render", "default", "--film", "16x16", "--spp", "2", "--backend",
                         "apit", "--resolution", "16", "--loop", loop, "-o", str(path),
                         "--quiet", "--no-full-kernel"]) == 0
        out[loop] = read_image(path)
    assert np.array_equal(out["symbolic"], out["wavefront"])
    assert cli_main(["render", "default", "--loop", "wavefront", "--split-depth", "1"]) == 2


def test_wavefront_with_analytic_shapes_cutoff_and_options():
    """The integrator's other options go through the wavefront unchanged: an analytic glass
    sphere traced as a tessellated mesh, the paper's cut-off, exact Fresnel, no MIS."""
    T = mi.ScalarTransform4f
    scene = mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 45,
                   "to_world": T().look_at(origin=[0, 1, 4], target=[0, 0.5, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 20, "height": 16,
                            "rfilter": {"type": "box"}}},
        "ball": {"type": "sphere", "center": [0, 0.6, 0], "radius": 0.5,
                 "bsdf": {"type": "dielectric"}},
        "floor": {"type": "rectangle", "to_world": T().rotate([1, 0, 0], -90).scale(3),
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "checkerboard"}}},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": [0.6, 0.7, 0.9]}},
        "sun": {"type": "point", "position": [1, 3, 2], "intensity": {"type": "rgb", "value": 8}},
    })
    frames = _frames(scene, "apit_fast", tessellate=1e-2, cutoff=6.0, fresnel="exact",
                     mis=False)
    _assert_same(frames, "tessellated sphere / apit_fast / cutoff")
