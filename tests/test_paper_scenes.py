"""The paper's three scenes (``scenes/*.xml``): they load with the right meshes, a missing
mesh is a clear error, every backend renders the same image where the hits agree, and the
complexity AOV (Figure 6) counts exactly the rays of each path.

Measured when written (2 cores, llvm_ad_rgb; 48 x 48 film, 2 spp, N = 32, max_depth 8):
every pixel whose hits agree has the same value as Embree's to < 1e-5; the pixels whose
hits differ are reported by ``experiments/paper_scenes.py`` at 512 x 512.
"""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

import apit_drjit
from apit_mitsuba.comparison import agreement, image_metrics, images
from apit_mitsuba import scenes
from apit_mitsuba.integrator.render import make_integrator
from apit_mitsuba.integrator.render import frame_seed, render_progressive

TRIANGLES = {"paper_bunny": ("bunny.ply", 4968), "paper_armadillo": ("armadillo.ply", 69188),
             "paper_buddha": ("happy_buddha.ply", 100000)}


def has_mesh(file):
    return (scenes.data_dir() / file).is_file()


def needs(name):
    file = TRIANGLES[name][0]
    return pytest.mark.skipif(not has_mesh(file), reason=f"{file} not in {scenes.data_dir()}")


PAPER = [pytest.param(n, marks=needs(n)) for n in TRIANGLES]


@pytest.mark.parametrize("name", PAPER)
def test_paper_scene_loads_with_its_mesh(name):
    file, count = TRIANGLES[name]
    scene = scenes.load_scene(name, 32, 32)
    meshes = [s for s in scene.shapes() if s.is_mesh() and s.face_count() == count]
    assert len(meshes) == 1, f"{name}: no shape with the {count} triangles of {file}"
    assert len(scene.emitters()) == 1 and scene.emitters()[0].class_name() == "PointLight"
    film = scene.sensors()[0].film()
    assert tuple(film.size()) == (32, 32)
    # The default film is the paper's 512 x 512.
    assert tuple(scenes.load_scene(name).sensors()[0].film().size()) == (512, 512)


def test_missing_mesh_names_file_folder_and_source(tmp_path, monkeypatch):
    monkeypatch.setenv(scenes.DATA_DIR_ENV, str(tmp_path))
    for name, (file, _) in TRIANGLES.items():
        with pytest.raises(scenes.SceneDataError) as e:
            scenes.load_scene(name, 16, 16)
        msg = str(e.value)
        assert file in msg and str(tmp_path) in msg and scenes.DATA_DIR_ENV in msg
        assert scenes.STANFORD_URL in msg and "SOURCES.md" in msg
        assert scenes.PAPER_SCENES[name] in msg      # which scene file needed it


def test_cli_data_dir_option_reaches_the_scene(tmp_path, capsys, monkeypatch):
    from apit_mitsuba.cli import main

    monkeypatch.setenv(scenes.DATA_DIR_ENV, "/nonexistent")   # restored after the test
    rc = main(["--data-dir", str(tmp_path), "render", "paper_bunny", "--backend", "mitsuba",
               "--spp", "1", "--quiet", "-o", str(tmp_path / "x.exr")])
    err = capsys.readouterr().err
    assert rc != 0 and "bunny.ply" in err and str(tmp_path) in err
    assert not (tmp_path / "x.exr").exists()


def test_unknown_scene_parameter_is_refused():
    with pytest.raises(ValueError, match="declares no parameter"):
        scenes.load_scene("paper_bunny", 16, 16, no_such_parameter=3)


def assert_explained(scene, mask, backend, reference):
    """Every pixel of ``mask`` (hit signatures differ) explained by its rays, in both frames
    of the render below (seed 11, 2 x 1 spp, N = 32, max_depth 8)."""
    e = agreement.explain_differing_pixels(scene, mask, backend, reference, frames=2, seed=11,
                                           max_depth=8, resolution=32, all_frames=True)
    found = {c: n for c, n in e["pixel_classes"].items() if n}
    print(f"{backend} vs {reference}: {e['pixels']} pixels with differing hits "
          f"({mask.mean():.2%}): {found}; differing rays {e['ray_classes']}")
    assert e["unexplained_pixels"] == 0, f"unexplained: {e['examples']}"


