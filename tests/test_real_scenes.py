"""Real Mitsuba scenes, unchanged (issue 16): each cause of failure found with 22 public
Mitsuba scenes, on a small scene of that kind written here, checked against Mitsuba's own
rendering (its ``path`` integrator, or the ``mitsuba`` / Embree backend on the same rays).

Variant tests (spectral, mono, scalar, ``apit render -m``) run in a subprocess: switching
Mitsuba's variant in this process would change the ``mi.*`` types of every later test.

Measured on this machine (2 shared cores) when written (2026-12-18), ``llvm_ad_spectral``,
16x16, max depth 2, relMSE against a 4096-spp ``path`` reference at 16 / 64 spp (pixels
that see an emitter left out): ``mi.cornell_box()`` 1.56e-3 / 2.96e-4 on every backend
(``path`` 1.53e-3 / 3.56e-4), ``env_diffuse`` 4.03e-2 / 1.02e-2 (``path`` 3.50e-2 /
9.84e-3); mitsuba, apit, abuffer and apit_fast equal to 1e-6 relative. Breaking the MIS
weight (always 1) fails the spectral test.
"""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mitsuba as mi

from apit_mitsuba import scenes
from apit_mitsuba.cli import error_line, main as cli_main
from apit_mitsuba.comparison.images import read_image
from apit_mitsuba.integrator.render import make_integrator, render_progressive
from apit_mitsuba.intersection.tessellate import tessellate_scene

ROOT = Path(__file__).resolve().parents[1]
STRUCTURES = ("apit", "apit_fast")


def path_image(scene, spp=64, max_depth=2, seed=0):
    return np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": "path", "max_depth": max_depth}), spp=spp, seed=seed))


def render(scene, backend, spp=4, max_depth=3, **kw):
    return render_progressive(scene, make_integrator(backend, resolution=16,
                                                     max_depth=max_depth, **kw),
                              spp, spp, seed=1).image


def write(tmp_path, name, body, version="3.0.0"):
    path = tmp_path / name
    path.write_text(f'<scene version="{version}">\n{body}\n</scene>\n')
    return path


CAMERA = ('<sensor type="{kind}">{extra}<transform name="to_world"><lookat origin="0,0,5" '
          'target="0,0,0" up="0,1,0"/></transform><film type="hdrfilm">'
          '<integer name="width" value="{w}"/><integer name="height" value="{h}"/>'
          '<rfilter type="box"/></film></sensor>')


def camera(kind="perspective", w=12, h=10, extra=""):
    return CAMERA.format(kind=kind, w=w, h=h, extra=extra)


# --------------------------------------------------------------------------------------
# A. tessellate beside the file's own integrator; F. inside shape groups
# --------------------------------------------------------------------------------------

def test_tessellate_keeps_the_files_integrator_sensors_emitters_and_ids(tmp_path):
    """Regression: tessellating a file with its own ``<integrator>`` failed on the first try
    ("Only one integrator can be specified per scene": it was copied twice). Now the first
    call works, the same integrator, sensor and emitter objects are in the new scene, the
    sphere's id is kept, and Mitsuba's own ``path`` (the file's integrator) renders the
    tessellated scene like the analytic one (mean within 2 %)."""
    xml = write(tmp_path, "a.xml", '<integrator type="path"><integer name="max_depth" '
                'value="2"/></integrator>' + camera() +
                '<shape type="sphere" id="ball"><bsdf type="diffuse"/></shape>'
                '<emitter type="constant" id="sky"/>')
    scene = scenes.load_scene(str(xml))
    tess = tessellate_scene(scene, 1e-3)
    assert tess is not scene
    assert tess.integrator() is scene.integrator()
    assert tess.sensors()[0] is scene.sensors()[0]
    assert [e.id() for e in tess.emitters()] == ["sky"]
    assert [(s.id(), s.is_mesh()) for s in tess.shapes()] == [("ball", True)]
    a, b = np.array(mi.render(scene, spp=64)), np.array(mi.render(tess, spp=64))
    assert b.mean() > 0.1 and abs(b.mean() / a.mean() - 1) < 0.02
    # And through the command line, as the issue tried it.
    assert cli_main(["render", str(xml), "--tessellate", "1e-3", "--backend", "apit",
                     "--resolution", "16", "--spp", "2", "--quiet", "--no-full-kernel",
                     "-o", str(tmp_path / "a.exr")]) == 0


