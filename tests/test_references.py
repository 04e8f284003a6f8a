"""The references themselves: brute force vs Embree, the PLY reader vs Mitsuba's, the data folder.

These need no part of the A-PIT core; they must pass before the core's tests mean anything.
"""
from __future__ import annotations

import hashlib
import re

import numpy as np
import pytest

from apit_ref import brute, meshes, raysets
from apit_ref.hit_compare import compare_hits, compare_occluded
from apit_ref.embree import EmbreeReference

N_RAYS = 1000


def _scene_or_skip(name):
    try:
        return meshes.mesh_in_box(name)
    except meshes.MeshNotFoundError as e:
        pytest.skip(str(e))


def _small_scene(name):
    if name == "tetrahedron":
        v, f = meshes.tetrahedron()
        c = (0.05, 0.02, -0.01)
    elif name == "sphere":
        v, f = meshes.icosphere(2)
        c = (2.0, 0.3, -0.4)
    else:
        v, f = meshes.triangle_soup(100, seed=3)
        c = (0.0, 0.0, 0.0)
    return v, f, meshes.open_scene_info(v, f, c, name=name)


# --- Embree against brute force ----------------------------------------------------------------

def test_embree_uv_convention_is_mitsubas():
    """Embree's (u, v) weigh p1 and p2: p = (1 - u - v) p0 + u p1 + v p2, as in Mitsuba."""
    v, f = meshes.single_triangle()
    o = np.array([[0.2, 0.3, 1.0], [0.6, 0.1, -1.0]], np.float32)
    d = np.array([[0, 0, -1], [0, 0, 1]], np.float32)
    for ref in (EmbreeReference(v, f).intersect(o, d), brute.intersect(v, f, o, d)):
        np.testing.assert_allclose(ref.u, [0.2, 0.6], atol=1e-6)
        np.testing.assert_allclose(ref.v, [0.3, 0.1], atol=1e-6)
        np.testing.assert_array_equal(ref.prim, [0, 0])


def test_embree_t_is_in_units_of_the_direction():
    """A direction of length 4 gives t = distance / 4: Embree does not normalize directions."""
    v, f = meshes.single_triangle()
    o = np.array([[0.2, 0.3, 2.0]], np.float32)
    d = np.array([[0, 0, -4.0]], np.float32)
    np.testing.assert_allclose(EmbreeReference(v, f).intersect(o, d).t, [0.5], rtol=1e-6)
    np.testing.assert_allclose(brute.intersect(v, f, o, d).t, [0.5], rtol=1e-12)


def test_tmax_is_exclusive_in_both_references():
    """A hit exactly at t == tmax does not count (hits need t < tmax).

    The float64 brute force computes t = 1 exactly for this ray, so tmax = 1 excludes it.
    Embree computes t in float32 with an instruction set chosen at run time (SSE, AVX2,
    AVX-512), so its t for the same ray may be 1 or 0.99999994: its boundary is checked at
    its own t (tmax = t excludes the hit, the next float above includes it), which holds
    whatever the CPU, and away from the boundary on both sides."""
    v, f = meshes.single_triangle()
    o = np.array([[0.25, 0.25, 1.0]] * 3, np.float32)
    d = np.array([[0, 0, -1.0]] * 3, np.float32)
    above = np.nextafter(np.float32(1), np.float32(2))
    tmax = np.array([1.0, above, 0.5], np.float32)
    np.testing.assert_array_equal(brute.occluded(v, f, o, d, tmax), [False, True, False])
    np.testing.assert_array_equal(brute.intersect(v, f, o, d, tmax).prim, [-1, 0, -1])

    emb = EmbreeReference(v, f)
    t_e = np.float32(emb.intersect(o[:1], d[:1]).t[0])
    assert abs(float(t_e) - 1.0) <= 2e-7, t_e          # within float32 rounding of the truth
    at = np.array([t_e, np.nextafter(t_e, np.float32(2)), 0.999, 1.001, 0.5], np.float32)
    oo, dd = np.repeat(o[:1], len(at), 0), np.repeat(d[:1], len(at), 0)
    np.testing.assert_array_equal(emb.occluded(oo, dd, at), [False, True, False, True, False])
    np.testing.assert_array_equal(emb.intersect(oo, dd, at).prim, [-1, 0, -1, 0, -1])


