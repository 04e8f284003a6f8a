"""Stock-style Mitsuba scenes, built in code (no downloads): what a Mitsuba user renders.

They use Mitsuba's own plugins the way its example scenes do (``twosided`` diffuse walls,
area lights, ``envmap``, ``plastic``, ``roughconductor``, ``thindielectric``, ``instance`` of a
``shapegroup``), with triangle meshes only (the icospheres are ``mi.Mesh`` objects; analytic
spheres would need :mod:`apit_mitsuba.intersection.tessellate`). Each is a built-in scene of :mod:`apit_mitsuba.scenes` (``apit
scenes`` lists them); ``experiments/gallery.py`` renders each with every backend.

- ``cornell``: Mitsuba's own Cornell box, ``mi.cornell_box()`` (area light, twosided diffuse),
  with a box-filtered film of the requested size and no integrator of its own.
- ``env_materials``: a procedurally generated EXR environment map (sky gradient and a warm
  sun patch, written once to a cache folder) lighting a rough conductor ball, a plastic ball,
  a glass ball, a thin-dielectric pane and a textured twosided floor.
- ``env_diffuse``: the same environment lighting only diffuse surfaces (Mitsuba ``path``
  with ``max_depth = 2`` is its reference).
- ``instances``: 25 instances of one shape group (a plastic icosphere on a diffuse plinth)
  on a floor, lit by a constant sky and a directional sun.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

import mitsuba as mi

from . import pieces as sc

T = mi.ScalarTransform4f


def _film(width: int, height: int) -> dict:
    return {"type": "hdrfilm", "width": int(width), "height": int(height),
            "pixel_format": "rgb", "rfilter": {"type": "box"}}


def cornell(width: int = 256, height: int = 256) -> dict:
    """Mitsuba's Cornell box, mi.cornell_box(): area light, twosided diffuse walls."""
    d = mi.cornell_box()
    d.pop("integrator", None)
    d["sensor"]["film"] = _film(width, height)
    return d


def _twosided(rgb) -> dict:
    return {"type": "twosided", "bsdf": sc.diffuse(rgb)}


def environment_exr(width: int = 128) -> Path:
    """A procedural sky (blue gradient, bright horizon, a warm sun patch) as an RGB EXR in a
    cache folder (``$APIT_CACHE_DIR``, else the system's temporary folder); written once."""
    folder = Path(os.environ.get("APIT_CACHE_DIR", tempfile.gettempdir())) / "apit_gallery"
    path = folder / f"sky_{width}.exr"
    if path.is_file():
        return path
    h = width // 2
    theta = (np.arange(h) + 0.5) / h * np.pi                  # 0 = up (Mitsuba envmap: +y)
    phi = (np.arange(width) + 0.5) / width * 2 * np.pi
    up = np.cos(theta)[:, None] * np.ones((1, width))
    sky = np.stack([0.35 + 0.25 * (1 - up), 0.5 + 0.2 * (1 - up), 0.9 + 0.0 * up], -1)
    ground = np.stack([0.25 + 0 * up, 0.22 + 0 * up, 0.2 + 0 * up], -1)
    img = np.where((up >= 0)[..., None], sky, ground)
    # A sun patch 25 degrees above the horizon.
    sun_t, sun_p = np.radians(65.0), np.radians(120.0)
    d = (np.sin(theta)[:, None] * np.sin(sun_t) * np.cos(phi[None, :] - sun_p)
         + np.cos(theta)[:, None] * np.cos(sun_t))
    img = img + (d > np.cos(np.radians(6.0)))[..., None] * np.array([30.0, 26.0, 20.0])
    folder.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.exr")
    mi.Bitmap(img.astype(np.float32)).write(str(tmp))
    os.replace(tmp, path)
    return path


def _ball(name, center, radius, bsdf, subdivisions=3):
    v, f = sc.icosphere(subdivisions)
    return sc.mesh(name, v * radius + np.asarray(center, np.float32), f, bsdf, normals=v)


def _camera(width, height, origin, target, fov=40.0) -> dict:
    return {"type": "perspective", "fov": fov,
            "to_world": T().look_at(origin=list(origin), target=list(target), up=[0, 1, 0]),
            "film": _film(width, height)}


