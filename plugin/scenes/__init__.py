"""Built-in scenes, generated in code (no downloads), and where the paper's meshes live.

Every scene is a closed box ``[-1, 1]^3`` (walls are inward-facing rectangles, i.e. two
triangles each) seen by a perspective camera inside it, lit by one point light, on a
``box``-filtered RGB film (each pixel depends on its own samples only, so a differing hit
changes exactly one pixel). Only triangle meshes are used, because the A-PIT core intersects
triangles only: the glass ball is an icosphere built here with NumPy.

- ``default``: the main job's scene, exercising every feature: checkerboard-textured diffuse
  walls (textures are in-memory ``mi.Bitmap``), a mirror, a dielectric icosphere, a diffuse
  cube, a point light.
- ``bunny``: the paper's first scene: the Stanford Bunny (``bunny.ply``, 4,968 triangles) in
  glass between two facing mirrors, three textured walls, a closed box. Needs the mesh folder
  (``$APIT_DATA_DIR``, else ``../shared/data/meshes`` beside the repository).
- ``diffuse``: only diffuse surfaces (one textured) and a point light, for comparisons with
  Mitsuba's ``path`` integrator.

:func:`scene_dict` gives the ``mi.load_dict`` dictionary, :func:`load_scene` the loaded scene
(a built-in name or a Mitsuba XML file).
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Callable

import numpy as np

import mitsuba as mi

#: Environment variable naming the folder that holds the paper's ``.ply`` meshes.
DATA_DIR_ENV = "APIT_DATA_DIR"


class SceneDataError(FileNotFoundError):
    """A mesh that a scene needs is not where it was looked for."""


# --------------------------------------------------------------------------------------
# Pieces (plugin/scenes/pieces.py; re-exported: tests and scripts use scenes.camera etc.)
# --------------------------------------------------------------------------------------

from .pieces import (LIGHT, MIRROR, box_walls, camera, checkerboard, diffuse,  # noqa: E402,F401
                           glass, glass_ball, icosphere, mesh, textured)


#: The repository (this file is plugin/scenes/__init__.py).
_REPO = Path(__file__).resolve().parents[2]


def data_dir() -> Path:
    """``$APIT_DATA_DIR`` if set, else ``../shared/data/meshes`` beside the repository."""
    env = os.environ.get(DATA_DIR_ENV)
    if env:
        return Path(env)
    return _REPO.parent / "shared" / "data" / "meshes"


#: Where each of the paper's meshes comes from (the exact copies are listed, with commits and
#: checksums, in ``SOURCES.md`` of the shared data folder).
MESH_SOURCES = {
    "bunny.ply": "the Stanford Bunny decimated to 4,968 triangles (GitHub nwtnni/photon, "
                 "models/bunny.obj, converted to binary PLY)",
    "armadillo.ply": "the Stanford Armadillo decimated to 69,188 triangles (from GitHub "
                     "Profactor/continuous-remeshing, data/armadillo.obj)",
    "happy_buddha.ply": "the Stanford Happy Buddha decimated to 100,000 triangles (from "
                        "GitHub nshoang0808/CS373, buddha.obj)",
}
STANFORD_URL = "http://graphics.stanford.edu/data/3Dscanrep/"


def missing_mesh_message(filename: str, folder: Path, needed_by: str = "") -> str:
    """The error text for a mesh file that is not where it was looked for."""
    what = MESH_SOURCES.get(filename, "a mesh of the Stanford 3D Scanning Repository")
    by = f" (needed by {needed_by})" if needed_by else ""
    origin = (f"${DATA_DIR_ENV}={os.environ[DATA_DIR_ENV]}" if os.environ.get(DATA_DIR_ENV)
              else f"the default folder; ${DATA_DIR_ENV} is not set")
    return (f"mesh {filename}{by} not found: looked for {folder / filename} ({origin}). "
            f"It is {what}; the originals are at {STANFORD_URL}, and SOURCES.md in the shared "
            f"data folder (../shared/data/meshes) lists the exact copy, its commit and sha256. "
            f"Put the file there, or point ${DATA_DIR_ENV} (or `apit --data-dir`) at the folder "
            f"that holds it; the built-in 'default' scene needs no data.")


def mesh_path(name: str) -> Path:
    """Path of the paper's mesh ``name`` (``"bunny"`` -> ``<data_dir>/bunny.ply``)."""
    path = data_dir() / f"{name}.ply"
    if not path.is_file():
        raise SceneDataError(missing_mesh_message(f"{name}.ply", data_dir()))
    return path