def test_misses_are_inf_and_minus_one():
    v, f = meshes.single_triangle()
    o = np.array([[2.0, 2.0, 1.0]], np.float32)
    d = np.array([[0, 0, -1.0]], np.float32)
    for h in (EmbreeReference(v, f).intersect(o, d), brute.intersect(v, f, o, d)):
        assert h.prim[0] == -1 and np.isinf(h.t[0])


def test_brute_skips_degenerate_triangles():
    """Zero-area triangles (repeated or collinear vertices) are never hit."""
    v, f = meshes.triangle_soup(0, seed=1)  # only the two degenerate triangles
    vv = v.astype(np.float64)
    o = np.vstack([vv[0] + [0, 0, 1], (vv[3] + vv[5]) / 2 + [0, 1, 0]]).astype(np.float32)
    d = np.array([[0, 0, -1], [0, -1, 0]], np.float32)
    assert not brute.occluded(v, f, o, d).any()


@pytest.mark.parametrize("family", list(raysets.FAMILIES))
@pytest.mark.parametrize("scene_name", ["tetrahedron", "sphere", "soup", "bunny"])
def test_embree_agrees_with_brute(scene_name, family):
    """Embree (float32, robust) and brute force (float64) see the same hits on every family.
    Any-hit answers too, except rays the geometry itself leaves to rounding (a crossing at an
    edge or at t = tmax, :func:`apit_ref.hit_compare.compare_occluded`): Embree's kernels for
    SSE, AVX2 and AVX-512 round those differently, so zero such rays would assert the CPU."""
    scene = _scene_or_skip(scene_name) if scene_name == "bunny" else _small_scene(scene_name)
    v, f, info = scene
    o, d, tmax = raysets.FAMILIES[family](scene, N_RAYS, 0, 7)
    ref = brute.intersect(v, f, o, d, tmax)
    emb = EmbreeReference(v, f)
    c = compare_hits(scene, o, d, emb.intersect(o, d, tmax), ref, tmax)
    assert not c.failures(), c.report()
    occ = emb.occluded(o, d, tmax)
    occ_ref = brute.occluded(v, f, o, d, tmax)
    oc = compare_occluded(scene, o, d, occ, occ_ref, tmax)
    assert not oc.failures(), oc.summary()


def test_occluded_classifier_tells_rounding_from_a_wrong_answer():
    """The any-hit classifier can fail: a flipped answer on a ray through a triangle's middle,
    far from tmax, is ``hard``; the same ray with tmax at its hit is ``at_tmax``; a ray
    through an edge is ``marginal``."""
    v, f = meshes.single_triangle()
    scene = (v, f, meshes.open_scene_info(v, f, (0.3, 0.3, 0.5)))
    o = np.array([[0.25, 0.25, 1.0], [0.25, 0.25, 1.0], [0.5, 0.0, 1.0]], np.float32)
    d = np.array([[0, 0, -1.0]] * 3, np.float32)
    tmax = np.array([5.0, 1.0, 5.0], np.float32)
    ref = brute.occluded(v, f, o, d, tmax)
    oc = compare_occluded(scene, o, d, ~ref, ref, tmax)
    assert (oc.hard, oc.at_tmax, oc.marginal) == ([0], [1], [2]), oc.summary()
    assert oc.failures() and not compare_occluded(scene, o, d, ref, ref, tmax).failures()


def test_box_walls_are_closed_and_face_inward():
    """Every edge of the 12 wall triangles is shared by exactly two of them, every normal points
    into the box, and rays from inside always hit a wall."""
    lo, hi = np.array([-1.0, -0.5, -2.0]), np.array([1.0, 1.5, 0.25])
    v, f = meshes.box_walls(lo, hi)
    assert v.shape == (8, 3) and f.shape == (12, 3)
    edges = {}
    for tri in f:
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            edges[(a, b)] = edges.get((a, b), 0) + 1
    assert all(edges.get((b, a)) == 1 for (a, b) in edges), "not closed / inconsistent winding"
    mid = (lo + hi) / 2
    for tri in f:
        p = v[tri].astype(np.float64)
        nrm = np.cross(p[1] - p[0], p[2] - p[0])
        assert np.dot(nrm, mid - p[0]) > 0, f"face {tri} faces outward"
    info = meshes.open_scene_info(v, f, mid)
    info.update(box_lo=lo, box_hi=hi, closed=True)
    o, d, _ = raysets.random_inside((v, f, info), 500, 0, 1)
    assert brute.intersect(v, f, o, d).hit.all()


