"""``apit report``: sections in their order, "not measured yet" for the rest, and a page that
headless Chromium displays with every image it references (naturalWidth > 0).

The page marks each ``<img>`` with ``data-loaded`` / ``data-natural-width`` from an inline
script once it has loaded; ``chromium --dump-dom`` prints the DOM after that script ran.
Chromium is Debian's ``chromium`` package (``.ci/run`` installs it); without it these tests
skip and say so.
"""
import apit_mitsuba  # noqa: F401  (first: libLLVM, variant)

import os
import re
import shutil
import subprocess
import warnings
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from apit_mitsuba.comparison import image_metrics as metrics
from apit_mitsuba.comparison import images
from apit_mitsuba.cli import main as cli_main
from apit_mitsuba.comparison.report import SECTIONS, build_report, local_targets

REPO = Path(__file__).resolve().parents[1]
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium():
    env = os.environ.get("APIT_CHROMIUM")
    if env:
        return env if Path(env).is_file() else shutil.which(env)
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


CHROMIUM = find_chromium()
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None, reason=(
        f"no headless browser: APIT_CHROMIUM={os.environ['APIT_CHROMIUM']!r} is not a program"
        if os.environ.get("APIT_CHROMIUM") else
        "no headless browser: none of " + ", ".join(CHROMIUM_NAMES) + " is on PATH") +
    "; install Debian's chromium package (apt-get install chromium), as .ci/run does")


class _Images(HTMLParser):
    def __init__(self):
        super().__init__()
        self.imgs, self.root = [], {}

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.imgs.append(dict(attrs))
        elif tag == "html":
            self.root = dict(attrs)


def displayed_images(html_path: Path, profile: Path) -> tuple[dict, list[dict]]:
    """Open ``html_path`` (file://) in headless Chromium; ``(html attrs, img attrs)``."""
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
           "--disable-extensions", f"--user-data-dir={profile}", "--virtual-time-budget=15000",
           "--dump-dom", html_path.resolve().as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    p = _Images()
    p.feed(proc.stdout)
    assert p.root.get("data-images-checked") is not None, (
        "the page's image check did not run: " + proc.stdout[:500] + proc.stderr[-1000:])
    return p.root, p.imgs


def assert_every_image_displays(reports: Path, built: dict, profile: Path,
                                links_too: bool = True):
    """Every referenced image exists and displays (and, with ``links_too``, every linked
    local file exists; otherwise a missing link is a warning)."""
    assert built["missing_images"] == []
    html_text = Path(built["html"]).read_text()
    srcs, hrefs = local_targets(html_text)
    for u in srcs:
        assert (reports / u).exists(), u
    gone = [u for u in hrefs if not (reports / u).exists()]
    assert gone == built["missing_links"] or sorted(set(gone)) == built["missing_links"]
    if links_too:
        assert gone == []
    elif gone:
        warnings.warn(f"reports/ links to files that do not exist: {gone}")
    # Nothing is fetched from the network: no remote src / href, no external script or style.
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html_text)
    root, imgs = displayed_images(Path(built["html"]), profile)
    assert len(imgs) == len(srcs) == int(root["data-images-checked"])
    bad = [(i.get("src"), i.get("data-natural-width")) for i in imgs
           if i.get("data-loaded") != "yes" or int(i.get("data-natural-width", 0)) <= 0]
    assert not bad, f"images that did not display: {bad}"
    assert root["data-images-failed"] == "0"
    return imgs


