"""Stability cases of the Mitsuba side (issue 6): shading extremes through ``apit_whitted``
with backend ``apit`` / ``abuffer`` against the ``mitsuba`` (Embree) backend and against
analytic values, and scene files with errors.

Same record format as :mod:`apit_ref.cases` (``method`` is the core's build
method behind the backend: ``pit`` for ``apit``, ``abuffer`` for ``abuffer``).

How the Fresnel figures are measured: a large one-sided dielectric quad in z = 0 is seen
by a camera with a 0.02 degree field of view at incidence angle theta; the reflected ray
hits a small diffuse card lit by a point light, the refracted one leaves the scene. With
``split_depth = 1`` the integrator takes both branches weighted by R and 1 - R, so the
image is deterministic, and the ratio of that image to the same scene with a perfect mirror
(R = 1) in place of the glass is exactly the R the integrator used at theta. The reference
is the formula evaluated here in float64 (Schlick, or the exact unpolarised Fresnel).
"""
from __future__ import annotations

import tempfile
from functools import lru_cache
from pathlib import Path

import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)
import drjit as dr
import mitsuba as mi
import numpy as np

from apit_mitsuba import scenes as plugin_scenes
from apit_mitsuba.integrator import whitted

from apit_ref.cases import record

BACKEND_OF = {"pit": "apit", "abuffer": "abuffer", "fast": "apit_fast"}
MIRROR = {"type": "conductor", "material": "none"}


# --------------------------------------------------------------------------------------
# Reference formulas (float64, textbook forms)
# --------------------------------------------------------------------------------------

def fresnel_exact_np(cos_i, eta):
    """Unpolarised Fresnel reflectance, incident from the medium of index 1 into ``eta``
    (``cos_i > 0``), or from inside when ``inside``; 1 under total internal reflection."""
    cos_i = np.asarray(cos_i, np.float64)
    sin_t2 = (1 - cos_i ** 2) / eta ** 2
    if np.any(sin_t2 >= 1):
        return np.where(sin_t2 >= 1, 1.0, 0.0)
    cos_t = np.sqrt(1 - sin_t2)
    rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    return 0.5 * (rs ** 2 + rp ** 2)


def fresnel_schlick_np(cos_i, eta):
    """Schlick's approximation, from the less dense side (index 1 into ``eta >= 1``)."""
    r0 = ((eta - 1) / (eta + 1)) ** 2
    return r0 + (1 - r0) * (1 - np.asarray(cos_i, np.float64)) ** 5


def max_difference_angle(eta, limit=85.0):
    """The incidence angle (degrees, at most ``limit``: beyond it the refracted ray of the
    setup would reach the card) where Schlick and exact Fresnel differ most."""
    th = np.radians(np.linspace(0, limit, int(limit * 100) + 1))
    diff = np.abs(fresnel_schlick_np(np.cos(th), eta) - fresnel_exact_np(np.cos(th), eta))
    return float(np.degrees(th[np.argmax(diff)]))


# --------------------------------------------------------------------------------------
# Scenes
# --------------------------------------------------------------------------------------

