"""The stability sweep (issue 6): every case of :mod:`apit_ref.cases` and
:mod:`apit_ref.cases.shading` at full size, on both build methods.

Writes ``reports/stability.json`` (a list of records: ``case, method, criterion, measured,
passed, note``, plus ``group``, the case function, and ``seconds``, the group's run time)
and ``reports/stability.md`` (one table) after every group, so an interrupted run keeps
what it measured; a rerun skips the (group, method) pairs already in the json
(``--fresh`` starts over). Meshes come from ``$APIT_DATA_DIR``.

Run: ``APIT_DATA_DIR=../shared/data/meshes .venv/bin/python experiments/stability.py``
(``--fast``: the reduced sizes of the tests, written to ``reports/stability_fast.*``;
``--only SUBSTRING``: groups whose name contains it).
"""
from __future__ import annotations

import argparse
import datetime
import importlib.metadata as md
import json
import os
import platform
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import apit_drjit  # noqa: E402,F401  (first: chooses libLLVM)
import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

from apit_ref import meshes  # noqa: E402
from apit_ref.cases import shading as shading_cases  # noqa: E402
from apit_ref import cases as stability_cases  # noqa: E402

REPORTS = ROOT / "reports"
GROUPS = [(fn.__name__, fn) for fn in stability_cases.CASES + shading_cases.CASES]

HOW = """\
How the figures were obtained: each row is one criterion of one case, measured by the case
function named in `reports/stability.json` (`group`), in `apit_ref/cases/`
(the core: `apit_drjit.build(...).intersect / occluded` on NumPy rays) or
`apit_ref/cases/shading.py` (renders through `apit_whitted`, backend `apit` (method
`pit`) or `abuffer`, against the `mitsuba` backend and formulas). References: Embree 4 via
`embreex` (float32, robust mode), the float64 brute force of `apit_ref.brute`, or an analytic
answer (rays from strictly inside a closed mesh must hit: winding number 1; t of rays from the
centre of a sphere between its inscribed and circumscribed radius; Fresnel formulas in
float64). "t error" is |t - t_ref| |d| / D with D the scene diagonal. Ray counts and sizes are
in each row. Rays that start on a surface (reference hit within 1e-6 D, or our hit on a
triangle whose plane stays within 1e-6 D of the ray up to the hit) are left out and counted,
as in the test suite. Per-ray costs (frusta, nodes, fragments, tests) are the means of
`intersect(counters=True)`. Rows marked LIMIT are failures that the case explains: what
float32 or an approximation cannot do there."""


def machine() -> str:
    """CPU model, thread count and OS (the same line for every study report)."""
    import os
    import platform

    from _study import cpu_model
    return f"{cpu_model()}, {os.cpu_count()} threads, {platform.system()} {platform.release()}"


def versions() -> str:
    out = [f"Python {platform.python_version()}"]
    for pkg in ("drjit", "mitsuba", "embreex", "numpy"):
        try:
            out.append(f"{pkg} {md.version(pkg)}")
        except md.PackageNotFoundError:
            out.append(f"{pkg} ?")
    return ", ".join(out)


def _cell(x) -> str:
    return str(x).replace("|", "\\|").replace("\n", "<br>")


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')


def _dates(records) -> str:
    """When the rows were measured (a resumed sweep spans several runs)."""
    when = sorted({r.get("measured_at", "?") for r in records})
    return when[0] if len(when) == 1 else (f"rows measured between {when[0]} and {when[-1]} "
                                           f"(each row's time is `measured_at` in the json)")


def write_reports(records, base: Path, fast: bool):
    order = {name: k for k, (name, _) in enumerate(GROUPS)}
    records.sort(key=lambda r: order.get(r.get("group"), len(order)))  # stable: rows keep their order
    base.with_suffix(".json").write_text(json.dumps(records, indent=1) + "\n")
    n_pass = sum(r["passed"] for r in records)
    fails = [r for r in records if not r["passed"]]
    lines = [
        f"# Stability sweep{' (fast sizes)' if fast else ''}", "",
        f"- Machine: {machine()}",
        f"- Dr.Jit variant: {mi.variant()} (JIT backend LLVM); {versions()}",
        f"- Date: {_dates(records)}",
        f"- Meshes: `$APIT_DATA_DIR` = {meshes.data_dir()}",
        f"- Rows: {len(records)}, passed {n_pass}, failed {len(fails)} "
        f"({len({r['case'] for r in records})} cases x methods "
        f"{' / '.join(m for m in stability_cases.METHODS if any(r.get('method') == m for r in records))}"
        f"); run time "
        f"{sum(r.get('seconds', 0) for r in records if r.get('first')):.0f} s", "",
        HOW, "",
    ]
    if fails:
        lines += ["## Failures and the limits they reveal", ""]
        for r in fails:
            lines.append(f"- `{r['case']}` ({r['method']}): {_cell(r['note'].splitlines()[0] if r['note'] else 'no note')}")
        lines.append("")
    lines += ["## All rows", "", "| case | method | criterion | measured | pass | note |",
              "|---|---|---|---|---|---|"]
    for r in records:
        note = r["note"].splitlines()[0] if r["note"] else ""
        lines.append(f"| {_cell(r['case'])} | {r['method']} | {_cell(r['criterion'])} | "
                     f"{_cell(r['measured'])} | {'pass' if r['passed'] else '**FAIL**'} | "
                     f"{_cell(note)} |")
    base.with_suffix(".md").write_text("\n".join(lines) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fresh", action="store_true", help="ignore the existing json")
    ap.add_argument("--fast", action="store_true", help="the tests' reduced sizes")
    ap.add_argument("--only", default="", help="run groups whose name contains this")
    args = ap.parse_args(argv)
    base = REPORTS / ("stability_fast" if args.fast else "stability")
    REPORTS.mkdir(exist_ok=True)
    records = []
    if not args.fresh and base.with_suffix(".json").exists():
        records = json.loads(base.with_suffix(".json").read_text())
    done = {(r["group"], r["method"]) for r in records}
    t_all = time.perf_counter()
    for name, fn in GROUPS:
        if args.only not in name:
            continue
        for method in stability_cases.METHODS:
            if (name, method) in done:
                print(f"[skip] {name} / {method}: already in {base.with_suffix('.json').name}")
                continue
            t0 = time.perf_counter()
            try:
                rows = fn(method, args.fast)
            except meshes.MeshNotFoundError as e:
                rows = [stability_cases.record(name, method, "needs a mesh", "not run", False,
                                               f"mesh missing: {e}")]
            except Exception as e:  # a crash is a failure of the case, recorded with its cause
                rows = [stability_cases.record(name, method, "runs without an exception",
                                               f"{type(e).__name__}: {e}", False,
                                               traceback.format_exc(limit=4))]
            dt = time.perf_counter() - t0
            for k, r in enumerate(rows):
                r.update(group=name, seconds=round(dt, 2), first=k == 0, measured_at=_now())
            records += rows
            write_reports(records, base, args.fast)
            bad = [r["case"] for r in rows if not r["passed"]]
            print(f"[{time.perf_counter() - t_all:6.0f} s] {name} / {method}: {len(rows)} rows, "
                  f"{len(rows) - len(bad)} pass ({dt:.1f} s)" + (f"; FAIL: {', '.join(bad)}" if bad else ""),
                  flush=True)
            dr.flush_malloc_cache()
    if records:
        write_reports(records, base, args.fast)
    n_pass = sum(r["passed"] for r in records)
    print(f"{len(records)} rows, {n_pass} pass, {len(records) - n_pass} fail -> {base}.md / .json")


if __name__ == "__main__":
    main()
