"""The integrator and its shading: ``apit_whitted`` (:mod:`.whitted`), its wavefront form
(:mod:`.wavefront`), what a scene needs from the kernel (:mod:`.plan`), BSDFs, lights and
Fresnel as the integrator sees them (:mod:`.materials`, :mod:`.lights`, :mod:`.fresnel`), and
progressive rendering with timings (:mod:`.render`)."""