def _ply_fitted(path: Path, height: float, floor: float, center_xz=(0.0, 0.0)):
    """A 'ply' shape dict scaled to ``height`` and standing on ``y = floor``."""
    bbox = mi.load_dict({"type": "ply", "filename": str(path)}).bbox()
    lo, hi = np.array(bbox.min), np.array(bbox.max)
    s = height / (hi[1] - lo[1])
    c = (lo + hi) / 2
    T = mi.ScalarTransform4f
    to_world = T().translate([center_xz[0], floor + 1e-3, center_xz[1]]).scale(float(s)) \
        .translate([float(-c[0]), float(-lo[1]), float(-c[2])])
    return {"type": "ply", "filename": str(path), "to_world": to_world}


# --------------------------------------------------------------------------------------
# Scenes
# --------------------------------------------------------------------------------------

def default_scene(width: int = 256, height: int = 256) -> dict:
    """Closed textured box, a mirror, a glass icosphere, a diffuse cube, a point light."""
    T = mi.ScalarTransform4f
    walls = box_walls({
        "floor": textured(checkerboard(8, (0.85, 0.85, 0.8), (0.15, 0.15, 0.2))),
        "back": textured(checkerboard(6, (0.75, 0.55, 0.35), (0.3, 0.2, 0.15))),
        "left": textured(checkerboard(4, (0.3, 0.55, 0.3), (0.7, 0.75, 0.7))),
        "right": diffuse((0.65, 0.2, 0.2)),
        "ceiling": diffuse((0.8, 0.8, 0.8)),
        "front": diffuse((0.5, 0.5, 0.6)),
    })
    return {
        "type": "scene",
        **walls,
        # A mirror standing in the back-right corner, turned towards the room.
        "mirror": {"type": "rectangle", "bsdf": MIRROR,
                   "to_world": T().translate([0.62, -0.4, -0.62]).rotate([0, 1, 0], -45)
                   .scale([0.36, 0.6, 1.0])},
        "glass_ball": glass_ball((-0.35, -0.64, -0.3), 0.36),
        "block": {"type": "cube", "bsdf": diffuse((0.8, 0.7, 0.3)),
                  "to_world": T().translate([0.2, -0.84, -0.1]).rotate([0, 1, 0], 30).scale(0.16)},
        "light": LIGHT,
        "sensor": camera(width, height),
    }


def bunny_scene(width: int = 256, height: int = 256) -> dict:
    """The paper's scene 1: a glass Stanford Bunny between two mirrors in a closed box."""
    walls = box_walls({
        "left": MIRROR,
        "right": MIRROR,
        "floor": textured(checkerboard(8, (0.85, 0.85, 0.8), (0.15, 0.15, 0.2))),
        "back": textured(checkerboard(6, (0.75, 0.55, 0.35), (0.3, 0.2, 0.15))),
        "ceiling": textured(checkerboard(4, (0.7, 0.75, 0.8), (0.35, 0.4, 0.5))),
        "front": diffuse((0.5, 0.5, 0.6)),
    })
    bunny = _ply_fitted(mesh_path("bunny"), height=0.9, floor=-1.0, center_xz=(0.0, -0.3))
    bunny["bsdf"] = glass(1.5)
    return {
        "type": "scene",
        **walls,
        "bunny": bunny,
        "light": LIGHT,
        "sensor": camera(width, height, target=(0.0, -0.45, -1.0)),
    }


def diffuse_scene(width: int = 256, height: int = 256) -> dict:
    """Only diffuse surfaces (one textured wall, a cube) and a point light."""
    T = mi.ScalarTransform4f
    walls = box_walls({
        "floor": textured(checkerboard(8, (0.85, 0.85, 0.8), (0.15, 0.15, 0.2))),
        "back": diffuse((0.7, 0.7, 0.7)),
        "left": diffuse((0.3, 0.55, 0.3)),
        "right": diffuse((0.65, 0.2, 0.2)),
        "ceiling": diffuse((0.8, 0.8, 0.8)),
        "front": diffuse((0.5, 0.5, 0.6)),
    })
    return {
        "type": "scene",
        **walls,
        "block": {"type": "cube", "bsdf": diffuse((0.8, 0.7, 0.3)),
                  "to_world": T().translate([0.1, -0.7, -0.4]).rotate([0, 1, 0], 30).scale(0.3)},
        "light": LIGHT,
        "sensor": camera(width, height),
    }


