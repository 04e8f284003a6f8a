"""``apit study``: a library of Mitsuba scenes at once, every backend against Embree.

A user comparing with a production renderer brings many scenes. :func:`run_study` takes XML
files and folders of them (:func:`find_scenes`), and for each scene (:func:`study_scene`):

1. loads it as ``mitsuba`` would (:func:`apit_mitsuba.scenes.load_scene`: Mitsuba's own
   parser) and lists its features (:func:`scene_features`: shape, BSDF, emitter, sensor and
   filter types, media, triangles);
2. renders it with ``apit_whitted`` on every backend (``mitsuba`` = Embree first, the
   reference), same seed, same settings (``max_depth`` from the file's integrator as
   ``apit render`` takes it, else 8), or records the refusal's one-line message (an
   analytic shape without ``tessellate``, a medium, ...);
3. compares each image with Embree's (:func:`.image_metrics.compare_images`,
   :func:`.image_metrics.differing_mask`) and replays the differing pixels' rays as the
   main job does (:func:`.agreement.explain_differing_pixels`, which needs a box filter;
   with another filter the frame's rays are replayed through both backends,
   :func:`.agreement.hit_agreement`), each difference classified;
4. records the frame time (ms, mean of the frames after the first) against Embree's.

Results are written after each scene to ``OUT/study.json`` and ``OUT/study.md`` (one corpus
report), so a rerun with the same settings skips the scenes already done (resumable), with
a progress line per scene. Frame times are wall clock on the machine the scene ran on
(named in the record); on a shared machine they carry its load.

Embedded (default): one scene after another in this process. ``cluster=ADDRESS`` sends
each scene as a task to an existing Dask distributed scheduler (``dask scheduler`` /
``dask worker`` on the machines, or a :class:`distributed.LocalCluster`): each worker
imports ``apit_mitsuba`` in its own process and runs :func:`study_scene`; the results come
back here and are written as they arrive. Why Dask rather than Ray: it is pure Python
(``dask`` and ``distributed`` from PyPI, pinned in ``pyproject.toml``), needs no daemon
beyond the scheduler and workers the user starts, and ships the ``LocalCluster`` the tests
run against; a scene is one coarse task, which is all this needs of an engine.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import re
import time
import traceback
from pathlib import Path
from typing import Callable

import numpy as np

import mitsuba as mi

#: The reference every backend is compared with.
REFERENCE = "mitsuba"
#: Backends studied by default: every backend the CLI offers.
DEFAULT_BACKENDS = ("mitsuba", "apit", "apit_fast", "abuffer")
#: Record format; a change makes earlier records count as not done.
FORMAT = 1


# --------------------------------------------------------------------------------------
# The corpus
# --------------------------------------------------------------------------------------

def find_scenes(paths) -> list[Path]:
    """The scene files of ``paths`` (XML files, and folders searched recursively for
    ``*.xml``), sorted, without the files another one includes (``<include filename=...>``:
    parameter and material files are parts, not scenes). A path that does not exist is a
    ``FileNotFoundError`` naming it."""
    files = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(p.rglob("*.xml"))
        elif p.is_file():
            files.append(p)
        else:
            raise FileNotFoundError(f"apit study: {p} is neither a scene file nor a folder")
    files = sorted({f.resolve() for f in files})
    included = set()
    for f in files:
        for name in re.findall(r"<include\s+filename\s*=\s*[\"']([^\"']+)[\"']",
                               f.read_text(errors="replace")):
            included.add((f.parent / name).resolve())
    return [f for f in files if f not in included]


def scene_features(scene: mi.Scene) -> dict:
    """What a scene is made of: counts of shape, BSDF, emitter and sensor types
    (Mitsuba class names), the film's filter, media, and the triangles of its meshes."""
    from apit_mitsuba.intersection.shapes import children, shape_kind

    def count(names):
        out = {}
        for n in names:
            out[n] = out.get(n, 0) + 1
        return dict(sorted(out.items()))

    shapes, bsdfs, media, triangles = [], [], [], 0

    def visit(shape):
        nonlocal triangles
        kind = shape_kind(shape)
        if kind == "instance":
            shapes.append("Instance")
            return
        if shape.class_name().startswith("ShapeGroup"):
            for _, s in children(shape):
                if isinstance(s, mi.Shape):
                    visit(s)
            return
        shapes.append(shape.class_name())
        if shape.is_mesh():
            triangles += int(shape.face_count())
        if shape.bsdf() is not None:
            bsdfs.append(shape.bsdf().class_name())
        for side in ("interior_medium", "exterior_medium"):
            m = getattr(shape, side)()
            if m is not None:
                media.append(m.class_name())

    for _, obj in children(scene):
        if isinstance(obj, mi.Shape):
            visit(obj)
    sensors = scene.sensors()
    film = sensors[0].film() if sensors else None
    return {
        "shapes": count(shapes), "bsdfs": count(bsdfs),
        "emitters": count(e.class_name() for e in scene.emitters()),
        "sensors": count(s.class_name() for s in sensors),
        "filter": None if film is None else film.rfilter().class_name(),
        "film": None if film is None else [int(x) for x in film.size()],
        "media": count(media), "triangles": triangles,
    }