def test_combine_offsets_indices():
    a = meshes.single_triangle()
    b = meshes.tetrahedron()
    v, f = meshes.combine([a, b])
    assert len(v) == 7 and len(f) == 5
    np.testing.assert_array_equal(f[1:], b[1] + 3)
    np.testing.assert_array_equal(v[3:], b[0])


def test_mesh_in_box_layout():
    """The mesh comes first, normalized and inside the box; centre and light inside the box and
    outside the mesh's bounding box."""
    scene = _scene_or_skip("bunny")
    v, f, info = scene
    f0, f1 = info["mesh_faces"]
    w0, w1 = info["wall_faces"]
    assert (f0, f1, w0, w1) == (0, 4968, 4968, 4980)
    mv = v[np.unique(f[f0:f1])].astype(np.float64)
    ext = mv.max(0) - mv.min(0)
    assert abs(ext.max() - 1.0) < 1e-6
    for p in (mv, info["center"][None], info["light"][None]):
        assert np.all((p > info["box_lo"]) & (p < info["box_hi"]))
    for p in (info["center"], info["light"]):
        assert np.any((p < mv.min(0)) | (p > mv.max(0)))


# --- Ray families ------------------------------------------------------------------------------

@pytest.mark.parametrize("family", list(raysets.FAMILIES))
def test_ray_families_are_deterministic_and_valid(family):
    """Same seed, same rays; another seed, other rays; float32, finite, no zero direction,
    origins inside the box."""
    scene = _small_scene("sphere")
    fn = raysets.FAMILIES[family]
    o, d, tmax = fn(scene, 257, 5, 7)
    o2, d2, tmax2 = fn(scene, 257, 5, 7)
    o3, d3, _ = fn(scene, 257, 6, 7)
    assert o.shape == d.shape == (257, 3) and o.dtype == d.dtype == np.float32
    np.testing.assert_array_equal(o, o2)
    np.testing.assert_array_equal(d, d2)
    assert not (np.array_equal(o, o3) and np.array_equal(d, d3))
    assert np.isfinite(o).all() and np.isfinite(d).all()
    assert np.all(np.linalg.norm(d, axis=1) > 0)
    info = scene[2]
    assert np.all((o >= info["box_lo"]) & (o <= info["box_hi"]))
    if tmax is not None:
        assert tmax.shape == (257,) and tmax.dtype == np.float32 and np.all(tmax > 0)
        np.testing.assert_array_equal(tmax, tmax2)


def test_seam_rays_lie_exactly_on_seams():
    """Seam directions from the centre have two components of equal magnitude, and the seam-plane
    origins satisfy q_i = +-q_j exactly in float32."""
    scene = _scene_or_skip("bunny")
    o, d, _ = raysets.seams(scene, 400, 0, 1)
    q = o - scene[2]["center"]  # float32 arithmetic, exact for these dyadic values

    def on_seam(x):
        a = np.abs(x)
        return (a[:, 0] == a[:, 1]) | (a[:, 1] == a[:, 2]) | (a[:, 0] == a[:, 2])

    assert np.all(on_seam(d[:200])) and np.all(o[:200] == scene[2]["center"])
    assert np.all(on_seam(q[200:]))
    # The last quarter runs inside its seam plane: q + t d stays on it.
    for t in (0.1, 0.7):
        assert np.all(on_seam(q[300:].astype(np.float64) + t * d[300:].astype(np.float64)))


