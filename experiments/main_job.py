"""The main job (the README's first command runs it as ``apit main``): see apit_mitsuba.comparison.main_job.

Writes into the repository's reports/ folder wherever it is started from.
"""
from pathlib import Path

import apit_mitsuba  # noqa: F401  (libLLVM, variant, plugin; before anything imports mitsuba)

from apit_mitsuba.cli import main

if __name__ == "__main__":
    reports = Path(__file__).resolve().parent.parent / "reports"
    raise SystemExit(main(["main", "--out", str(reports)]))
