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


class SceneParameterError(ValueError):
    """A ``-D`` / keyword parameter that the XML scene (and its includes) does not declare."""


#: Kinds of XML element that get a name from their file position when they have no id
#: (the ones errors talk about: shapes, their BSDFs and media, emitters, sensors).
NAMED_KINDS = ("Shape", "BSDF", "Emitter", "Medium", "Sensor", "Texture")


def _parse_xml(path: Path, values: dict):
    """Mitsuba's own parser over ``path`` (and its includes) with ``values`` for its
    ``<default>`` parameters: ``(config, state)``. A name no ``<default>`` or ``$name`` of the
    file uses is a :class:`SceneParameterError` (Mitsuba's own check, not a regex)."""
    cfg = mi.parser.ParserConfig(mi.variant())
    try:
        state = mi.parser.parse_file(cfg, str(path), **values)
    except RuntimeError as e:
        unused = re.findall(r"^\s*- \$([^=\s]+)=", str(e), flags=re.M)
        if "unused parameters" in str(e) and unused:
            raise SceneParameterError(
                f"scene file {path} declares no parameter(s) {sorted(unused)} (Mitsuba's "
                f"loader found no <default> or $name for them in the file or its "
                f"includes)") from None
        raise SceneFileError(f"scene file {path}: {_first_line(e)}") from None
    return cfg, state


class SceneFileError(ValueError, RuntimeError):
    """Mitsuba's loader refused the XML file (its message, which names file and line). A
    ``RuntimeError`` too, the type ``mi.load_file`` raises, for callers that catch that."""


def _first_line(e) -> str:
    """The cause of a Mitsuba error in one line: its last non-empty line without the
    ``[file.cpp:123]`` prefix (nested errors put the innermost cause last)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    text = " ".join(lines) if len(lines) <= 2 else f"{lines[0]} ... {lines[-1]}"
    return re.sub(r"\[[\w./]+\.cpp:\d+\]\s*", "", text)


def element_label(plugin: str, location: str) -> str:
    """Name of an XML element without an id: its plugin type and its place,
    ``sphere (scene_xml:12:5)`` (file name, line, column: Mitsuba's own position)."""
    m = re.match(r"(.*) \(line (\d+), col (\d+)\)$", location)
    # Mitsuba reserves "." in object names (a delimiter of parameter paths): scene.xml is
    # written scene_xml.
    if m is None:
        return f"{plugin} ({location})".replace(".", "_")
    return f"{plugin} ({Path(m.group(1)).name.replace('.', '_')}:{m.group(2)}:{m.group(3)})"


def accepts_parameters(path: Path, names) -> bool:
    """Whether Mitsuba's loader accepts ``names`` as parameters of the XML file ``path``
    (declared by a ``<default>`` in it or in an included file)."""
    try:
        _parse_xml(path, {n: "1" for n in names})
    except SceneParameterError:
        return False
    return True


def load_xml(path: Path, values: dict) -> mi.Scene:
    """Load an XML scene as ``mi.load_file(path, **values)`` does (Mitsuba's parser and its
    transformations), then give every shape, BSDF, emitter, medium, sensor and texture that
    has no id one from its place in the file (:func:`element_label`), so that errors about
    it name it. Unknown parameters: :class:`SceneParameterError`."""
    cfg, state = _parse_xml(path, values)
    try:
        mi.parser.transform_all(cfg, state)
        for node in state.nodes:
            props = node.props
            # "merge" nodes are Mitsuba's own (meshes sharing a BSDF, merged into one
            # mesh): such a mesh has no single place in the file and keeps Mitsuba's
            # empty id (errors name it by its bounding box).
            if props is not None and not props.id() and node.type.name in NAMED_KINDS \
                    and props.plugin_name() != "merge":
                props.set_id(element_label(props.plugin_name(),
                                           mi.parser.file_location(state, node)))
        return mi.parser.instantiate(cfg, state)
    except RuntimeError as e:
        raise SceneFileError(f"scene file {path}: {_first_line(e)}") from None


def check_xml_meshes(path: Path, folder: Path) -> None:
    """Raise :class:`SceneDataError` if a ``$data_dir/...`` file of ``path`` is missing."""
    text = path.read_text(errors="replace")
    for name in re.findall(r'value="\$data_dir/([^"]+)"', text):
        if not (folder / name).is_file():
            raise SceneDataError(missing_mesh_message(name, folder, needed_by=str(path)))


def xml_values(path: Path, width=None, height=None, params: dict | None = None) -> dict:
    """The parameter values :func:`load_scene` hands Mitsuba's loader for the XML file
    ``path``: ``params`` as strings, ``resx`` / ``resy`` from ``width`` / ``height``, and
    ``data_dir`` (:func:`data_dir`) where the file uses it and none is given."""
    values = {k: str(v) for k, v in (params or {}).items()}
    if width is not None:
        values["resx"], values["resy"] = str(int(width)), str(int(height or width))
    if "data_dir" not in values and accepts_parameters(path, ["data_dir"]):
        values["data_dir"] = str(data_dir())
    return values


def _plain(value):
    if isinstance(value, (bool, int, float, str)):
        return value
    try:
        return [float(x) for x in value]
    except TypeError:
        return str(value)


def file_integrator(path: Path, values: dict) -> dict:
    """The XML file's own top-level ``<integrator>`` as Mitsuba's loader reads it with
    ``values`` (``-D`` substituted): ``{"type": plugin name, parameter: value, ...}``, or
    ``{}`` when the file has none."""
    cfg, state = _parse_xml(path, values)
    mi.parser.transform_all(cfg, state)
    for node in state.nodes:
        if node.type.name == "Integrator" and node.props is not None:
            props = node.props
            out = {"type": props.plugin_name()}
            out.update({str(k): _plain(props[k]) for k in props.keys()
                        if not isinstance(props[k], mi.Object)})
            return out
    return {}


def load_scene(scene: str, width: int | None = None, height: int | None = None, /,
               **params) -> mi.Scene:
    """Load a built-in scene by name, a paper scene by name (:data:`PAPER_SCENES`), or a
    Mitsuba XML file by path.

    For XML files, ``width`` / ``height`` (positional) set the ``resx`` / ``resy`` parameters
    and ``params`` any parameter the file or its includes declare (``width``, ``spp``,
    ``max_depth`` included: the keywords are the file's, never this function's), as
    ``mitsuba -D``; Mitsuba's own loader decides what is declared
    (:class:`SceneParameterError` otherwise). ``data_dir`` defaults to :func:`data_dir`
    where the file uses it, and a mesh missing from it is a :class:`SceneDataError` that
    names the file, the folder and where to get it. Elements without an id are named by
    their place in the file (:func:`load_xml`). :mod:`apit_mitsuba.integrator.render`
    renders with its own ``apit_whitted`` instance, whatever the file's integrator element
    says.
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
        values = xml_values(path, width, height, params)
        if "data_dir" in values:
            check_xml_meshes(path, Path(values["data_dir"]))
        return load_xml(path, values)
    raise ValueError(f"unknown scene {scene!r}: not a built-in ({sorted(SCENES)}), not a paper "
                     f"scene ({sorted(PAPER_SCENES)}) and not a file")
