"""Pieces of the built-in scenes: materials, walls, meshes, a camera (``mi.load_dict``
dictionaries and in-memory meshes). :mod:`apit_mitsuba.scenes` (the built-in scenes) and
:mod:`.stock` (the stock-style scenes) are both made of them.
"""
from __future__ import annotations

import numpy as np

import mitsuba as mi


def checkerboard(checks: int = 8, color0=(0.8, 0.8, 0.8), color1=(0.2, 0.2, 0.25),
                 texels: int = 256) -> mi.Bitmap:
    """An in-memory RGB checkerboard bitmap (linear float32, ``texels`` x ``texels``)."""
    i = np.arange(texels) * checks // texels
    mask = ((i[:, None] + i[None, :]) % 2).astype(bool)
    img = np.where(mask[..., None], np.asarray(color1, np.float32), np.asarray(color0, np.float32))
    return mi.Bitmap(img.astype(np.float32))


def textured(bitmap: mi.Bitmap) -> dict:
    """A diffuse BSDF whose reflectance is ``bitmap`` (bilinear, linear colour).

    In RGB variants the texels are used as they are (``raw``); spectral and mono variants
    cannot take a raw texture as a spectrum, so there Mitsuba upsamples the (linear,
    float32: no gamma) RGB texels to spectra, as it does for any RGB reflectance."""
    return {"type": "diffuse", "reflectance": {"type": "bitmap", "bitmap": bitmap,
                                               "raw": bool(mi.is_rgb)}}


def diffuse(rgb) -> dict:
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(rgb)}}


#: The one point light of every built-in scene: well below the ceiling, because the
#: inverse-square hot spot right above a point light is what a rare reflection path finds,
#: and it dominates the variance of the sampled estimator.
LIGHT = {"type": "point", "position": [0.0, 0.5, 0.1],
         "intensity": {"type": "rgb", "value": [1.6, 1.6, 1.6]}}

MIRROR = {"type": "conductor", "material": "none"}   # eta 0, k 1: reflectance 1 everywhere


def glass(eta: float = 1.5) -> dict:
    return {"type": "dielectric", "int_ior": float(eta), "ext_ior": 1.0}


def box_walls(materials: dict) -> dict:
    """The six inward-facing walls of ``[-1, 1]^3`` as rectangles.

    ``materials`` maps wall names (``floor``, ``ceiling``, ``back``, ``front``, ``left``,
    ``right``) to BSDF dictionaries; the camera looks towards ``back`` (-z).
    """
    T = mi.ScalarTransform4f
    place = {
        "back": T().translate([0, 0, -1]),
        "front": T().translate([0, 0, 1]).rotate([0, 1, 0], 180),
        "floor": T().translate([0, -1, 0]).rotate([1, 0, 0], -90),
        "ceiling": T().translate([0, 1, 0]).rotate([1, 0, 0], 90),
        "left": T().translate([-1, 0, 0]).rotate([0, 1, 0], 90),
        "right": T().translate([1, 0, 0]).rotate([0, 1, 0], -90),
    }
    return {f"wall_{name}": {"type": "rectangle", "to_world": place[name], "bsdf": materials[name]}
            for name in place}


def icosphere(subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A unit icosphere: vertices float32 ``(V, 3)`` on the sphere, faces int32 ``(F, 3)``
    (20 * 4^subdivisions triangles, outward winding); the one in :mod:`apit_ref.meshes`."""
    from apit_ref.meshes import icosphere as _icosphere

    return _icosphere(subdivisions)


def mesh(name: str, vertices, faces, bsdf: dict, normals=None) -> mi.Mesh:
    """An in-memory ``mi.Mesh`` with the given world-space vertices, faces and BSDF."""
    vertices = np.asarray(vertices, np.float32).reshape(-1, 3)
    faces = np.asarray(faces, np.uint32).reshape(-1, 3)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    m = mi.Mesh(name, len(vertices), len(faces), props=props,
                has_vertex_normals=normals is not None)
    params = mi.traverse(m)
    params["vertex_positions"] = mi.Float(vertices.ravel())
    params["faces"] = mi.UInt32(faces.ravel())
    if normals is not None:
        params["vertex_normals"] = mi.Float(np.asarray(normals, np.float32).ravel())
    params.update()
    return m


def glass_ball(center, radius: float, subdivisions: int = 3, eta: float = 1.5) -> mi.Mesh:
    """A dielectric icosphere with smooth (radial) shading normals."""
    v, f = icosphere(subdivisions)
    return mesh("glass_ball", v * radius + np.asarray(center, np.float32), f, glass(eta),
                normals=v)


def camera(width: int, height: int, origin=(0.0, 0.0, 0.9), target=(0.0, -0.25, -1.0),
           fov: float = 65.0, spp: int = 1) -> dict:
    return {
        "type": "perspective",
        "fov": fov,
        "to_world": mi.ScalarTransform4f().look_at(origin=list(origin), target=list(target),
                                                   up=[0, 1, 0]),
        "sampler": {"type": "independent", "sample_count": spp},
        "film": {"type": "hdrfilm", "width": width, "height": height, "pixel_format": "rgb",
                 "rfilter": {"type": "box"}},
    }


# --------------------------------------------------------------------------------------
# Where the paper's meshes are
# --------------------------------------------------------------------------------------
