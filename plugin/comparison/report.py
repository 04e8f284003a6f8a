"""The report: everything measured so far, gathered into ``reports/index.html`` and a twin.

``apit report`` (also the last step of ``apit main``) reads the Markdown files that the
experiments wrote into ``reports/`` (each with its own "how / where measured" text and image
links relative to ``reports/``), in a fixed order (:data:`SECTIONS`, then ``compare*.md``, then
any other ``*.md``), and writes

- ``reports/index.html``: one self-contained page (inline CSS, no network, no server needed;
  open it from the file system), images by relative path. A small inline script marks each
  ``<img>`` with ``data-loaded`` and ``data-natural-width`` once the page has loaded, and
  shows a banner if one failed: that is what the headless-browser test reads back;
- ``reports/README.md``: the same sections concatenated as Markdown (the same relative links).

The header says when the report was assembled, which files it took (with their modification
times) and which known sections are not measured yet; nothing is invented for those. Images
that a section references but that do not exist are listed in the header as missing.

The report opens with *Findings* (:func:`findings`): the study's answer in a few lines,
computed from the JSON records the sections were written from (``table1.json``: frame time
against Embree's per scene and backend; ``accuracy.json``: the error every backend reached at
equal wall time), each figure linked to its section and dated as its record is.
"""
from __future__ import annotations

import html
import json
import re
import time
from html.parser import HTMLParser
from pathlib import Path

#: Known sections in report order: ``(file, title, what writes it)``.
SECTIONS = (
    ("main_job.md", "Main job: the built-in scene with every backend", "`apit main`"),
    ("table1.md", "Paper Table 1: build and render times", "the Table 1 experiment "
                                                           "(`experiments/table1.py`)"),
    ("figure6.md", "Paper Figure 6: complexity images", "`experiments/figure6.py`"),
    ("scenes.md", "The paper's scenes, rendered", "`experiments/paper_scenes.py`"),
    ("accuracy.md", "Accuracy: error against time, hit agreement, side by side with `path`",
     "the accuracy experiment"),
    ("stability.md", "Stability: hard cases for the structure",
     "`experiments/stability.py`"),
    ("bench_queries.md", "Ray query benchmark", "`experiments/bench_queries.py`"),
)
#: Files in ``reports/`` that the report writes itself, never sections.
OUTPUTS = ("README.md", "index.md")

CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 0 auto;
       max-width: 1200px; padding: 1em 2em; line-height: 1.45; color: #1b1b1b; }
