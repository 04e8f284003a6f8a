"""Reports state only what their run measured (issue 12, item 1): the Table 1 and accuracy
discussions are generated from the json they discuss, so a rerun cannot leave a stale
number, and every backend present in the json gets its columns and lines; the README's
per-ray walk figures say what they count and equal the benchmark's json.

The study scripts run as commands (``--markdown-only``, on copies of the committed json in
a temporary folder); the tests import nothing from ``experiments/``.
"""
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REPORTS = ROOT / "reports"


def markdown_only(script, files, tmp_path, edit=None):
    """Copy ``files`` from reports/ into ``tmp_path``, let ``edit(records)`` change the
    first one, run ``script --markdown-only --out tmp_path``; returns the folder."""
    for f in files:
        shutil.copy(REPORTS / f, tmp_path / f)
    if edit:
        recs = json.loads((tmp_path / files[0]).read_text())
        edit(recs)
        (tmp_path / files[0]).write_text(json.dumps(recs))
    subprocess.run([sys.executable, str(ROOT / "experiments" / script), "--markdown-only",
                    "--out", str(tmp_path)], check=True, cwd=ROOT, capture_output=True)
    return tmp_path


def test_committed_table1_discussion_is_what_its_json_gives(tmp_path):
    """The committed discussion equals the one generated from the committed
    table1.json / figure6.json: no number in it is stale."""
    out = markdown_only("table1.py", ["table1.json", "figure6.json"], tmp_path)
    assert (out / "table1_discussion.md").read_text() == \
        (REPORTS / "table1_discussion.md").read_text()
    assert (out / "table1_discussion.md").read_text() in (REPORTS / "table1.md").read_text()


def _cell(recs, scene, backend, n):
    return next(r for r in recs if r["scene"] == scene and r["backend"] == backend
                and r["resolution"] == n)


def test_table1_discussion_follows_the_json_and_every_backend_in_it(tmp_path):
    """Change the json (the bunny's A-PIT twice as fast at N = 64, its mean tree height
    1.234; a backend no label knows, ``apit_next`` at 3/4 of the A-PIT's time): the table and the
    discussion show the new speed-up, the new height, and ``apit_next``'s columns and
    lines, computed from the changed records."""
    added = []

    def edit(recs):
        r = _cell(recs, "paper_bunny", "apit", 64)
        r["ms_per_frame_median"] /= 2
        r["structure"]["mean_height"] = 1.234
        for x in [x for x in recs if x["backend"] == "apit"]:
            y = json.loads(json.dumps(x))
            y["backend"] = "apit_next"
            y["ms_per_frame_median"] = 0.75 * x["ms_per_frame_median"]
            added.append(y)
        recs.extend(added)

    out = markdown_only("table1.py", ["table1.json", "figure6.json"], tmp_path, edit)
    recs = json.loads((out / "table1.json").read_text())
    disc = (out / "table1_discussion.md").read_text()
    table = (out / "table1.md").read_text()
    ab = _cell(recs, "paper_bunny", "abuffer", 64)["ms_per_frame_median"]
    ap = _cell(recs, "paper_bunny", "apit", 64)["ms_per_frame_median"]
    fast = _cell(recs, "paper_bunny", "apit_next", 64)["ms_per_frame_median"]
    bunny = next(line for line in disc.splitlines() if line.startswith("- **Bunny"))
    assert f"A-PIT {ab / ap:.2f} / " in bunny
    assert f"`apit_next` {ab / fast:.2f} / " in bunny
    assert "mean tree height 1.23 / " in bunny
    assert "`apit_next` ms" in table and "`apit_next` / A-Buffer speed-up" in table
    assert "Target (`apit_next` at least 2x" in disc


def test_committed_accuracy_discussion_is_what_its_json_gives(tmp_path):
    """The same for the accuracy study: committed discussion = generated from accuracy.json."""
    out = markdown_only("accuracy.py", ["accuracy.json"], tmp_path)
    assert (out / "accuracy_discussion.md").read_text() == \
        (REPORTS / "accuracy_discussion.md").read_text()


def test_accuracy_discussion_follows_the_json(tmp_path):
    """The Armadillo's fastest resolution moved to N = 256 in the json: the discussion says
    so, with that time."""
    def edit(recs):
        for r in recs:
            if r["phase"] == "knobs" and r["scene"] == "paper_armadillo" and \
                    r["knob"] == "resolution" and r["value"] == 256:
                r["ms_per_frame"] = 50.0

    out = markdown_only("accuracy.py", ["accuracy.json"], tmp_path, edit)
    disc = (out / "accuracy_discussion.md").read_text()
    line = next(x for x in disc.splitlines() if x.startswith("- armadillo `apit`, *A-Buffer resolution*"))
    assert "fastest at N = 256" in line and " / 50 ms" in line


def test_readme_walk_figures_say_what_they_count_and_match_the_benchmark():
    """The README's per-ray figures for the bunny box (incoherent rays, N = 128, ``pit``)
    are the benchmark json's counter means, and are not called loop iterations."""
    text = (ROOT / "README.md").read_text()
    flat = " ".join(text.split())
    assert "steps of the walk's loop" not in flat
    m = re.search(r"crosses (\d+) frusta, visits (\d+) tree nodes and examines (\d+) "
                  r"fragments, for ([\d.]+) triangle tests", flat)
    assert m, "the README's per-ray walk figures"
    data = json.loads((REPORTS / "bench_queries.json").read_text())
    recs = data["records"] if isinstance(data, dict) else data
    r = next(r for r in recs if r["mesh"] == "bunny" and r["ray_set"] == "incoherent"
             and r["method"] == "pit" and r["resolution"] == 128)
    c = r["mean_counters"]
    assert [int(m.group(i)) for i in (1, 2, 3)] == [round(c["frusta"]), round(c["nodes"]),
                                                    round(c["fragments"])]
    assert float(m.group(4)) == pytest.approx(c["tests"], abs=0.05)