def make_reports(d: Path) -> None:
    """A small reports folder: two known sections (one with a table and an SVG plot), a
    comparison written by ``apit compare``, and one unknown section."""
    (d / "main_job").mkdir(parents=True)
    rng = np.random.default_rng(0)
    a = rng.random((24, 32, 3)).astype(np.float32)
    b = np.clip(a + 0.02, 0, 1).astype(np.float32)
    images.write_png(d / "main_job" / "a.png", a)
    images.write_exr(d / "main_job" / "a.exr", a)
    images.write_exr(d / "main_job" / "b.exr", b)
    (d / "main_job.md").write_text(
        "# Main job: a test\n\nHow measured: made up by the test.\n\n| x | y |\n|---|---|\n"
        "| 1 | 2 |\n\n![render](main_job/a.png)\n\n[raw](main_job/a.exr)\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (d / "accuracy").mkdir()
    fig, ax = plt.subplots(figsize=(3, 2))
    ax.loglog([1, 2, 4, 8], [1, 0.7, 0.5, 0.35], "o-")
    fig.savefig(d / "accuracy" / "error_vs_time.svg")
    fig.savefig(d / "accuracy" / "error_vs_time.png", dpi=50)
    plt.close(fig)
    (d / "accuracy.md").write_text(
        "# Accuracy\n\nA plot.\n\n![plot](accuracy/error_vs_time.svg)\n\n"
        "![plot png](accuracy/error_vs_time.png)\n\n```\n# not a heading\n```\n")
    assert cli_main(["compare", str(d / "main_job" / "a.exr"), str(d / "main_job" / "b.exr"),
                     "-o", str(d / "compare_ab"), "--markdown", str(d / "compare_ab.md"),
                     "--json"]) == 0
    (d / "zz_notes.md").write_text("# Notes\n\nAn extra section.\n")
    (d / "stability_fast.md").write_text("# Stability, fast sizes\n\nA variant.\n")
    # Already inside main_job.md (as table1.py appends its discussion): not taken twice.
    (d / "main_job_discussion.md").write_text("How measured: made up by the test.\n")


@needs_chromium
def test_report_from_a_generated_folder_displays_every_image(tmp_path, capsys):
    """Known sections first in their fixed order (a variant X_*.md right after X), then
    compare*.md, then the others; the absent known sections listed as not measured; every
    image displayed in Chromium."""
    reports = tmp_path / "reports"
    make_reports(reports)
    capsys.readouterr()
    assert cli_main(["report", "--reports", str(reports)]) == 0
    built = build_report(reports)
    assert built["sections"] == ["main_job.md", "accuracy.md", "stability_fast.md",
                                 "compare_ab.md", "zz_notes.md"]
    assert set(built["not_measured"]) == {n for n, _, _ in SECTIONS} - {
        "main_job.md", "accuracy.md", "stability.md"}
    html_text = Path(built["html"]).read_text()
    assert "not measured yet" in html_text.lower() and "table1.md" in html_text
    assert "# not a heading" in html_text          # fenced code is not demoted or parsed
    assert metrics.FORMULAS.splitlines()[0] in Path(reports / "compare_ab.md").read_text()
    imgs = assert_every_image_displays(reports, built, tmp_path / "profile")
    assert {i["src"] for i in imgs} == {"main_job/a.png", "accuracy/error_vs_time.svg",
                                        "accuracy/error_vs_time.png", "compare_ab/strip.png",
                                        "compare_ab/error_map.png"}
    twin = Path(built["markdown"]).read_text()
    for target in ("main_job/a.png", "accuracy/error_vs_time.svg", "compare_ab/strip.png"):
        assert f"({target})" in twin


@needs_chromium
def test_a_missing_image_is_reported_and_seen_as_not_displayed(tmp_path):
    """The check can fail: an image link without a file is listed in the report's header,
    ``apit report`` exits 1, and Chromium marks that image data-loaded="no"."""
    reports = tmp_path / "reports"
    reports.mkdir()
    images.write_png(reports / "ok.png", np.full((4, 4, 3), 0.5, np.float32))
    (reports / "scenes.md").write_text("# Scenes\n\n![ok](ok.png) ![gone](gone.png)\n")
    built = build_report(reports)
    assert built["missing_images"] == built["missing_files"] == ["gone.png"]
    assert cli_main(["report", "--reports", str(reports)]) == 1
    root, imgs = displayed_images(Path(built["html"]), tmp_path / "profile")
    by_src = {i["src"]: i for i in imgs}
    assert by_src["ok.png"]["data-loaded"] == "yes"
    assert by_src["gone.png"]["data-loaded"] == "no"
    assert root["data-images-failed"] == "1"


@needs_chromium
def test_report_on_the_real_reports_folder(tmp_path):
    """The report built from the repository's ``reports/`` (in a linked copy, so the test
    writes nothing there) references only images that exist, and every one displays (a link
    to a missing non-image file, e.g. raw data kept out of git, is only a warning)."""
    src = REPO / "reports"
    if not any(src.glob("*.md")):
        pytest.skip("reports/ holds no Markdown section yet")
    dst = tmp_path / "reports"
    shutil.copytree(src, dst, copy_function=os.symlink,
                    ignore=lambda _d, names: [n for n in names if n in ("index.html",
                                                                          "README.md")])
    built = build_report(dst)
    assert built["sections"], "no section taken"
    assert_every_image_displays(dst, built, tmp_path / "profile", links_too=False)


def test_sections_carry_the_date_they_state_not_the_file_time(tmp_path):
    """A fresh checkout gives every report file the checkout's time: the report names the
    date a section states it was measured, and the file time only for a section that
    states none (said as such)."""
    import os

    reports = tmp_path / "reports"
    reports.mkdir()
    (reports / "table1.md").write_text("# Table 1\n\nOne run, measured 2020-01-02 03:04 UTC.\n")
    (reports / "figure6.md").write_text("# Figure 6\n\nNo date here.\n")
    for p in reports.iterdir():
        os.utime(p, (1.7e9, 1.7e9))          # 2023-11-14: neither file's run
    text = Path(build_report(reports)["markdown"]).read_text()
    assert "`table1.md` (measured 2020-01-02 03:04 UTC)" in text
    assert "`figure6.md` (file written 2023-11-14" in text
    assert "*Source: [reports/table1.md](table1.md), measured 2020-01-02 03:04 UTC.*" in text


def test_findings_open_the_report_computed_from_the_records(tmp_path):
    """The report opens with findings computed from the gathered records (numbers worked out
    here by hand): frame time as a multiple of Embree's from table1.json (300 / 50 = 6.00x,
    100 / 50 = 2.00x; frozen frames 60 / 40 = 1.50x), and the relMSE each backend reached at equal time from
    accuracy.json's curves (T = max(min(last times), max(first times)) = max(min(9, 5),
    max(1, 2)) = 5 s: mitsuba's last point within 5 s is 8 spp at 4.8 s, apit's 4 spp at
    5 s), each linked to its section and dated as its record; without records, no
    findings."""
    import json

    reports = tmp_path / "reports"
    reports.mkdir()
    (reports / "table1.md").write_text("# Table 1\n\nmeasured 2020-01-02\n")
    (reports / "accuracy.md").write_text("# Accuracy\n\nmeasured 2020-01-03\n")
    assert build_report(reports)["findings"] == []
    m1, m2 = {"date": "2020-01-02 10:00 UTC"}, {"date": "2020-01-03 11:00 UTC"}
    (reports / "table1.json").write_text(json.dumps([
        {"scene": "s", "backend": "mitsuba", "ms_per_frame_median": 50.0, "machine": m1,
         "frozen_ms_median": 40.0},
        {"scene": "s", "backend": "apit", "ms_per_frame_median": 300.0, "machine": m1},
        {"scene": "s", "backend": "apit_fast", "ms_per_frame_median": 100.0, "machine": m1,
         "frozen_ms_median": 60.0}]))
    pts = lambda spec: [{"spp": n, "time_s": t, "relmse": e} for n, t, e in spec]  # noqa: E731
    (reports / "accuracy.json").write_text(json.dumps([
        {"phase": "curves", "scene": "s", "backend": "mitsuba", "machine": m2,
         "points": pts([(1, 1.0, 0.5), (2, 2.0, 0.25), (4, 4.0, 0.125), (8, 4.8, 0.0625),
                        (16, 9.0, 0.03125)])},
        {"phase": "curves", "scene": "s", "backend": "apit", "machine": m2,
         "points": pts([(1, 2.0, 0.5), (2, 3.5, 0.25), (4, 5.0, 0.125)])}]))
    r = build_report(reports)
    text = "\n".join(r["findings"])
    assert "`apit` [6.00x](#table1) (300 ms)" in text
    # frozen frames where both backends have them: 60 / 40 = 1.50x
    assert "`apit_fast` [2.00x](#table1) (100 ms; frozen frames 1.50x)" in text
    assert "measured 2020-01-02 10:00 UTC" in text and "measured 2020-01-03 11:00 UTC" in text
    assert "equal time (5.0 s" in text
    assert "`mitsuba` relMSE [0.0625](#accuracy) at 8 spp" in text
    assert "`apit` relMSE [0.125](#accuracy) at 4 spp" in text
    md = Path(r["markdown"]).read_text()
    assert md.index("## Findings") < md.index("*Source: [reports/table1.md]")
    page = Path(r["html"]).read_text()
    assert '<section id="findings">' in page and 'href="#table1"' in page
    assert 'id="table1"' in page and 'id="accuracy"' in page