# --------------------------------------------------------------------------------------
# One scene
# --------------------------------------------------------------------------------------

def _machine() -> dict:
    return {"host": platform.node(), "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "load_average_1min": os.getloadavg()[0],
            "variant": mi.variant()}


def _explain(scene, mask, backend, settings, spp) -> dict:
    """The differing pixels' rays replayed (see the module docstring, step 3)."""
    from . import agreement
    from apit_mitsuba.intersection import backends as bk

    rfilter = scene.sensors()[0].film().rfilter()
    if rfilter.is_box_filter() and rfilter.radius() <= 0.5 + 1e-6:
        e = agreement.explain_differing_pixels(
            scene, mask, backend, REFERENCE, frames=spp, seed=0, spp_per_frame=1,
            max_depth=settings["max_depth"], resolution=settings["resolution"],
            fresnel=settings["fresnel"])
        return {"method": "pixels (box filter)", "pixels": e["pixels"],
                "explained_pixels": e["explained_pixels"],
                "unexplained_pixels": e["unexplained_pixels"],
                "classes": {k: v for k, v in e["pixel_classes"].items() if v}}
    rays = agreement.record_rays(scene, REFERENCE, max_depth=settings["max_depth"])
    rep = agreement.hit_agreement(scene, rays, bk.make_backend(REFERENCE),
                                  bk.make_backend(backend, settings["resolution"]))
    unexplained = int(rep["classes"].get("unexplained", 0)) + int(
        rep["classes"].get("t_only", 0))
    return {"method": f"one frame's rays ({rfilter.class_name()} filter: a sample counts in "
                      f"several pixels)", "rays": int(rep["rays"]),
            "unexplained_rays": unexplained,
            "classes": {k: int(v) for k, v in rep["classes"].items() if v}}