@pytest.mark.parametrize("resolution", [1, 7, 64, 256])
def test_pixel_boundary_rays_have_boundary_face_coordinates(resolution):
    """From the centre, one minor component / major component is -1 + 2i/N (as float32)."""
    scene = _small_scene("sphere")
    o, d, _ = raysets.pixel_boundaries(scene, 400, 0, resolution)
    bounds = np.array([np.float32(-1 + 2 * i / resolution) for i in range(resolution + 1)])
    a = np.abs(d[:300])
    major = np.argmax(a, axis=1)
    ok = np.zeros(300, bool)
    for k in range(3):
        ratio = d[:300, k] / np.abs(d[np.arange(300), major])
        ok |= (k != major) & np.isin(ratio, bounds)
    assert ok.all()


def test_through_center_exact_half_hits_the_centre():
    scene = _scene_or_skip("bunny")
    o, d, _ = raysets.through_center(scene, 200, 0, 1)
    c = scene[2]["center"].astype(np.float64)
    o2, d2 = o[100:].astype(np.float64), d[100:].astype(np.float64)
    k = np.argmax(np.abs(d2), axis=1)
    r = np.arange(100)
    s = (c[k] - o2[r, k]) / d2[r, k]
    assert np.all(s > 0)
    np.testing.assert_array_equal(o2 + s[:, None] * d2, np.broadcast_to(c, (100, 3)))


# --- PLY reader and the data folder ------------------------------------------------------------

def _sources_table():
    path = meshes.data_dir() / "SOURCES.md"
    if not path.is_file():
        pytest.skip(f"{path} not found: {meshes.OBTAIN_HINT}")
    rows = {}
    for line in path.read_text().splitlines():
        m = re.match(r"\|\s*(\S+\.ply)\s*\|\s*([\d,]+)\s*\|\s*([\d,]+)\s*\|\s*([\d,]+)\s*\|.*\|\s*([0-9a-f]{64})\s*\|", line)
        if m:
            rows[m.group(1)] = tuple(int(m.group(k).replace(",", "")) for k in (2, 3, 4)) + (m.group(5),)
    return rows


SOURCES_FILES = ["bunny.ply", "bunny_npm.ply", "armadillo.ply", "armadillo_full.ply",
                 "happy_buddha.ply", "happy_buddha_full.ply", "dragon.ply", "teapot.ply"]


@pytest.mark.parametrize("file_name", SOURCES_FILES)
def test_ply_matches_sources_md(file_name):
    """Counts, byte size and sha256 of each mesh are those listed in SOURCES.md."""
    rows = _sources_table()
    assert file_name in rows, f"{file_name} not in SOURCES.md's table"
    n_v, n_f, n_bytes, sha = rows[file_name]
    try:
        path = meshes.mesh_path(file_name)
    except meshes.MeshNotFoundError as e:
        pytest.skip(str(e))
    raw = path.read_bytes()
    assert len(raw) == n_bytes
    assert hashlib.sha256(raw).hexdigest() == sha
    v, f = meshes.load_ply(path)
    assert v.shape == (n_v, 3) and v.dtype == np.float32
    assert f.shape == (n_f, 3) and f.dtype == np.int32
    assert np.isfinite(v).all() and f.min() >= 0 and f.max() < n_v


@pytest.mark.parametrize("file_name", ["bunny.ply", "armadillo.ply", "happy_buddha.ply",
                                       "teapot.ply"])
def test_ply_matches_mitsuba(file_name):
    """Our reader and Mitsuba's PLY loader give the same vertices and faces, in the same order
    (Mitsuba 3.9 neither reorders nor merges vertices of a PLY)."""
    try:
        path = meshes.mesh_path(file_name)
    except meshes.MeshNotFoundError as e:
        pytest.skip(str(e))
    import apit_drjit  # noqa: F401  (libLLVM first)
    import mitsuba as mi

    mi.set_variant(apit_drjit.mitsuba_variant())
    m = mi.load_dict({"type": "ply", "filename": str(path)})
    mv = np.array(m.vertex_positions_buffer()).reshape(-1, 3)
    mf = np.array(m.faces_buffer()).reshape(-1, 3)
    v, f = meshes.load_ply(path)
    np.testing.assert_array_equal(v, mv)
    np.testing.assert_array_equal(f, mf.astype(np.int64))


def _write_ply(path, header_lines, body: bytes):
    path.write_bytes(("\n".join(["ply", *header_lines, "end_header"]) + "\n").encode() + body)