def test_analytic_shapes_inside_shape_groups_are_tessellated(tmp_path):
    """Regression: a sphere inside a ``shapegroup`` stayed analytic under ``tessellate`` (the
    error then said to tessellate it). Now each instance is made again over a group of
    meshes, with its id and transform: the structures' image equals Embree's on the same
    tessellated scene, and Mitsuba's ``path`` on the analytic original agrees (mean within
    3 %)."""
    xml = write(tmp_path, "f.xml", camera() +
                '<shape type="shapegroup" id="balls"><shape type="sphere">'
                '<float name="radius" value="0.6"/><bsdf type="diffuse"/></shape></shape>'
                '<shape type="instance" id="left"><ref id="balls"/><transform name="to_world">'
                '<translate x="-0.8"/></transform></shape>'
                '<shape type="instance" id="right"><ref id="balls"/><transform '
                'name="to_world"><translate x="0.8"/></transform></shape>'
                '<emitter type="point"><point name="position" x="0" y="3" z="3"/>'
                '<rgb name="intensity" value="20"/></emitter>')
    scene = scenes.load_scene(str(xml))
    with pytest.raises(ValueError, match=r"in shape group 'balls'.*tessellate"):
        make_integrator("apit").prepare(scene)
    tess = tessellate_scene(scene, 1e-3)
    assert sorted(s.id() for s in tess.shapes()) == ["left", "right"]
    ref = render(tess, "mitsuba", max_depth=2)
    for backend in STRUCTURES:
        assert np.allclose(render(tess, backend, max_depth=2), ref, atol=1e-4, rtol=1e-3)
    analytic = path_image(scene, spp=64)
    assert ref.mean() > 0.01 and abs(ref.mean() / analytic.mean() - 1) < 0.03


# --------------------------------------------------------------------------------------
# B. Every sensor Mitsuba ships
# --------------------------------------------------------------------------------------

SENSORS = {
    "perspective": camera("perspective"),
    "thinlens": camera("thinlens", extra='<float name="aperture_radius" value="0.1"/>'
                       '<float name="focus_distance" value="5"/>'),
    # A direction shared by every ray (Dr.Jit width 1): "origins has 120 rays but
    # directions has 1" before.
    "orthographic": camera("orthographic"),
    # Origin and direction shared by every ray.
    "radiancemeter": camera("radiancemeter", w=1, h=1),
    "distant": camera("distant", w=1, h=1),
    "batch": ('<sensor type="batch"><sensor type="perspective"><transform name="to_world">'
              '<lookat origin="0,0,5" target="0,0,0" up="0,1,0"/></transform></sensor>'
              '<sensor type="orthographic"><transform name="to_world"><lookat origin="0,0,5" '
              'target="0,0,0" up="0,1,0"/></transform></sensor><film type="hdrfilm">'
              '<integer name="width" value="16"/><integer name="height" value="8"/>'
              '<rfilter type="box"/></film></sensor>'),
    "irradiancemeter": "",   # attached to a shape below
}


@pytest.mark.parametrize("sensor", sorted(SENSORS))
def test_every_sensor_renders_on_the_structures_as_on_embree(tmp_path, sensor):
    """Each of Mitsuba's sensors: the structure backends give Embree's image (same seed,
    same rays), and the image is lit."""
    meter = ('<sensor type="irradiancemeter"><film type="hdrfilm"><integer name="width" '
             'value="1"/><integer name="height" value="1"/></film></sensor>'
             if sensor == "irradiancemeter" else "")
    xml = write(tmp_path, "s.xml", SENSORS[sensor] +
                '<shape type="cube"><bsdf type="diffuse"/></shape>'
                '<shape type="rectangle"><transform name="to_world"><translate z="2"/>'
                f'</transform>{meter}<bsdf type="diffuse"/></shape>'
                '<emitter type="point"><point name="position" x="1" y="2" z="3"/>'
                '<rgb name="intensity" value="20"/></emitter>'
                '<emitter type="constant"><rgb name="radiance" value="0.2"/></emitter>')
    scene = scenes.load_scene(str(xml))
    ref = render(scene, "mitsuba")
    assert np.isfinite(ref).all() and ref.mean() > 0.05
    for backend in STRUCTURES:
        assert np.allclose(render(scene, backend), ref, atol=1e-4, rtol=1e-3), backend