def _mesh(name, vertices, faces, bsdf):
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    m = mi.Mesh(name, len(vertices), len(faces), props=props, has_vertex_normals=False)
    params = mi.traverse(m)
    params["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32).ravel())
    params["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
    params.update()
    return m


def _quad(center, normal, half, bsdf, name):
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    a = np.cross(n, [0, 1, 0] if abs(n[1]) < 0.9 else [1, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    c = np.asarray(center, np.float64)
    v = [c - half * a - half * b, c + half * a - half * b, c + half * a + half * b,
         c - half * a + half * b]
    return _mesh(name, np.array(v), [[0, 1, 2], [0, 2, 3]], bsdf)


def _camera(origin, target, fov=0.02, size=4):
    return {"type": "perspective", "fov": fov,
            "to_world": mi.ScalarTransform4f().look_at(origin=list(map(float, origin)),
                                                       target=list(map(float, target)),
                                                       up=[0, 1, 0]),
            "sampler": {"type": "independent", "sample_count": 1},
            "film": {"type": "hdrfilm", "width": size, "height": size, "pixel_format": "rgb",
                     "rfilter": {"type": "box"}}}


@lru_cache(maxsize=None)
def reflection_scene(theta_deg: float, surface: str, inside: bool = False):
    """The Fresnel setup (module docstring). ``surface``: ``"mirror"`` or ``"glass:<eta>"``;
    ``inside``: the camera is on the dielectric's inner side (below z = 0)."""
    th = np.radians(theta_deg)
    s = -1.0 if inside else 1.0
    cam = 2.0 * np.array([-np.sin(th), 0.0, s * np.cos(th)])
    refl = np.array([np.sin(th), 0.0, s * np.cos(th)])
    card = 3.0 * refl
    bsdf = MIRROR if surface == "mirror" else {
        "type": "dielectric", "int_ior": float(surface.split(":")[1]), "ext_ior": 1.0}
    return mi.load_dict({
        "type": "scene",
        "sensor": _camera(cam, [0, 0, 0]),
        # A conductor reflects on its front side only: the mirror faces the camera.
        "surface": _quad([0, 0, 0], [0, 0, s if surface == "mirror" else 1.0], 50.0, bsdf,
                         "surface"),
        "card": _quad(card, -refl, 0.05, {"type": "diffuse", "reflectance":
                                          {"type": "rgb", "value": [0.5, 0.5, 0.5]}}, "card"),
        "light": {"type": "point", "position": list(map(float, 2.4 * refl + [0, 0.3, 0])),
                  "intensity": {"type": "rgb", "value": [1.0, 1.0, 1.0]}},
    })


@lru_cache(maxsize=None)
def transmission_scene(with_quad: bool, eta: float = 1.0, theta_deg: float = 80.0):
    """A camera looking at a lit diffuse card through (or without) a dielectric quad."""
    th = np.radians(theta_deg)
    cam = 2.0 * np.array([-np.sin(th), 0.0, np.cos(th)])
    dirn = -cam / np.linalg.norm(cam)
    card = 1.0 * dirn
    d = {"type": "scene", "sensor": _camera(cam, [0, 0, 0]),
         "card": _quad(card, -dirn, 0.05, {"type": "diffuse", "reflectance":
                                           {"type": "rgb", "value": [0.5, 0.5, 0.5]}}, "card"),
         "light": {"type": "point", "position": list(map(float, 0.6 * dirn + [0, 0.3, 0])),
                   "intensity": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}}
    if with_quad:
        d["surface"] = _quad([0, 0, 0], [0, 0, 1], 50.0,
                             {"type": "dielectric", "int_ior": eta, "ext_ior": 1.0}, "surface")
    return mi.load_dict(d)


@lru_cache(maxsize=None)
def mirror_box_scene():
    """A closed box of 12 mirror triangles with a diffuse sphere and a point light inside:
    most paths never leave. Returns the scene and the analytic bound on any pixel:
    ``rho / pi * I / r_min^2`` (mirrors have R = 1, so a path carries at most the direct
    light of one diffuse point; ``r_min``: the light's distance to the sphere)."""
    from apit_ref import meshes
    bv, bf = meshes.box_walls((-1, -1, -1), (1, 1, 1))
    bf = bf[:, ::-1]  # inward-facing does not matter for a mirror; keep both consistent
    sv, sf = meshes.icosphere(3, 0.3)
    sv = sv + np.float32([0.2, -0.3, -0.1])
    light = np.array([-0.4, 0.5, 0.3])
    rho, intensity = 0.7, 2.0
    r_min = np.linalg.norm(sv.astype(np.float64) - light, axis=1).min()
    scene = mi.load_dict({
        "type": "scene", "sensor": _camera([0.1, 0.2, 0.8], [0, 0, -1], fov=70.0, size=24),
        "box": _mesh("box", bv, bf, MIRROR),
        "ball": _mesh("ball", sv, sf, {"type": "diffuse", "reflectance":
                                       {"type": "rgb", "value": [rho] * 3}}),
        "light": {"type": "point", "position": light.tolist(),
                  "intensity": {"type": "rgb", "value": [intensity] * 3}},
    })
    return scene, rho / np.pi * intensity / r_min ** 2


_RENDERS: dict = {}


def render(scene, backend, spp=1, **kw):
    """The image (numpy) of ``scene`` through ``apit_whitted``; cached per arguments."""
    key = (id(scene), backend, spp, tuple(sorted(kw.items())))
    if key not in _RENDERS:
        integ = mi.load_dict({"type": "apit_whitted", "backend": backend, "resolution": 16, **kw})
        img = np.array(mi.render(scene, integrator=integ, spp=spp, seed=0))
        dr.sync_thread()
        _RENDERS[key] = img
    return _RENDERS[key]


def _ratio(glass, mirror):
    m = mirror[..., 0]
    return float(np.mean(glass[..., 0][m > 0] / m[m > 0])) if (m > 0).any() else float("nan")


# --------------------------------------------------------------------------------------
# Cases
# --------------------------------------------------------------------------------------

def _fresnel_row(method, eta, theta, mode, inside=False, label=None):
    backend = BACKEND_OF[method]
    kw = dict(max_depth=3, split_depth=1, fresnel=mode)
    out = {}
    for be in (backend, "mitsuba"):
        g = render(reflection_scene(theta, f"glass:{eta}", inside), be, **kw)
        m = render(reflection_scene(theta, "mirror", inside), be, **kw)
        out[be] = (_ratio(g, m), bool(np.isfinite(g).all() and np.isfinite(m).all()),
                   float((m[..., 0] > 0).mean()))
    cos_i = np.cos(np.radians(theta))
    if inside:
        want = 1.0 if np.sin(np.radians(theta)) * eta >= 1 else float("nan")
        ref_name = "total internal reflection: R = 1"
    elif mode == "schlick":
        want, ref_name = float(fresnel_schlick_np(cos_i, eta)), "Schlick's formula"
    else:
        want, ref_name = float(fresnel_exact_np(cos_i, eta)), "exact Fresnel"
    got, finite, lit = out[backend]
    tol = 1e-4 + 1e-3 * want
    return record(
        label or f"shading/fresnel/eta{eta:g}/{'inside/' if inside else ''}theta{theta:.2f}/{mode}",
        method,
        f"R measured as (glass image / mirror image) = {ref_name} at theta within 1e-4 + 1e-3 R, "
        f"no NaN/inf; backend {backend} and mitsuba both",
        f"R {backend} {got:.6g}, mitsuba {out['mitsuba'][0]:.6g}, formula {want:.6g} "
        + ("" if inside else f" (Schlick {fresnel_schlick_np(cos_i, eta):.4g}, exact "
                             f"{fresnel_exact_np(cos_i, eta):.4g})") + "; "
        f"pixels lit {lit:.0%}",
        finite and out["mitsuba"][1] and lit > 0.5 and abs(got - want) <= tol
        and abs(out["mitsuba"][0] - want) <= tol)


def fresnel(method, fast):
    """Normal incidence (analytic R0) and the angle of largest Schlick / exact difference,
    for eta 1.0, 1.0001, 1.5 and 4.0 (fast: 1.5 and 4.0, exact mode at the worst angle)."""
    rows = []
    for eta in ((1.5, 4.0) if fast else (1.0, 1.0001, 1.5, 4.0)):
        rows.append(_fresnel_row(method, eta, 0.0, "schlick",
                                 label=f"shading/fresnel/eta{eta:g}/normal_incidence"))
        th = max_difference_angle(eta)
        for mode in (("exact",) if fast else ("schlick", "exact")):
            rows.append(_fresnel_row(method, eta, th, mode))
    return rows


def total_internal_reflection(method, fast):
    return [_fresnel_row(method, eta, 60.0, mode, inside=True)
            for eta in (1.5, 4.0) for mode in (("schlick",) if fast else ("schlick", "exact"))]


def invisible_interface(method, fast):
    """eta = 1: the card seen through the quad at 80 degrees must look as without it."""
    backend = BACKEND_OF[method]
    rows = []
    for mode in ("exact", "schlick"):
        kw = dict(max_depth=4, split_depth=2, fresnel=mode)
        a = render(transmission_scene(True, 1.0), backend, **kw)
        b = render(transmission_scene(False), backend, **kw)
        m = render(transmission_scene(True, 1.0), "mitsuba", **kw)
        rel = float(np.max(np.abs(a - b)) / max(np.max(b), 1e-30))
        same_mi = float(np.max(np.abs(a - m)) / max(np.max(m), 1e-30))
        passed = np.isfinite(a).all() and rel <= 1e-4 and same_mi <= 1e-4
        note = "" if passed or mode != "schlick" else (
            "LIMIT of Schlick's approximation: with R0 = 0 it still gives R = (1 - cos)^5 "
            f"(= {fresnel_schlick_np(np.cos(np.radians(80.0)), 1.0):.3f} at 80 degrees), so an "
            "index-1 interface reflects at grazing angles; the exact Fresnel gives 0 (the row "
            "above). Kept: it is the paper's choice")
        rows.append(record(f"shading/ior1_invisible/{mode}", method,
                           "eta = 1.0: image through the quad equals the image without it "
                           "(max rel diff <= 1e-4: float32 refraction), equal to the mitsuba "
                           "backend's",
                           f"max rel diff to no-quad image {rel:.2e}; to mitsuba {same_mi:.2e}; "
                           f"max pixel {np.max(b):.4g}", passed, note))
    return rows


def depth_extremes(method, fast):
    backend = BACKEND_OF[method]
    rows = []
    try:
        mi.load_dict({"type": "apit_whitted", "backend": backend, "max_depth": 0})
        msg, ok = "accepted", False
    except Exception as e:  # Mitsuba wraps the plugin's ValueError with a traceback
        lines = [ln.strip() for ln in str(e).splitlines() if "max_depth" in ln]
        msg = lines[-1] if lines else f"{type(e).__name__}: {str(e)[:150]}"
        ok = bool(lines)
    rows.append(record("shading/max_depth_0", method,
                       "max_depth 0 (no segment at all) is refused with an error naming "
                       "max_depth (a decision: an image of nothing is never what was meant)",
                       msg[:200], ok))
    scene, bound = mirror_box_scene()
    img1 = render(scene, backend, max_depth=1)
    rows.append(record("shading/max_depth_1", method,
                       "max_depth 1 (camera segment only, point lights are not visible): "
                       "every pixel exactly 0",
                       f"max pixel {np.max(np.abs(img1)):.3g}", np.all(img1 == 0)))
    spp = 4 if fast else 16
    img = render(scene, backend, spp=spp, max_depth=64)
    ref = render(scene, "mitsuba", spp=spp, max_depth=64)
    finite = bool(np.isfinite(img).all())
    diff = float(np.mean(np.any(np.abs(img - ref) > 1e-4 * max(bound, 1e-30), axis=-1)))
    rows.append(record(
        "shading/mirror_box_depth64", method,
        "closed mirror box, max_depth 64: no NaN/inf, every pixel <= rho/pi I/r_min^2 "
        "(mirrors keep radiance; a path adds the direct light of one diffuse point)",
        f"{img.shape[0]}x{img.shape[1]}, {spp} spp: finite {finite}, max {np.max(img):.4g} <= "
        f"bound {bound:.4g}, mean {np.mean(img):.4g} (mitsuba {np.mean(ref):.4g}); pixels "
        f"differing from mitsuba {diff:.2%}",
        finite and np.max(img) <= bound * (1 + 1e-4),
        "" if diff < 0.01 else "pixels differ from mitsuba where long mirror paths separate "
        "(float32 rounding differences grow with every bounce); the criterion is the bound"))
    return rows


# --------------------------------------------------------------------------------------
# Scene files with errors
# --------------------------------------------------------------------------------------

class SceneFileError(ValueError):
    """A scene file that cannot be rendered: names the file and the element."""


def load_checked(path, max_depth=8):
    """Load a Mitsuba XML file for ``apit_whitted`` and check its materials up front.

    Mitsuba's own parse errors already name the file and the line/column of the element;
    the integrator's check of what it supports names the shape and BSDF ids but not the
    file: this adds it, with the XML line of that BSDF."""
    path = Path(path)
    try:
        scene = plugin_scenes.load_scene(str(path))
    except RuntimeError as e:
        raise SceneFileError(f"{path}: {e}") from None
    try:
        whitted.plan_scene(scene, max_depth)
    except whitted.UnsupportedSceneError as e:
        line = ""
        for k, text in enumerate(path.read_text().splitlines(), 1):
            if "<bsdf" in text and any(f'"{w}"' in text for w in str(e).replace("'", " ").split()):
                line = f" (line {k}: {text.strip()})"
                break
        raise SceneFileError(f"{path}{line}: {e}") from None
    return scene


_XML = {
    "missing_mesh": ('  <shape type="ply" id="statue">\n'
                     '    <string name="filename" value="no_such_mesh.ply"/>\n  </shape>\n',
                     ("no_such_mesh.ply", "line 3")),
    "unsupported_bsdf": ('  <shape type="sphere" id="ball">\n'
                         '    <bsdf type="roughconductor" id="rough_metal"/>\n  </shape>\n',
                         ("rough_metal", "ball", "line 4")),
    "malformed_value": ('  <shape type="sphere" id="ball">\n'
                        '    <float name="radius" value="1.0.5"/>\n  </shape>\n',
                        ("1.0.5", "line 4")),
}


def scene_files(method, fast):
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, (body, must) in _XML.items():
            path = Path(tmp) / f"{name}.xml"
            path.write_text(
                '<scene version="3.0.0">\n'
                '  <emitter type="point"><point name="position" x="0" y="0" z="3"/></emitter>\n'
                + body +
                '  <sensor type="perspective"><film type="hdrfilm">'
                '<integer name="width" value="8"/><integer name="height" value="8"/></film>'
                '</sensor>\n</scene>\n')
            try:
                load_checked(path)
                msg, ok = "loaded without error", False
            except SceneFileError as e:
                msg = str(e)
                ok = str(path) in msg and all(m in msg for m in must)
            rows.append(record(f"scene_file/{name}", method,
                               "a clear error naming the file and the element "
                               f"(must contain the path and {', '.join(must)})",
                               msg.replace(tmp, "$TMP")[:260], ok))
    return rows


CASES = [fresnel, total_internal_reflection, invisible_interface, depth_extremes, scene_files]