def study_scene(path: str, backends=DEFAULT_BACKENDS, spp: int = 4, max_depth=None,
                resolution: int = 128, tessellate: float | None = None,
                fresnel: str = "exact") -> dict:
    """Study one scene file (the module docstring's steps 1-4); returns its record.

    ``max_depth`` None: the file's integrator's (as ``apit render``), else 8. ``fresnel``
    defaults to ``exact`` (Mitsuba's own dielectric: a real scene's glass as Mitsuba
    renders it). Never raises for a scene's content: a scene or backend that cannot be
    rendered is recorded with its one-line message.
    """
    from apit_mitsuba import scenes
    from apit_mitsuba.scenes.errors import error_line
    from apit_mitsuba.integrator.render import (make_integrator, render_progressive,
                                                resolve_settings)
    from .image_metrics import compare_images, differing_mask

    t0 = time.perf_counter()
    rec = {"scene": str(path), "machine": _machine(), "backends": {}}
    try:
        scene = scenes.load_scene(str(path))
        rec["features"] = scene_features(scene)
        file_integrator = scenes.file_integrator(Path(path), scenes.xml_values(Path(path)))
    except Exception as e:
        rec.update(status="refused", refusal=error_line(e), seconds=time.perf_counter() - t0)
        return rec
    st = resolve_settings({"max_depth": max_depth, "resolution": resolution,
                           "fresnel": fresnel, "tessellate": tessellate, "spp": spp},
                          file_integrator, None)
    rec["settings"] = {k: st[k] for k in ("max_depth", "resolution", "fresnel", "tessellate",
                                          "spp")}
    if st["tessellate"]:
        from apit_mitsuba.intersection.tessellate import tessellate_scene

        try:
            scene = tessellate_scene(scene, st["tessellate"])
        except Exception as e:
            rec.update(status="refused", refusal=error_line(e),
                       seconds=time.perf_counter() - t0)
            return rec
    order = [REFERENCE] + [b for b in backends if b != REFERENCE]
    images = {}
    for backend in order:
        row = rec["backends"][backend] = {}
        try:
            integ = make_integrator(backend, st["resolution"], st["max_depth"], st["fresnel"])
            res = render_progressive(scene, integ, st["spp"], 1, seed=0)
        except Exception as e:
            row.update(supported=False, refusal=error_line(e))
            continue
        images[backend] = res.image
        row.update(supported=True, ms_per_frame=res.ms_per_frame, build_ms=res.build_ms,
                   capped_rays=res.capped, finite=bool(np.isfinite(res.image).all()),
                   mean=float(np.nan_to_num(res.image).mean()))
    ref = images.get(REFERENCE)
    for backend, row in rec["backends"].items():
        if backend == REFERENCE or not row.get("supported") or ref is None:
            continue
        img = images[backend]
        cmp = compare_images(img, ref, perceptual=False, label_a=backend, label_b=REFERENCE)
        row.update(differing_pixels=cmp["differing_pixels"], pixels=cmp["pixels"],
                   relmse=cmp["relmse"], max_abs_diff=cmp["max_abs_diff"],
                   frame_time_vs_embree=row["ms_per_frame"] / max(
                       rec["backends"][REFERENCE]["ms_per_frame"], 1e-9))
        mask = differing_mask(img, ref)
        if mask.any():
            try:
                row["explanation"] = _explain(scene, mask, backend, st, st["spp"])
            except Exception as e:
                row["explanation"] = {"method": "not replayed", "error": error_line(e)}
    supported = [b for b, r in rec["backends"].items() if r.get("supported")]
    refusals = {r["refusal"] for r in rec["backends"].values() if not r.get("supported")}
    rec["status"] = ("supported" if len(supported) == len(order)
                     else "refused" if not supported else "partly supported")
    if refusals:
        rec["refusal"] = "; ".join(sorted(refusals))
    rec["seconds"] = time.perf_counter() - t0
    return rec


def study_scene_task(path: str, options: dict) -> dict:
    """:func:`study_scene` as a Dask task: imports ``apit_mitsuba`` in the worker (libLLVM,
    the variant named in ``options['variant']``, the plugin) and never raises (an error of
    the worker itself is recorded as the scene's refusal, with its traceback's last line)."""
    try:
        import apit_mitsuba  # noqa: F401

        variant = options.get("variant")
        if variant and mi.variant() != variant:
            mi.set_variant(variant)
        kw = {k: v for k, v in options.items() if k != "variant"}
        return study_scene(path, **kw)
    except Exception as e:
        return {"scene": str(path), "status": "refused",
                "refusal": f"worker error: {type(e).__name__}: {e}",
                "traceback_tail": traceback.format_exc().strip().splitlines()[-1],
                "backends": {}}


# --------------------------------------------------------------------------------------
# The corpus: resumable records, the report
# --------------------------------------------------------------------------------------

def _settings_key(options: dict) -> str:
    return hashlib.sha1(json.dumps(options, sort_keys=True).encode()).hexdigest()[:12]


