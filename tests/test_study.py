"""``apit study``: many scenes, every backend against Embree, one corpus report (issue 16),
embedded and on Dask's own ``LocalCluster``. Tiny films, 2 spp, two backends."""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import json

import numpy as np
import pytest

import mitsuba as mi

from apit_mitsuba import scenes
from apit_mitsuba.cli import main as cli_main
from apit_mitsuba.comparison import study
from apit_mitsuba.integrator.render import make_integrator, render_progressive

BACKENDS = ("mitsuba", "apit")
CAMERA = ('<sensor type="{kind}"><transform name="to_world"><lookat origin="0,0,5" '
          'target="0,0,0" up="0,1,0"/></transform><film type="hdrfilm">'
          '<integer name="width" value="$res"/><integer name="height" value="6"/>'
          '<rfilter type="box"/></film></sensor>')


def corpus(folder):
    """Three scenes and one parameter file (included, so not a scene of its own)."""
    (folder / "sub").mkdir(parents=True)
    (folder / "params.xml").write_text("<scene version='3.0.0'>"
                                       "<default name='res' value='8'/></scene>")
    light = ('<emitter type="point"><point name="position" x="1" y="2" z="3"/>'
             '<rgb name="intensity" value="20"/></emitter>')
    (folder / "box.xml").write_text(
        '<scene version="3.0.0"><include filename="params.xml"/>'
        + CAMERA.format(kind="orthographic") +
        '<shape type="cube" id="box"><bsdf type="diffuse"/></shape>' + light + '</scene>')
    (folder / "sub" / "ball.xml").write_text(
        '<scene version="3.0.0"><default name="res" value="8"/>'
        + CAMERA.format(kind="perspective") + '<shape type="sphere"/>' + light + '</scene>')
    return [folder / "box.xml", folder / "sub" / "ball.xml"]


def check_records(doc, files):
    recs = {r["scene"]: r for r in doc["records"]}
    assert sorted(recs) == sorted(str(f.resolve()) for f in files)
    box = recs[str(files[0].resolve())]
    assert box["status"] == "supported"
    assert box["features"]["shapes"] == {"Mesh": 1} or box["features"]["shapes"] == {"Cube": 1}
    assert box["features"]["sensors"] == {"OrthographicCamera": 1}
    assert box["features"]["triangles"] == 12
    # Against Embree, pixel by pixel: the A-PIT image equals the reference's.
    assert box["backends"]["apit"]["differing_pixels"] == 0
    assert box["backends"]["apit"]["pixels"] == 48
    assert box["backends"]["apit"]["frame_time_vs_embree"] > 0
    ball = recs[str(files[1].resolve())]
    assert ball["status"] == "refused"
    assert "sphere (ball_xml:1:" in ball["refusal"] and "tessellate" in ball["refusal"]
    return recs


def test_find_scenes_skips_included_files(tmp_path):
    files = corpus(tmp_path)
    assert study.find_scenes([tmp_path]) == sorted(f.resolve() for f in files)
    with pytest.raises(FileNotFoundError, match="no_such"):
        study.find_scenes([tmp_path / "no_such"])


def test_study_embedded_report_and_resume(tmp_path):
    """Each scene's record: features, supported or the refusal (naming the sphere and its
    place), differing pixels against Embree; the apit image the study compared equals a
    render of our own on Embree. A rerun skips the scenes done (their records unchanged);
    a new scene in the corpus is the only one rendered."""
    files = corpus(tmp_path / "c")
    lines = []
    doc = study.run_study([tmp_path / "c"], out_dir=tmp_path / "out", backends=BACKENDS,
                          spp=2, resolution=16, progress=lines.append)
    recs = check_records(doc, files)
    assert any("[1/2]" in ln for ln in lines) and any("[2/2]" in ln for ln in lines)
    md = (tmp_path / "out" / "study.md").read_text()
    assert "box.xml" in md and "ball.xml" in md and "refused" in md and "x Embree" in md
    # The reference itself, independently: the orthographic box on Embree is lit.
    scene = scenes.load_scene(str(files[0]))
    img = render_progressive(scene, make_integrator("mitsuba", max_depth=8,
                                                    fresnel="exact"), 2, 1).image
    assert img.mean() > 0.02
    box = recs[str(files[0].resolve())]
    assert abs(box["backends"]["mitsuba"]["mean"] - float(img.mean())) < 1e-6

    lines.clear()
    doc2 = study.run_study([tmp_path / "c"], out_dir=tmp_path / "out", backends=BACKENDS,
                           spp=2, resolution=16, progress=lines.append)
    assert sum("skipped" in ln for ln in lines) == 2
    assert doc2["records"] == doc["records"]
    (tmp_path / "c" / "sub" / "box2.xml").write_text(files[0].read_text().replace(
        "params.xml", "../params.xml"))
    lines.clear()
    doc3 = study.run_study([tmp_path / "c"], out_dir=tmp_path / "out", backends=BACKENDS,
                           spp=2, resolution=16, progress=lines.append)
    assert sum("skipped" in ln for ln in lines) == 2 and len(doc3["records"]) == 3
    assert sum("rendering" in ln for ln in lines) == 1


def test_study_on_a_dask_local_cluster(tmp_path):
    """The same corpus as tasks of Dask's own LocalCluster (in-process workers: quick):
    the same records as the embedded run."""
    from distributed import LocalCluster

    files = corpus(tmp_path / "c")
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster:
        doc = study.run_study([tmp_path / "c"], out_dir=tmp_path / "out", backends=BACKENDS,
                              spp=2, resolution=16, cluster=cluster.scheduler_address,
                              progress=None)
    check_records(doc, files)
    assert doc["cluster"].startswith("inproc://")


def test_study_command(tmp_path, capsys):
    files = corpus(tmp_path / "c")
    assert cli_main(["study", str(files[0]), "--backends", "mitsuba", "apit", "--spp", "1",
                     "--resolution", "16", "--out", str(tmp_path / "out")]) == 0
    doc = json.loads((tmp_path / "out" / "study.json").read_text())
    assert [r["status"] for r in doc["records"]] == ["supported"]
    assert "[1/1]" in capsys.readouterr().out
    assert cli_main(["study", str(tmp_path / "nothing_here"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "nothing_here" in err and len(err.strip().splitlines()) == 1