#: Built-in scenes by name: ``name -> function(width, height) -> mi.load_dict dictionary``.
SCENES: dict[str, Callable[..., dict]] = {
    "default": default_scene,
    "bunny": bunny_scene,
    "diffuse": diffuse_scene,
}

from .stock import GALLERY  # noqa: E402  (the gallery builds on the pieces above)

SCENES.update(GALLERY)


def scene_dict(name: str, width: int | None = None, height: int | None = None) -> dict:
    """The ``mi.load_dict`` dictionary of the built-in scene ``name`` (film size optional)."""
    try:
        fn = SCENES[name]
    except KeyError:
        raise ValueError(f"unknown built-in scene {name!r}; expected one of {sorted(SCENES)} "
                         f"or a Mitsuba XML file") from None
    kwargs = {}
    if width is not None:
        kwargs["width"] = int(width)
    if height is not None or width is not None:
        kwargs["height"] = int(height if height is not None else width)
    return fn(**kwargs)


#: The paper's three scenes (docs/apit.md, section 7) as Mitsuba XML files in ``scenes/``.
PAPER_SCENES = {"paper_bunny": "bunny.xml", "paper_armadillo": "armadillo.xml",
                "paper_buddha": "happy_buddha.xml"}


def scenes_folder() -> Path:
    """The repository's ``scenes/`` folder (the paper's scenes as XML)."""
    return _REPO / "scenes"


def scene_path(scene: str) -> Path | None:
    """The XML file of ``scene``: a paper-scene name or a path; None for a built-in name."""
    if scene in SCENES:
        return None
    if scene in PAPER_SCENES:
        return scenes_folder() / PAPER_SCENES[scene]
    return Path(scene)


def xml_parameters(path: Path) -> set:
    """Names of the ``<default name=...>`` parameters that an XML scene declares."""
    return set(re.findall(r'<default\s+name="([^"]+)"', path.read_text(errors="replace")))


def check_xml_meshes(path: Path, folder: Path) -> None:
    """Raise :class:`SceneDataError` if a ``$data_dir/...`` file of ``path`` is missing."""
    text = path.read_text(errors="replace")
    for name in re.findall(r'value="\$data_dir/([^"]+)"', text):
        if not (folder / name).is_file():
            raise SceneDataError(missing_mesh_message(name, folder, needed_by=str(path)))


def load_scene(scene: str, width: int | None = None, height: int | None = None,
               **params) -> mi.Scene:
    """Load a built-in scene by name, a paper scene by name (:data:`PAPER_SCENES`), or a
    Mitsuba XML file by path.

    For XML files, ``width`` / ``height`` set the ``resx`` / ``resy`` parameters and
    ``params`` any other ``<default>`` parameter the file declares (e.g. ``backend``,
    ``resolution``, ``max_depth``, ``spp``); ``data_dir`` defaults to :func:`data_dir`, and a
    mesh missing from it is a :class:`SceneDataError` that names the file, the folder and
    where to get it. :mod:`apit_mitsuba.integrator.render` renders with its own ``apit_whitted`` instance, whatever
    the file's integrator element says.
    """
    if scene in SCENES:
        if params:
            raise ValueError(f"built-in scene {scene!r} takes no parameters "
                             f"(got {sorted(params)})")
        return mi.load_dict(scene_dict(scene, width, height))
    path = scene_path(scene)
    if path.suffix.lower() == ".xml" or path.is_file():
        if not path.is_file():
            raise FileNotFoundError(f"scene file {path} does not exist")
        declared = xml_parameters(path)
        values = {k: str(v) for k, v in params.items()}
        if width is not None:
            values["resx"], values["resy"] = str(int(width)), str(int(height or width))
        if "data_dir" in declared:
            folder = Path(values.get("data_dir") or data_dir())
            check_xml_meshes(path, folder)
            values["data_dir"] = str(folder)
        unknown = sorted(set(values) - declared - {"resx", "resy"})
        if unknown:
            raise ValueError(f"scene file {path} declares no parameter(s) {unknown}; it "
                             f"declares {sorted(declared)}")
        values = {k: v for k, v in values.items() if k in declared}
        return mi.load_file(str(path), **values)
    raise ValueError(f"unknown scene {scene!r}: not a built-in ({sorted(SCENES)}), not a paper "
                     f"scene ({sorted(PAPER_SCENES)}) and not a file")