def run_study(paths, out_dir="reports", backends=DEFAULT_BACKENDS, spp: int = 4,
              max_depth=None, resolution: int = 128, tessellate: float | None = None,
              fresnel: str = "exact", cluster: str | None = None,
              progress: Callable[[str], None] | None = print) -> dict:
    """Study every scene of ``paths`` and write ``OUT/study.json`` and ``OUT/study.md``
    after each one (see the module docstring); returns the json's content.

    A scene already in ``study.json`` with the same settings (backends, spp, max_depth,
    resolution, tessellate, fresnel, variant) is skipped. ``cluster``: the address of a
    Dask scheduler (``tcp://host:8786``) to run the scenes on; None runs them here, one
    after another. ``progress`` gets one line per scene (None: quiet).
    """
    unknown = [b for b in backends if b not in DEFAULT_BACKENDS + ("bruteforce",)]
    if unknown:
        raise ValueError(f"apit study: unknown backend(s) {unknown}; expected some of "
                         f"{list(DEFAULT_BACKENDS)}")
    say = progress or (lambda line: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    options = {"backends": list(backends), "spp": int(spp), "max_depth": max_depth,
               "resolution": int(resolution), "tessellate": tessellate, "fresnel": fresnel,
               "variant": mi.variant()}
    key = _settings_key({**options, "format": FORMAT})
    files = find_scenes(paths)
    json_path = out / "study.json"
    data = json.loads(json_path.read_text()) if json_path.is_file() else {}
    records = {r["scene"]: r for r in data.get("records", []) if r.get("key") == key}
    # Records of other settings stay in the file, apart from this run's.
    others = [r for r in data.get("records", []) if r.get("key") != key]
    todo = [f for f in files if str(f) not in records]
    for f in files:
        if str(f) in records:
            say(f"apit study: {f}: done earlier ({records[str(f)]['status']}), skipped")
    state = {"options": options, "key": key, "started": time.strftime(
        "%Y-%m-%d %H:%M UTC", time.gmtime()), "cluster": cluster}

    def save():
        recs = others + [records[str(f)] for f in files if str(f) in records]
        doc = {"format": FORMAT, **state, "records": recs}
        json_path.write_text(json.dumps(doc, indent=2) + "\n")
        (out / "study.md").write_text(markdown(doc, [str(f) for f in files]))
        return doc

    def done(rec, n):
        rec["key"] = key
        records[rec["scene"]] = rec
        save()
        say(f"apit study: [{n}/{len(todo)}] {rec['scene']}: {_one_line(rec)}")

    kw = {k: v for k, v in options.items() if k != "variant"}
    if cluster is None:
        for n, f in enumerate(todo, 1):
            say(f"apit study: [{n}/{len(todo)}] {f}: rendering on {', '.join(backends)}")
            done(study_scene(str(f), **kw), n)
    elif todo:
        from distributed import Client, as_completed

        with Client(cluster) as client:
            say(f"apit study: {len(todo)} scene(s) sent to the Dask scheduler {cluster}")
            futures = [client.submit(study_scene_task, str(f), options, pure=False,
                                     key=f"apit-study-{key}-{k}")
                       for k, f in enumerate(todo)]
            for n, fut in enumerate(as_completed(futures), 1):
                done(fut.result(), n)
    return save()


def _one_line(rec: dict) -> str:
    if rec["status"] == "refused" and not rec.get("backends"):
        return f"refused: {rec.get('refusal')}"
    parts = []
    for b, r in rec.get("backends", {}).items():
        if not r.get("supported"):
            parts.append(f"{b} refused")
        elif b != REFERENCE:
            parts.append(f"{b} {r.get('differing_pixels', '?')} differing px, "
                         f"{r.get('frame_time_vs_embree', float('nan')):.2f}x Embree's frame")
    return f"{rec['status']}: " + "; ".join(parts)


def _features_text(f: dict | None) -> str:
    if not f:
        return ""
    def kinds(d):
        return ", ".join(f"{k}" + (f" x{v}" if v > 1 else "") for k, v in d.items())
    bits = [kinds(f["shapes"]), kinds(f["bsdfs"]), kinds(f["emitters"]), kinds(f["sensors"])]
    if f.get("media"):
        bits.append("media: " + kinds(f["media"]))
    bits.append(f"{f['filter']} filter")
    bits.append(f"{f['triangles']:,} triangles")
    return "; ".join(b for b in bits if b)


def markdown(doc: dict, order: list | None = None) -> str:
    """The corpus report: per scene its features, supported or the refusal's message, each
    backend's differing pixels and their classes, and its frame time against Embree's."""
    o = doc["options"]
    recs = [r for r in doc["records"] if r.get("key") == doc["key"]]
    if order:
        pos = {s: k for k, s in enumerate(order)}
        recs.sort(key=lambda r: pos.get(r["scene"], len(pos)))
    n_sup = sum(r["status"] == "supported" for r in recs)
    lines = [
        "# Study: many Mitsuba scenes, every backend against Embree",
        "",
        f"{len(recs)} scene(s) studied, {n_sup} rendered on every backend. Each scene was "
        f"rendered by `apit_whitted` on {', '.join(o['backends'])} ({o['spp']} spp, one "
        f"sample per frame, seed 0, max depth "
        f"{o['max_depth'] if o['max_depth'] is not None else 'from the file, else 8'}, "
        f"Fresnel {o['fresnel']}, A-Buffer resolution {o['resolution']}"
        f"{', tessellate ' + str(o['tessellate']) if o['tessellate'] else ''}; Mitsuba "
        f"variant {o['variant']}) and compared pixel by pixel with the `mitsuba` (Embree) "
        f"render of the same samples. Differing pixels are replayed ray by ray and each "
        f"difference classified (`apit_mitsuba.comparison.agreement`). Frame times are "
        f"wall clock, the mean of the frames after the first, measured on the machine named "
        f"per scene (a shared machine: its load average is given), so they are indications, "
        f"not benchmarks. Written by `apit study` (`apit_mitsuba.comparison.study`), started "
        f"{doc['started']}{' on the Dask cluster ' + doc['cluster'] if doc.get('cluster') else ''}.",
        "",
        "| scene | features | status | backend | differing px | classes | frame ms | x Embree |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in recs:
        name = Path(r["scene"]).name
        feats = _features_text(r.get("features"))
        refusals = {row.get("refusal") for row in r.get("backends", {}).values()}
        if not r.get("backends") or (r["status"] == "refused" and len(refusals) == 1):
            lines.append(f"| {name} | {feats} | refused: {_cell(r.get('refusal'))} | | | | | |")
            continue
        first = True
        for b, row in r["backends"].items():
            head = (f"| {name} | {feats} | {r['status']} " if first else "| | | ")
            first = False
            if not row.get("supported"):
                lines.append(head + f"| {b} | refused: {_cell(row.get('refusal'))} | | | |")
                continue
            ms = f"{row['ms_per_frame']:.1f}"
            if b == REFERENCE:
                lines.append(head + f"| {b} | (reference) | | {ms} | 1 |")
                continue
            e = row.get("explanation")
            classes = ""
            if e:
                classes = ", ".join(f"{k} {v}" for k, v in e.get("classes", {}).items())
                if "unexplained_pixels" in e:
                    classes += f" ({e['unexplained_pixels']} unexplained px)"
                elif "unexplained_rays" in e:
                    classes += f" ({e['unexplained_rays']} unexplained rays; {e['method']})"
                elif e.get("error"):
                    classes = f"not replayed: {_cell(e['error'])}"
            lines.append(head + f"| {b} | {row['differing_pixels']} / {row['pixels']} | "
                         f"{classes} | {ms} | {row['frame_time_vs_embree']:.2f} |")
    machines = {(r.get("machine") or {}).get("host") for r in recs} - {None}
    loads = [r["machine"]["load_average_1min"] for r in recs if r.get("machine")]
    if loads:
        lines += ["", f"Machines: {', '.join(sorted(machines))}; 1-minute load average "
                      f"{min(loads):.1f} to {max(loads):.1f} while the scenes ran "
                      f"({(recs[0].get('machine') or {}).get('cores')} cores)."]
    return "\n".join(lines) + "\n"


def _cell(text) -> str:
    return str(text or "").replace("|", "\\|").replace("\n", " ")