header { border-bottom: 2px solid #ccc; margin-bottom: 1.5em; }
nav ol { columns: 2; }
section { border-top: 1px solid #ddd; padding-top: 0.5em; margin-top: 2em; }
.source { color: #555; font-size: 0.9em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; }
img { max-width: 100%; height: auto; }
td img { max-width: 360px; }
code { background: #f4f4f4; padding: 0 0.2em; }
pre { background: #f4f4f4; padding: 0.6em; overflow-x: auto; }
.missing { color: #8a1f11; }
#image-banner { display: none; background: #fdd; border: 1px solid #c00; padding: 0.5em; }
"""

#: Marks every image once the page has loaded (read back by tests/test_report.py).
SCRIPT = """
function apitMarkImages() {
  var imgs = document.images, bad = 0;
  for (var i = 0; i < imgs.length; i++) {
    var ok = imgs[i].complete && imgs[i].naturalWidth > 0;
    imgs[i].setAttribute('data-loaded', ok ? 'yes' : 'no');
    imgs[i].setAttribute('data-natural-width', String(imgs[i].naturalWidth));
    if (!ok) bad++;
  }
  document.documentElement.setAttribute('data-images-checked', String(imgs.length));
  document.documentElement.setAttribute('data-images-failed', String(bad));
  if (bad) {
    var b = document.getElementById('image-banner');
    b.textContent = bad + ' image(s) failed to display: they are marked data-loaded="no".';
    b.style.display = 'block';
  }
}
window.addEventListener('load', apitMarkImages);
"""


# --------------------------------------------------------------------------------------
# Gathering
# --------------------------------------------------------------------------------------

def section_files(reports_dir) -> tuple[list[Path], list[tuple[str, str, str]]]:
    """``(files present in report order, known sections missing)``: :data:`SECTIONS` in
    order, each ``X.md`` followed by its variants ``X_*.md``; then ``compare*.md``; then
    every other ``*.md`` by name. A known section counts as missing when neither ``X.md``
    nor a variant exists."""
    d = Path(reports_dir)
    present, missing = [], []

    def contained(p: Path) -> bool:
        # A file that a section already contains whole (table1.py appends
        # table1_discussion.md to table1.md) would appear twice.
        text = p.read_text(encoding="utf-8", errors="replace").strip()
        return bool(text) and any(text in q.read_text(encoding="utf-8", errors="replace")
                                  for q in present)

    def take(paths) -> int:
        n = 0
        for p in paths:
            if p.name not in OUTPUTS and p not in present and not contained(p):
                present.append(p)
                n += 1
        return n

    for name, title, writer in SECTIONS:
        stem = name[:-3]
        # X.md, then its variants X_*.md (stability_fast.md) right after it.
        found = take([d / name] if (d / name).is_file() else [])
        found += take(sorted(d.glob(f"{stem}_*.md")))
        if not found:
            missing.append((name, title, writer))
    take(sorted(d.glob("compare*.md")))
    take(sorted(d.glob("*.md")))
    return present, missing


def _demote_headings(text: str) -> str:
    """One more ``#`` on every ATX heading outside fenced code (the report has the only H1)."""
    out, fenced = [], False
    for line in text.splitlines():
        if line.lstrip().startswith(("```", "~~~")):
            fenced = not fenced
        if not fenced and re.match(r"#{1,5}\s", line):
            line = "#" + line
        out.append(line)
    return "\n".join(out) + "\n"


class _Links(HTMLParser):
    """Local ``img src`` and ``a href`` targets of an HTML fragment."""

    def __init__(self):
        super().__init__()
        self.images, self.links = [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img" and a.get("src"):
            self.images.append(a["src"])
        elif tag == "a" and a.get("href"):
            self.links.append(a["href"])


def _local(url: str) -> bool:
    return not re.match(r"^[a-z][a-z0-9+.-]*:|^#|^//", url, re.I)


def local_targets(html_text: str) -> tuple[list[str], list[str]]:
    """``(image paths, linked file paths)`` that an HTML text references locally."""
    p = _Links()
    p.feed(html_text)
    strip = (lambda u: u.split("#", 1)[0].split("?", 1)[0])
    return ([strip(u) for u in p.images if _local(u)],
            [strip(u) for u in p.links if _local(u) and strip(u)])


#: How a section states when it was measured ("measured 2026-12-16 13:27 UTC", "Measured on
#: 2026-12-16", "on 2026-12-16 15:41 UTC").
_STATED = re.compile(r"\b(?:[Mm]easured(?: on| between)?|on) (\d{4}-\d{2}-\d{2}(?: \d{2}:\d{2}(?::\d{2})?)?"
                     r"(?: UTC)?)")


def _stamp(path: Path, text: str | None = None) -> str:
    """When a section was measured, as its own text states it (the first date it gives);
    the file's modification time only where the text states none (a fresh checkout gives
    every file the checkout's time, which says nothing about the run)."""
    text = path.read_text(encoding="utf-8", errors="replace") if text is None else text
    m = _STATED.search(text)
    if m:
        return f"measured {m.group(1)}"
    return "file written " + time.strftime("%Y-%m-%d %H:%M UTC",
                                           time.gmtime(path.stat().st_mtime))


# --------------------------------------------------------------------------------------
# Findings
# --------------------------------------------------------------------------------------

def _records(path: Path) -> list:
    """The records of a study's JSON file (a list of dicts); [] when it is absent."""
    if not path.is_file():
        return []
    data = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a JSON list of records, found {type(data).__name__}")
    return data


def equal_time_errors(curves: dict) -> tuple[float, dict]:
    """``(T, {backend: point})`` for one scene's error-against-time curves (``{backend:
    [points with time_s, spp, relmse]}``): T is the longest time every backend reached (but
    at least every backend's first point), and each backend's point is its last one within
    T (its first where none is), as the equal-time crops of ``experiments/accuracy.py``."""
    T = max(min(p[-1]["time_s"] for p in curves.values()),
            max(p[0]["time_s"] for p in curves.values()))
    return T, {b: ([q for q in p if q["time_s"] <= T + 1e-9] or p[:1])[-1]
               for b, p in curves.items()}


def findings(reports_dir) -> list[str]:
    """Markdown lines of the report's opening *Findings*, or [] when no record gives any:
    per scene and backend, the frame time against Embree's (the ``mitsuba`` backend;
    ``table1.json``; with frozen frames where both were measured so) and the relMSE reached at equal wall time (``accuracy.json``, curves),
    each figure linked to its section (``#table1``, ``#accuracy``) with its record's date."""
    d = Path(reports_dir)
    lines = []
    t1 = [r for r in _records(d / "table1.json") if "ms_per_frame_median" in r]
    scenes = list(dict.fromkeys(r["scene"] for r in t1))
    for scene in scenes:
        rows = {r["backend"]: r for r in t1 if r["scene"] == scene}
        ref = rows.get("mitsuba")
        if not ref:
            continue
        parts = []
        for b, r in rows.items():
            if b == "mitsuba":
                continue
            x = r["ms_per_frame_median"] / ref["ms_per_frame_median"]
            frozen = ""
            if "frozen_ms_median" in r and "frozen_ms_median" in ref:
                # the same frames recorded once and replayed (dr.freeze), both backends
                xf = r["frozen_ms_median"] / ref["frozen_ms_median"]
                frozen = f"; frozen frames {xf:.2f}x"
            parts.append(f"`{b}` [{x:.2f}x]({_anchor('table1.md')}) "
                         f"({r['ms_per_frame_median']:.0f} ms{frozen})")
        date = ref.get("machine", {}).get("date", "undated")
        lines.append(f"- **{scene}**, frame time as a multiple of Embree's "
                     f"({ref['ms_per_frame_median']:.0f} ms; measured {date}): "
                     + ", ".join(parts) + ".")
    acc = [r for r in _records(d / "accuracy.json") if r.get("phase") == "curves"]
    for scene in dict.fromkeys(r["scene"] for r in acc):
        rows = {r["backend"]: r for r in acc if r["scene"] == scene and r.get("points")}
        if len(rows) < 2:
            continue
        T, at = equal_time_errors({b: r["points"] for b, r in rows.items()})
        date = next(iter(rows.values())).get("machine", {}).get("date", "undated")
        lines.append(f"- **{scene}**, error at equal time ({T:.1f} s; measured {date}): "
                     + ", ".join(f"`{b}` relMSE [{p['relmse']:.3g}]({_anchor('accuracy.md')}) "
                                 f"at {p['spp']} spp" for b, p in at.items()) + ".")
    if not lines:
        return []
    return ["## Findings", "",
            "Computed from the records the sections below were written from (each figure "
            "links to its section; the date is its run's): how the structures compare with "
            "Embree in frame time, and the error each backend reaches in the same time.", "",
            *lines, ""]


def _anchor(name: str) -> str:
    """The in-page anchor of the section written from ``name`` (as :func:`build_report`)."""
    return "#" + re.sub(r"[^a-z0-9_-]", "-", Path(name).stem.lower())


# --------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------

def build_report(reports_dir="reports") -> dict:
    """Write ``index.html`` and ``README.md`` in ``reports_dir``; returns what went in.

    :returns: ``html``, ``markdown`` (paths written), ``sections`` (file names taken),
        ``not_measured`` (known sections absent), ``images`` (local image paths referenced),
        ``missing_images`` (referenced images that do not exist), ``missing_links`` (linked
        local files that do not exist), ``missing_files`` (both).
    """
    import markdown as md_lib

    d = Path(reports_dir)
    d.mkdir(parents=True, exist_ok=True)
    files, missing = section_files(d)
    assembled = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    titles = {name: title for name, title, _ in SECTIONS}

    bodies, md_parts, images, links = [], [], [], []
    for p in files:
        text = p.read_text(encoding="utf-8", errors="replace")
        demoted = _demote_headings(text)
        body = md_lib.markdown(demoted, extensions=["tables", "fenced_code", "sane_lists"],
                               output_format="html")
        imgs, hrefs = local_targets(body)
        images += imgs
        links += hrefs
        sid = _anchor(p.name)[1:]
        heading = _first_heading(text) or titles.get(p.name, p.stem)
        source = (f'<p class="source">Source: <a href="{html.escape(p.name)}">reports/'
                  f'{html.escape(p.name)}</a>, {_stamp(p, text)}.</p>')
        bodies.append((sid, heading, f'<section id="{sid}">\n{source}\n{body}</section>'))
        md_parts.append(f"<a id=\"{sid}\"></a>\n\n*Source: [reports/{p.name}]({p.name}), "
                        f"{_stamp(p, text)}.*\n\n{demoted}")

    missing_images = sorted({u for u in images if not (d / u).exists()})
    missing_links = sorted({u for u in links if not (d / u).exists()} - set(missing_images))
    missing_files = sorted(set(missing_images) | set(missing_links))
    taken = ", ".join(f"`{p.name}` ({_stamp(p)})" for p in files) or "none"
    found = findings(d)
    found_html = md_lib.markdown("\n".join(found), extensions=["sane_lists"],
                                 output_format="html") if found else ""
    not_measured = [f"`{n}`: {t}; written by {w}" for n, t, w in missing]

    # --- HTML ---
    nav = "".join(f'<li><a href="#{sid}">{html.escape(h)}</a></li>' for sid, h, _ in bodies)
    head_html = [
        "<h1>apit: the report</h1>",
        f"<p>Assembled {assembled} by <code>apit report</code> (<code>plugin/comparison/report.py</code>) "
        f"from the Markdown that each experiment wrote into <code>reports/</code>; every "
        f"section says how and where it was measured. Files taken: "
        f"{_md_inline(taken)}.</p>",
    ]
    if not_measured:
        head_html.append("<p><strong>Not measured yet</strong> (no file in "
                         "<code>reports/</code>):</p><ul>" + "".join(
                             f"<li>{_md_inline(x)}</li>" for x in not_measured) + "</ul>")
    if missing_files:
        head_html.append('<p class="missing"><strong>Missing files</strong> referenced by the '
                         'sections:</p><ul class="missing">' + "".join(
                             f"<li><code>{html.escape(u)}</code></li>" for u in missing_files)
                         + "</ul>")
    if found_html:
        head_html.append(f'<section id="findings">{found_html}</section>')
    head_html.append(f"<nav><ol>{nav}</ol></nav>" if bodies else
                     "<p>No section has been measured yet.</p>")
    page = "\n".join([
        "<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        "<title>apit report</title>", f"<style>{CSS}</style>", f"<script>{SCRIPT}</script>",
        "</head>", "<body>", '<div id="image-banner"></div>', "<header>", *head_html,
        "</header>", *[b for _, _, b in bodies], "</body>", "</html>", ""])
    html_path = d / "index.html"
    html_path.write_text(page, encoding="utf-8")

    # --- Markdown twin ---
    lines = ["# apit: the report", "",
             f"Assembled {assembled} by `apit report` (`plugin/comparison/report.py`) from the Markdown "
             f"that each experiment wrote into `reports/`; every section says how and where "
             f"it was measured. The same content as [index.html](index.html). Files taken: "
             f"{taken}.", ""]
    if not_measured:
        lines += ["**Not measured yet** (no file in `reports/`):", ""]
        lines += [f"- {x}" for x in not_measured] + [""]
    if missing_files:
        lines += ["**Missing files** referenced by the sections:", ""]
        lines += [f"- `{u}`" for u in missing_files] + [""]
    if found:
        lines += ['<a id="findings"></a>', "", *found]
    lines += [f"{i}. [{h}](#{sid})" for i, (sid, h, _) in enumerate(bodies, 1)] + [""]
    md_path = d / "README.md"
    md_path.write_text("\n".join(lines) + "\n" + "\n---\n\n".join(md_parts), encoding="utf-8")

    return {"html": str(html_path), "markdown": str(md_path),
            "sections": [p.name for p in files], "not_measured": [n for n, _, _ in missing],
            "images": sorted(set(images)), "missing_images": missing_images,
            "missing_links": missing_links, "missing_files": missing_files,
            "assembled": assembled, "findings": found}


def _first_heading(text: str) -> str | None:
    m = re.search(r"^#\s+(.+?)\s*#*\s*$", text, re.M)
    return m.group(1).replace("`", "") if m else None


def _md_inline(text: str) -> str:
    """Escape, then turn `code` spans into <code> (the header's only Markdown)."""
    return re.sub(r"`([^`]*)`", r"<code>\1</code>", html.escape(text))