@pytest.mark.parametrize("backend", STRUCTURES)
def test_backend_widens_a_direction_shared_by_all_rays(backend):
    """The backend on its own (as the ray replay of ``agreement`` calls it): 40 origins and
    one direction of Dr.Jit width 1, with a negative zero component (whose sign must
    survive the widening), give Embree's hits."""
    import drjit as dr
    from apit_mitsuba.intersection import backends

    scene = mi.load_dict({"type": "scene", "cube": {"type": "cube"}})
    xs = np.linspace(-1.5, 1.5, 40)
    ray = mi.Ray3f(mi.Point3f(mi.Float(xs), mi.Float(0.3), mi.Float(4.0)),
                   mi.Vector3f(-0.0, 0.0, -1.0))
    be = backends.make_backend(backend, resolution=16, center=[0, 0, 4])
    be.prepare(scene)
    got = be.intersect(scene, ray, mi.Bool(True))
    ref = scene.ray_intersect_preliminary(ray, coherent=False, active=True)
    assert dr.width(got.t) == 40
    assert np.array_equal(np.array(got.is_valid()), np.array(ref.is_valid()))
    assert np.allclose(np.array(got.t)[np.array(ref.is_valid())],
                       np.array(ref.t)[np.array(ref.is_valid())], atol=1e-5)
    assert np.array(be.occluded(scene, ray, mi.Bool(True))).sum() == \
        np.array(ref.is_valid()).sum()


# --------------------------------------------------------------------------------------
# A scene without shapes
# --------------------------------------------------------------------------------------

def test_scene_without_shapes_renders_on_every_backend():
    """An environment alone: every structure backend renders it (every ray misses), as
    Mitsuba does; the image is the environment's radiance, as Mitsuba's ``path`` gives it."""
    scene = mi.load_dict({"type": "scene", "sensor": scenes.camera(8, 6),
                          "sky": {"type": "constant", "radiance": {"type": "rgb",
                                                                   "value": [0.2, 0.4, 0.6]}}})
    ref = path_image(scene, spp=4)
    for backend in ("mitsuba", "bruteforce") + STRUCTURES:
        img = render(scene, backend)
        assert np.allclose(img, ref, atol=1e-5), backend


# --------------------------------------------------------------------------------------
# C. -D declared in an included file; D. -D width / height; H. -D reaches the integrator
# --------------------------------------------------------------------------------------

def test_defines_declared_in_an_included_file_are_accepted(tmp_path):
    """Regression: ``-D res=... -D spp=...`` was refused when the ``<default>``s sit in an
    included file (a regex read the top file only). Mitsuba's loader decides now: the film
    and the sampler take the values, and a name no file declares is refused naming it."""
    (tmp_path / "params.xml").write_text(
        "<scene version='3.0.0'><default name='res' value='8'/>"
        "<default name='spp' value='4'/></scene>")
    xml = write(tmp_path, "c.xml", '<include filename="params.xml"/>' +
                camera(w="$res", h="$res").replace(
                    "</film>", '</film><sampler type="independent"><integer '
                    'name="sample_count" value="$spp"/></sampler>') +
                '<shape type="cube"><transform name="to_world"><translate z="-2"/></transform>'
                '</shape><emitter type="constant"/>')
    scene = scenes.load_scene(str(xml), res=6, spp=3)
    assert tuple(scene.sensors()[0].film().size()) == (6, 6)
    assert scene.sensors()[0].sampler().sample_count() == 3
    with pytest.raises(scenes.SceneParameterError, match=r"\['nope'\]"):
        scenes.load_scene(str(xml), nope=1)
    out = tmp_path / "c.exr"
    assert cli_main(["render", str(xml), "-D", "res=5", "-D", "spp=2", "--backend", "apit",
                     "--resolution", "8", "--quiet", "--no-full-kernel", "-o", str(out)]) == 0
    info = json.loads(out.with_suffix(".json").read_text())
    # spp from the file's sampler (as mitsuba renders it), set through -D.
    assert info["film"] == [5, 5] and info["spp"] == 2