def _floor(bsdf, size=4.0) -> dict:
    return {"type": "rectangle", "bsdf": bsdf,
            "to_world": T().rotate([1, 0, 0], -90).scale(size)}


def env_materials(width: int = 256, height: int = 256) -> dict:
    """EXR environment map; rough conductor, plastic, glass, thin dielectric, textured floor."""
    return {
        "type": "scene",
        "sky": {"type": "envmap", "filename": str(environment_exr())},
        "floor": _floor({"type": "twosided", "bsdf": sc.textured(
            sc.checkerboard(10, (0.75, 0.75, 0.7), (0.25, 0.25, 0.3)))}),
        "rough_metal": _ball("rough_metal", (-0.75, 0.35, 0.0), 0.35,
                             {"type": "roughconductor", "material": "Au", "alpha": 0.2}),
        "plastic": _ball("plastic", (0.0, 0.35, 0.3), 0.35,
                         {"type": "plastic", "diffuse_reflectance":
                          {"type": "rgb", "value": [0.1, 0.27, 0.36]}, "int_ior": 1.9}),
        "glass": _ball("glass", (0.75, 0.35, 0.0), 0.35,
                       {"type": "dielectric", "int_ior": 1.5}),
        "pane": {"type": "rectangle", "bsdf": {"type": "thindielectric", "int_ior": 1.5},
                 "to_world": T().translate([0.0, 0.4, -0.6]).scale([1.2, 0.4, 1.0])},
        "sensor": _camera(width, height, origin=(0.0, 1.3, 3.2), target=(0.0, 0.3, 0.0)),
    }


def env_diffuse(width: int = 256, height: int = 256) -> dict:
    """EXR environment map lighting diffuse surfaces only (a floor, a cube, a ball)."""
    return {
        "type": "scene",
        "sky": {"type": "envmap", "filename": str(environment_exr())},
        "floor": _floor(_twosided((0.6, 0.6, 0.6))),
        "block": {"type": "cube", "bsdf": _twosided((0.7, 0.5, 0.3)),
                  "to_world": T().translate([-0.5, 0.3, 0.0]).rotate([0, 1, 0], 25).scale(0.3)},
        "ball": _ball("ball", (0.5, 0.35, 0.2), 0.35, _twosided((0.3, 0.5, 0.7))),
        "sensor": _camera(width, height, origin=(0.0, 1.3, 3.0), target=(0.0, 0.3, 0.0)),
    }


def instances(width: int = 256, height: int = 256, grid: int = 5) -> dict:
    """25 (grid x grid) instances of one shape group; a constant sky and a directional sun."""
    v, f = sc.icosphere(2)
    ball = sc.mesh("ball", v * 0.22 + np.array([0, 0.32, 0], np.float32), f,
                   {"type": "plastic", "diffuse_reflectance":
                    {"type": "rgb", "value": [0.7, 0.25, 0.15]}}, normals=v)
    d = {
        "type": "scene",
        "group": {"type": "shapegroup", "ball": ball,
                  "plinth": {"type": "cube", "bsdf": _twosided((0.75, 0.75, 0.7)),
                             "to_world": T().translate([0, 0.05, 0]).scale([0.2, 0.05, 0.2])}},
        "floor": _floor(_twosided((0.5, 0.5, 0.55)), size=3.0),
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": [0.4, 0.45, 0.55]}},
        "sun": {"type": "directional", "direction": [-0.4, -1.0, -0.6],
                "irradiance": {"type": "rgb", "value": [2.5, 2.3, 2.0]}},
        "sensor": _camera(width, height, origin=(0.0, 2.2, 3.4), target=(0.0, 0.0, 0.0),
                          fov=45.0),
    }
    step = 2.4 / (grid - 1) if grid > 1 else 0.0
    for i in range(grid):
        for j in range(grid):
            d[f"inst_{i}_{j}"] = {
                "type": "instance", "shapegroup": {"type": "ref", "id": "group"},
                "to_world": T().translate([-1.2 + i * step, 0.0, -1.2 + j * step])
                .rotate([0, 1, 0], 17.0 * (i * grid + j))}
    return d


#: The gallery by name (added to :data:`.scenes.SCENES`).
GALLERY = {"cornell": cornell, "env_materials": env_materials, "env_diffuse": env_diffuse,
           "instances": instances}
