"""The main job (the README's first command runs it as ``apit main``): see apit_mitsuba.main_job."""
import apit_mitsuba  # noqa: F401  (libLLVM, variant, plugin; before anything imports mitsuba)

from apit_mitsuba.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["main"]))