def test_defines_named_width_and_height(tmp_path):
    """Regression: ``-D width=9 -D height=7`` was a traceback (``load_scene() got multiple
    values for argument 'width'``). The names are the file's."""
    xml = write(tmp_path, "d.xml", '<default name="width" value="4"/>'
                '<default name="height" value="4"/>' + camera(w="$width", h="$height") +
                '<shape type="cube"><transform name="to_world"><translate z="-2"/></transform>'
                '</shape><emitter type="constant"/>')
    assert tuple(scenes.load_scene(str(xml), width=9, height=7).sensors()[0].film().size()) \
        == (9, 7)
    out = tmp_path / "d.exr"
    assert cli_main(["render", str(xml), "-D", "width=9", "-D", "height=7", "--spp", "1",
                     "--backend", "mitsuba", "--quiet", "--no-full-kernel",
                     "-o", str(out)]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["film"] == [9, 7]


def test_define_of_the_files_max_depth_reaches_the_integrator(tmp_path):
    """Regression: ``apit render -D max_depth=2`` rendered at max depth 8 (the file's
    integrator was replaced, ``--max-depth`` kept its default). A diffuse floor seen in a
    mirror, lit by a point light: at max depth 2 the mirror is black (Mitsuba's ``path``
    at max depth 2 agrees, mean within 5 %), at 8 it shows the lit floor."""
    xml = write(tmp_path, "h.xml", '<default name="max_depth" value="8"/>'
                '<integrator type="path"><integer name="max_depth" value="$max_depth"/>'
                '</integrator>' + camera(w=16, h=12) +
                '<shape type="rectangle"><transform name="to_world"><rotate x="1" angle="-90"/>'
                '<scale value="3"/><translate y="-1"/></transform><bsdf type="diffuse"/>'
                '</shape><shape type="rectangle"><transform name="to_world"><scale value="3"/>'
                '<rotate x="1" angle="30"/><translate z="-2"/></transform>'
                '<bsdf type="conductor"/></shape>'
                '<emitter type="point"><point name="position" x="0" y="1" z="1"/>'
                '<rgb name="intensity" value="10"/></emitter>')
    imgs = {}
    for depth in (2, 8):
        out = tmp_path / f"h{depth}.exr"
        assert cli_main(["render", str(xml), "-D", f"max_depth={depth}", "--spp", "16",
                         "--backend", "apit", "--resolution", "16", "--quiet",
                         "--no-full-kernel", "-o", str(out)]) == 0
        info = json.loads(out.with_suffix(".json").read_text())
        assert info["max_depth"] == depth
        imgs[depth] = read_image(out)
    ref2 = path_image(scenes.load_scene(str(xml), max_depth=2), spp=64, max_depth=2)
    assert abs(imgs[2].mean() / ref2.mean() - 1) < 0.05
    assert imgs[8].mean() > 1.2 * imgs[2].mean()


def test_defines_reach_a_files_own_apit_whitted(tmp_path):
    """A file whose integrator is ``apit_whitted`` itself: its parameters, set by ``-D``,
    are the render's where no option says otherwise (the backend here), and an option
    still wins over the file (``--max-depth``)."""
    xml = write(tmp_path, "w.xml", '<default name="b" value="apit"/>'
                '<integrator type="apit_whitted"><string name="backend" value="$b"/>'
                '<integer name="max_depth" value="5"/><integer name="resolution" value="8"/>'
                '</integrator>' + camera(w=6, h=4) +
                '<shape type="cube"><transform name="to_world"><translate z="-2"/></transform>'
                '</shape><emitter type="constant"/>')
    out = tmp_path / "w.exr"
    assert cli_main(["render", str(xml), "-D", "b=mitsuba", "--max-depth", "2", "--spp", "1",
                     "--quiet", "--no-full-kernel", "-o", str(out)]) == 0
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["backend"] == "mitsuba" and info["max_depth"] == 2
    assert info["from_file_integrator"]["backend"] == "mitsuba"


# --------------------------------------------------------------------------------------
# E. Errors name the element: type and file position, one or two lines
# --------------------------------------------------------------------------------------

def test_element_without_id_is_named_by_type_and_file_position(tmp_path, capsys):
    """Regression: shapes without an id were named ``shape ''``. The unnamed sphere of this
    file is on line 3: the CLI's one line says ``sphere (e_xml:3:<column>)``, the column
    as Mitsuba's loader counts it."""
    xml = tmp_path / "e.xml"
    xml.write_text('<scene version="3.0.0">\n' + camera() +
                   '<emitter type="constant"/>\n<shape type="sphere"/>\n</scene>\n')
    rc = cli_main(["render", str(xml), "--backend", "apit", "--spp", "1", "--quiet",
                   "-o", str(tmp_path / "e.exr")])
    err = capsys.readouterr().err
    assert rc == 1 and len(err.strip().splitlines()) == 1, err
    assert "sphere (e_xml:3:" in err and "--tessellate" in err and "''" not in err, err


def test_wrapped_errors_print_their_cause_not_see_above():
    """An error Dr.Jit wraps ("error while performing a custom differentiable operation.
    (see above)", the whole message of the orthographic failure through the CLI) prints
    its cause, in at most two lines, without Mitsuba's source positions."""
    try:
        try:
            raise ValueError("[parser.cpp:12] shape 'x': origins has 8 rays but directions "
                             "has 1")
        except ValueError as inner:
            raise RuntimeError("error while performing a custom differentiable operation. "
                               "(see above)") from inner
    except RuntimeError as e:
        line = error_line(e)
    assert line == "shape 'x': origins has 8 rays but directions has 1"


def test_cli_sensor_and_bad_sensor_index(tmp_path, capsys):
    """``-s 1`` renders the second sensor (its own film size), and a sensor index past the
    last is one line naming the count."""
    xml = write(tmp_path, "s.xml", camera(w=6, h=4) + camera(w=5, h=3) +
                '<shape type="cube"><transform name="to_world"><translate z="-2"/></transform>'
                '</shape><emitter type="constant"/>')
    out = tmp_path / "s.exr"
    assert cli_main(["render", str(xml), "-s", "1", "--spp", "1", "--quiet",
                     "--backend", "apit", "--resolution", "8", "--no-full-kernel",
                     "-o", str(out)]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["film"] == [5, 3]
    capsys.readouterr()
    assert cli_main(["render", str(xml), "-s", "2", "--quiet", "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "2 sensor(s)" in err and len(err.strip().splitlines()) == 1


def test_cli_threads_one_with_a_bitmap_and_restored(tmp_path):
    """``-t 1`` on a scene with an environment map (a bitmap Mitsuba reads): it renders
    (a one-thread pool set before loading made Mitsuba's bitmap I/O wait forever) and
    equals the render with every thread; in-process the thread count is restored."""
    import drjit as dr

    tex = tmp_path / "sky.exr"
    mi.Bitmap(np.full((4, 8, 3), 0.4, np.float32)).write(str(tex))
    xml = write(tmp_path, "t.xml", camera(w=6, h=4) +
                '<shape type="cube"><transform name="to_world"><translate z="-2"/></transform>'
                f'</shape><emitter type="envmap"><string name="filename" value="{tex}"/>'
                '</emitter>')
    imgs = []
    for extra in (["-t", "1"], []):
        out = tmp_path / f"t{len(extra)}.exr"
        r = subprocess.run([sys.executable, "-m", "apit_mitsuba.cli", "render", str(xml),
                            *extra, "--spp", "2", "--backend", "apit", "--resolution", "8",
                            "--quiet", "--no-full-kernel", "-o", str(out)],
                           capture_output=True, text=True, cwd=ROOT, timeout=180)
        assert r.returncode == 0, r.stderr
        imgs.append(read_image(out))
    assert imgs[0].mean() > 0.05 and np.allclose(imgs[0], imgs[1], atol=1e-5)
    before = dr.thread_count()
    assert cli_main(["render", str(xml), "-t", "1", "--spp", "1", "--backend", "mitsuba",
                     "--quiet", "--no-full-kernel", "-o", str(tmp_path / "in.exr")]) == 0
    assert dr.thread_count() == before


# --------------------------------------------------------------------------------------
# G. Spectral and mono variants (subprocess each: the variant stays switched)
# --------------------------------------------------------------------------------------

def run_python(code: str, timeout=600):
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=timeout, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


def result_of(stdout: str):
    """The JSON a script printed after ``RESULT`` (Mitsuba may log to stdout too)."""
    line = next(ln for ln in stdout.splitlines() if "RESULT " in ln)
    return json.loads(line[line.index("RESULT ") + len("RESULT "):])


SPECTRAL_CONVERGENCE = r"""
import json
import apit_mitsuba, mitsuba as mi, numpy as np
mi.set_variant("{variant}")          # the user's choice, after the import
from apit_mitsuba import scenes
from apit_mitsuba.integrator.render import make_integrator, render_progressive
assert mi.variant() == "{variant}"

def relmse(a, ref):
    return float(np.mean((a - ref) ** 2 / (ref ** 2 + 1e-2)))

def path(scene, spp, seed, depth=2):
    return np.array(mi.render(scene, integrator=mi.load_dict(
        {{"type": "path", "max_depth": depth}}), spp=spp, seed=seed))

out = {{}}
box = mi.cornell_box()
box["sensor"]["film"]["width"] = box["sensor"]["film"]["height"] = 16
for name, scene in (("cornell", mi.load_dict(box)),
                    ("env_diffuse", scenes.load_scene("env_diffuse", 16))):
    ref = path(scene, 4096, 12345)
    lit = path(scene, 64, 99, depth=1).reshape(ref.shape[0], ref.shape[1], -1).max(-1) == 0
    ref = ref.reshape(ref.shape[0], ref.shape[1], -1)[lit]
    rows = {{}}
    for backend in {backends}:
        integ = make_integrator(backend, resolution=16, max_depth=2)
        ours = [relmse(render_progressive(scene, integ, spp, spp, seed=10 * spp)
                       .image[lit][:, :ref.shape[1]], ref) for spp in (16, 64)]
        theirs = [relmse(path(scene, spp, 777 + spp).reshape(lit.shape + (-1,))[lit], ref)
                  for spp in (16, 64)]
        rows[backend] = {{"ours": ours, "path": theirs}}
    out[name] = rows
print("RESULT", json.dumps(out))
"""


def test_spectral_variant_converges_to_path_on_every_backend():
    """``mi.set_variant('llvm_ad_spectral')`` after the import (``Plugin "apit_whitted" not
    found!`` before): Mitsuba's own ``mi.cornell_box()`` and an environment-lit scene render
    on every backend and, at max depth 2, converge to Mitsuba's spectral ``path`` as in RGB:
    relMSE against a 4096-spp ``path`` reference falls from 16 to 64 spp by at least 2.5x
    (1/spp would be 4x) and is within 1.5x of ``path``'s own at 64 spp. Pixels that see an
    emitter directly are left out, as in ``test_stock_scenes``."""
    res = result_of(run_python(SPECTRAL_CONVERGENCE.format(
        variant="llvm_ad_spectral", backends=("mitsuba", "apit", "abuffer", "apit_fast"))))
    print("spectral", res)
    for name, rows in res.items():
        for backend, r in rows.items():
            (a16, a64), (_, b64) = r["ours"], r["path"]
            assert a16 / a64 >= 2.5, (name, backend, r)
            assert a64 <= 1.5 * b64, (name, backend, r)
            # The same samples as Embree's render: the same error, to rounding.
            assert np.allclose(r["ours"], rows["mitsuba"]["ours"], rtol=1e-3), (name, r)


def test_mono_variant_renders_like_embree_and_path():
    """``llvm_ad_mono``: one luminance channel (returned as grey RGB); the structure backend
    equals Embree's image and converges to ``path`` like the spectral case (one backend)."""
    res = result_of(run_python(SPECTRAL_CONVERGENCE.format(
        variant="llvm_ad_mono", backends=("mitsuba", "apit"))))
    print("mono", res)
    for name, rows in res.items():
        (a16, a64), (_, b64) = rows["apit"]["ours"], rows["apit"]["path"]
        assert a16 / a64 >= 2.5 and a64 <= 1.5 * b64, (name, rows)
        # The same samples as Embree's render: the same error, to rounding.
        assert np.allclose(rows["apit"]["ours"], rows["mitsuba"]["ours"], rtol=1e-3), rows


def test_scalar_and_polarized_variants_are_clear_errors_and_never_switched():
    """Loading ``apit_whitted`` in a scalar or polarized variant is an error naming the
    variant and the ones that work; the variant stays the user's."""
    code = ("import apit_mitsuba, mitsuba as mi\n"
            "for v in ('scalar_rgb', 'llvm_ad_spectral_polarized'):\n"
            "    mi.set_variant(v)\n"
            "    try:\n"
            "        mi.load_dict({'type': 'apit_whitted'})\n"
            "    except Exception as e:\n"
            "        print(v, mi.variant(), '|', str(e).replace(chr(10), ' '))\n")
    out = run_python(code).strip().splitlines()
    assert len(out) == 2
    assert out[0].startswith("scalar_rgb scalar_rgb |") and "llvm_ad_spectral" in out[0]
    assert out[1].startswith("llvm_ad_spectral_polarized llvm_ad_spectral_polarized |")
    assert "polarized" in out[1].split("|")[1]


def test_cli_variant_option(tmp_path):
    """``apit render -m llvm_ad_spectral`` renders in that variant (its JSON says so, the
    image equals the ``mitsuba`` backend's in the same variant); ``-m scalar_rgb`` is one
    line, exit status 2."""
    xml = write(tmp_path, "m.xml", camera(w=8, h=6) +
                '<shape type="cube"><transform name="to_world"><translate z="-2"/></transform>'
                '<bsdf type="diffuse"/></shape><emitter type="constant"/>')
    outs = {}
    for backend in ("mitsuba", "apit"):
        out = tmp_path / f"{backend}.exr"
        r = subprocess.run([sys.executable, "-m", "apit_mitsuba.cli", "render", str(xml),
                            "-m", "llvm_ad_spectral", "--backend", backend, "--spp", "2",
                            "--resolution", "8", "--quiet", "--no-full-kernel",
                            "-o", str(out)], capture_output=True, text=True, cwd=ROOT,
                           timeout=300)
        assert r.returncode == 0, r.stderr
        assert json.loads(out.with_suffix(".json").read_text())["variant"] == "llvm_ad_spectral"
        outs[backend] = read_image(out)
    assert outs["mitsuba"].mean() > 0.05
    assert np.allclose(outs["apit"], outs["mitsuba"], atol=1e-4, rtol=1e-3)
    r = subprocess.run([sys.executable, "-m", "apit_mitsuba.cli", "render", str(xml),
                        "-m", "scalar_rgb", "--quiet"], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "scalar_rgb" in r.stderr and "Traceback" not in r.stderr


def test_cli_error_inside_a_render_prints_its_cause(tmp_path):
    """An error raised inside ``mi.render`` reaches the CLI wrapped by Dr.Jit ("error while
    performing a custom differentiable operation. (see above)", nothing above): a raw
    bitmap reflectance in a spectral render (Mitsuba refuses to turn it into a spectrum).
    The CLI prints the cause, naming the texture, in at most two lines, no traceback."""
    tex = tmp_path / "tex.exr"
    mi.Bitmap(np.full((4, 4, 3), 0.5, np.float32)).write(str(tex))
    xml = write(tmp_path, "raw.xml", camera(w=8, h=6) +
                '<shape type="cube"><transform name="to_world"><translate z="-2"/></transform>'
                '<bsdf type="diffuse"><texture type="bitmap" name="reflectance">'
                f'<string name="filename" value="{tex}"/><boolean name="raw" value="true"/>'
                '</texture></bsdf></shape><emitter type="constant"/>')
    r = subprocess.run([sys.executable, "-m", "apit_mitsuba.cli", "render", str(xml),
                        "-m", "llvm_ad_spectral", "--backend", "apit", "--spp", "1",
                        "--resolution", "8", "--quiet", "--no-full-kernel",
                        "-o", str(tmp_path / "raw.exr")], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    err = r.stderr.strip()
    assert r.returncode == 1 and 1 <= len(err.splitlines()) <= 2, err
    assert "raw" in err and "spectrum" in err and "see above" not in err, err
    assert "Traceback" not in err
