"""apit_ref: independent references that the A-PIT structure is checked against.

Nothing here imports :mod:`apit_drjit`; these modules are what the structure's tests trust.

- :mod:`.meshes`: the test meshes (a strict PLY reader, where the files live) and scenes built
  from them (a mesh inside a closed box of walls).
- :mod:`.brute`: NumPy brute-force closest hit and any hit, in float64, for small meshes.
- :mod:`.embree`: the same two queries through Embree 4 (``embreex``), for big meshes.
- :mod:`.raysets`: seeded families of rays aimed at the structure's weak spots (cube seams,
  pixel boundaries, the centre, grazing angles, shadow rays).
- :mod:`.compare`: ray-by-ray comparison of hits against a reference, with the tolerances the
  test suite uses and a printout of failing rays.

Conventions shared by all of them, the same as ``apit_drjit.build(...).intersect``:
a ray is ``o + t d`` with ``t`` in units of ``d`` (``d`` need not be normalized), hits are
accepted for ``0 <= t < tmax``; a miss is ``t = inf``, ``prim = -1``; barycentrics are
Mitsuba's: ``p = (1 - u - v) p0 + u p1 + v p2``.
"""
from .meshes import (  # noqa: F401
    MeshNotFoundError,
    PlyFormatError,
    box_walls,
    combine,
    data_dir,
    load_mesh,
    load_ply,
    mesh_in_box,
    mesh_path,
    normalize_mesh,
    open_scene_info,
)
