"""Shared test setup.

The repository root goes on ``sys.path`` so that ``apit_ref`` (the references) imports even in
a virtual environment that was installed before ``apit_ref`` joined ``pyproject.toml``'s packages.
Tests that use Dr.Jit or Mitsuba import ``apit_drjit`` first: it selects a working libLLVM
before Dr.Jit loads.
"""
import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[1])
if _ROOT not in sys.path:
    sys.path.append(_ROOT)  # last: an installed or PYTHONPATH copy of a package comes first