GOOD_HEADER = ["format binary_little_endian 1.0", "element vertex 3", "property float x",
               "property float y", "property float z", "element face 1",
               "property list uchar int vertex_indices"]
GOOD_BODY = (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "<f4").tobytes()
             + bytes([3]) + np.array([0, 1, 2], "<i4").tobytes())


def test_ply_reader_reads_the_minimal_layout(tmp_path):
    p = tmp_path / "tri.ply"
    _write_ply(p, GOOD_HEADER, GOOD_BODY)
    v, f = meshes.load_ply(p)
    np.testing.assert_array_equal(f, [[0, 1, 2]])
    np.testing.assert_array_equal(v[1], [1, 0, 0])


@pytest.mark.parametrize("case,header,body,message", [
    ("ascii", [GOOD_HEADER[0].replace("binary_little_endian", "ascii"), *GOOD_HEADER[1:]],
     GOOD_BODY, "binary_little_endian"),
    ("big_endian", [GOOD_HEADER[0].replace("little", "big"), *GOOD_HEADER[1:]],
     GOOD_BODY, "binary_little_endian"),
    ("normals", [*GOOD_HEADER[:5], "property float nx", *GOOD_HEADER[5:]], GOOD_BODY,
     "vertex properties"),
    ("double", [*GOOD_HEADER[:2], "property double x", *GOOD_HEADER[3:]], GOOD_BODY,
     "vertex properties"),
    ("quad", [*GOOD_HEADER[:5], "element face 1", GOOD_HEADER[6]],
     GOOD_BODY[:36] + bytes([4]) + np.array([0, 1, 2, 0], "<i4").tobytes(), "face 0 has 4"),
    ("truncated", GOOD_HEADER, GOOD_BODY[:-2], "truncated"),
    ("bad_index", GOOD_HEADER, GOOD_BODY[:-4] + np.array([7], "<i4").tobytes(), "out of range"),
    ("extra_element", [*GOOD_HEADER, "element edge 0", "property int vertex1"], GOOD_BODY,
     "elements"),
    ("not_ply", None, b"hello", "not a PLY"),
], ids=lambda x: x if isinstance(x, str) and x.isidentifier() else "")
def test_ply_reader_rejects_other_layouts(tmp_path, case, header, body, message):
    """Anything but the one layout is refused with a message that says what is wrong."""
    p = tmp_path / f"{case}.ply"
    if header is None:
        p.write_bytes(body)
    else:
        _write_ply(p, header, body)
    with pytest.raises(meshes.PlyFormatError, match=message) as e:
        meshes.load_ply(p)
    assert str(p) in str(e.value)


def test_missing_mesh_message_says_where_and_how(tmp_path, monkeypatch):
    """The error names the file, the folder looked in, how it was chosen, and where to get it."""
    monkeypatch.setenv(meshes.DATA_DIR_ENV, str(tmp_path))
    with pytest.raises(meshes.MeshNotFoundError) as e:
        meshes.mesh_path("bunny")
    msg = str(e.value)
    assert "bunny.ply" in msg
    assert str(tmp_path / "bunny.ply") in msg
    assert meshes.DATA_DIR_ENV in msg
    assert "http://graphics.stanford.edu/data/3Dscanrep/" in msg
    assert "SOURCES.md" in msg
    assert isinstance(e.value, FileNotFoundError)


def test_data_dir_default_is_beside_the_repository(monkeypatch):
    monkeypatch.delenv(meshes.DATA_DIR_ENV, raising=False)
    assert meshes.data_dir() == (meshes.repo_root().parent / "shared/data/meshes").resolve()
    with pytest.raises(meshes.MeshNotFoundError) as e:
        meshes.mesh_path("no_such_mesh")
    assert "unset" in str(e.value) and str(meshes.default_data_dir()) in str(e.value)


def test_mesh_path_finds_the_mesh():
    try:
        p = meshes.mesh_path("bunny")
    except meshes.MeshNotFoundError as e:
        pytest.skip(str(e))
    assert p.name == "bunny.ply" and p.is_file()
    assert meshes.mesh_path("bunny.ply") == p