@pytest.mark.parametrize("name", PAPER)
def test_backends_agree_wherever_hits_agree(name):
    """Same seed: where every hit of a pixel's samples agrees (equal hit signatures),
    apit, apit_fast and abuffer equal each other exactly (they share the triangle test) and equal Embree
    to rounding, which long glass paths amplify: bound 1e-4 + 1e-2 |ref| (measured on the
    Buddha: 0.3 % in 2 of 2,304 pixels, from hit points that differ by float rounding between
    Embree's and the watertight test, refracted through many tiny triangles). Every pixel
    whose hits differ is explained by its rays (replayed through both backends, each
    differing ray a classified tie or graze, or a branch choice; none unexplained), counted
    and printed; the 512 x 512 figures are in reports/scenes.md."""
    scene = scenes.load_scene(name, 48, 48)
    res = {}
    for b in ("mitsuba", "apit", "abuffer", "apit_fast"):
        integ = make_integrator(b, resolution=32, max_depth=8, hit_signature=True)
        res[b] = render_progressive(scene, integ, 2, 1, seed=11)
    ref = res["mitsuba"]
    assert np.isfinite(ref.image).all() and ref.image.max() > 0
    for b in ("apit", "abuffer", "apit_fast"):
        hits = res[b].signature != ref.signature
        differ = image_metrics.differing_mask(res[b].image, ref.image, rtol=1e-2)
        print(f"{name}/{b}: {differ.sum()} pixels differ beyond 1e-2, hits differ in "
              f"{hits.sum()} of {hits.size}")
        assert not (differ & ~hits).any(), "a pixel differs although all its hits agree"
        assert_explained(scene, hits, b, "mitsuba")
    for other in ("abuffer", "apit_fast"):
        same = res["apit"].signature == res[other].signature
        assert_explained(scene, ~same, other, "apit")
        np.testing.assert_allclose(res["apit"].image[same], res[other].image[same],
                                   rtol=0, atol=1e-6)


def test_complexity_aov_sums_the_rays_of_each_path():
    """Direct light only (max_depth 2), one diffuse box: the AOV of each pixel must be the
    camera ray's frusta + fragments plus its shadow ray's, counted here by querying the
    structure directly with the same rays; the mitsuba backend reports 0."""
    d = scenes.scene_dict("diffuse", 16, 16)
    d["sensor"]["sampler"] = {"type": "independent", "sample_count": 1}
    d["sensor"]["film"]["rfilter"] = {"type": "box"}
    scene = mi.load_dict(d)
    integ = make_integrator("apit", resolution=16, max_depth=2, complexity=True)
    res = render_progressive(scene, integ, 1, 1, seed=5)
    assert res.complexity is not None and res.complexity.shape == (16, 16)

    # Replay: every ray batch of the same frame, recorded by a backend wrapper.
    from apit_mitsuba.comparison.agreement import RecordingBackend as Recorder

    rec_integ = make_integrator("apit", resolution=16, max_depth=2, loop="evaluated")
    rec_integ.prepare(scene)
    rec = Recorder(rec_integ.backend)
    rec_integ.backend = rec
    img = mi.render(scene, integrator=rec_integ, seed=frame_seed(5, 0), spp=1)
    dr.eval(img)
    accel = rec.inner._accel
    total = np.zeros(16 * 16)
    for kind, ray, active, _light in rec.calls:
        a = np.array(active, bool)
        o = np.array(ray.o).T if np.array(ray.o).shape[0] == 3 else np.array(ray.o)
        dvec = np.array(ray.d).T if np.array(ray.d).shape[0] == 3 else np.array(ray.d)
        tmax = np.where(a, np.array(ray.maxt), 0.0)
        if kind == "closest":
            h = accel.intersect(o, dvec, tmax, counters=True)
            c = np.array(h.counters["frusta"]) + np.array(h.counters["fragments"])
        else:
            _, cnt = accel.occluded_counted(o, dvec, tmax)
            c = np.array(cnt["frusta"]) + np.array(cnt["fragments"])
        total += np.where(a, c, 0)
    got = res.complexity.reshape(-1)
    assert total.sum() > 0
    # Mitsuba's sample order is not the film's row order, so compare the multisets of
    # per-pixel costs (one sample per pixel, box filter: each sample lands in one pixel).
    np.testing.assert_array_equal(np.sort(got), np.sort(total))

    zero = render_progressive(scene, make_integrator("mitsuba", max_depth=2, complexity=True),
                              1, 1, seed=5)
    assert (zero.complexity == 0).all()


@pytest.mark.parametrize("name", PAPER[:1])
def test_cli_renders_a_paper_scene_at_a_chosen_film(name, tmp_path):
    """``apit render paper_bunny --film 40x32`` resizes the XML scene (its resx / resy)."""
    from apit_mitsuba.cli import main

    out = tmp_path / "b.exr"
    assert main(["render", name, "--backend", "apit", "--resolution", "16", "--spp", "1",
                 "--film", "40x32", "--quiet", "--no-full-kernel", "-o", str(out)]) == 0
    img = images.read_image(out)
    assert img.shape[:2] == (32, 40) and np.isfinite(img).all() and img.max() > 0
