"""apit_mitsuba: the Mitsuba 3 side of apit (integrator, backends, scenes, CLI)."""
