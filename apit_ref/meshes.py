"""Test meshes: where they live, a strict PLY reader, and closed-box scenes built from them.

The meshes (Stanford Bunny, Armadillo, Happy Buddha, ...) are not part of the repository. They
live in a data folder: ``$APIT_DATA_DIR`` when that is set, else ``../shared/data/meshes`` beside
the repository root. ``SOURCES.md`` there lists the exact copies (source repository, commit,
sha256) and the one file layout they all share, which is the only layout :func:`load_ply` reads:

- ``format binary_little_endian 1.0``
- ``element vertex V`` with exactly ``property float x``, ``float y``, ``float z``
- ``element face F`` with exactly ``property list uchar int vertex_indices``, every face a triangle

A scene here is ``(vertices, faces, info)``: ``vertices`` float32 ``(V, 3)``, ``faces`` int32
``(F, 3)``, and ``info`` a dict that tells ray generators and tests what they need to know
(box bounds, which faces are the mesh, a centre for the A-PIT cube, a point light). See
:func:`mesh_in_box` for the keys.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

#: Environment variable naming the folder that holds the ``.ply`` files.
DATA_DIR_ENV = "APIT_DATA_DIR"

#: Where to get the meshes when they are missing.
OBTAIN_HINT = (
    "The meshes come from the Stanford 3D Scanning Repository "
    "(http://graphics.stanford.edu/data/3Dscanrep/); /work/shared/data/meshes/SOURCES.md "
    "(SOURCES.md in the shared data folder) lists the exact copies used here (source repository, "
    "commit, sha256) and the PLY layout they are stored in. Put the .ply files in one folder and "
    f"point {DATA_DIR_ENV} at it."
)

#: The three meshes of the paper's experiment (section 7 of docs/apit.md).
PAPER_MESHES = ("bunny", "armadillo", "happy_buddha")


class MeshNotFoundError(FileNotFoundError):
    """A test mesh is not in the data folder. The message says where it was looked for."""


class PlyFormatError(ValueError):
    """A PLY file is not in the one layout :func:`load_ply` reads (or is damaged)."""


# --- Where the meshes live ---------------------------------------------------------------------

def repo_root() -> Path:
    """The repository root (the folder holding ``pyproject.toml``)."""
    return Path(__file__).resolve().parents[1]


def default_data_dir() -> Path:
    """``../shared/data/meshes`` relative to the repository root."""
    return (repo_root().parent / "shared" / "data" / "meshes").resolve()


def data_dir() -> Path:
    """The mesh folder: ``$APIT_DATA_DIR`` if set (and non-empty), else :func:`default_data_dir`."""
    env = os.environ.get(DATA_DIR_ENV, "").strip()
    return Path(env).expanduser().resolve() if env else default_data_dir()


def mesh_path(name: str) -> Path:
    """Path of the mesh called ``name`` (``"bunny"`` -> ``<data_dir>/bunny.ply``).

    ``name`` may also carry the ``.ply`` suffix, or be a path to an existing file.
    Raises :class:`MeshNotFoundError` naming the file, every place looked in, and where to get it.
    """
    file_name = name if name.endswith(".ply") else f"{name}.ply"
    tried: list[Path] = []
    if os.sep in name or name.endswith(".ply"):
        tried.append(Path(name).expanduser().resolve())
    folder = data_dir()
    tried.append(folder / Path(file_name).name)
    for p in tried:
        if p.is_file():
            return p
    env = os.environ.get(DATA_DIR_ENV, "").strip()
    how = (f"from ${DATA_DIR_ENV}={env!r}" if env else
           f"the default, ${DATA_DIR_ENV} being unset: ../shared/data/meshes beside the repository "
           f"root {repo_root()}")
    looked = "\n".join(f"  - {p}" for p in tried)
    raise MeshNotFoundError(
        f"mesh {Path(file_name).name!r} not found. Looked for it at:\n{looked}\n"
        f"(data folder {folder}: {how}).\n{OBTAIN_HINT}"
    )


# --- PLY reader --------------------------------------------------------------------------------

_FLOAT_TYPES = {"float", "float32"}
_COUNT_TYPES = {"uchar", "uint8"}
_INDEX_TYPES = {"int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4"}


def _parse_header(raw: bytes, path: Path) -> tuple[int, int, int, str]:
    """Parse the header; returns (header length in bytes, V, F, index dtype)."""
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise PlyFormatError(f"{path}: not a PLY file (no 'ply' magic or no 'end_header')")
    nl = raw.find(b"\n", end)
    if nl < 0:
        raise PlyFormatError(f"{path}: header ends without a newline after 'end_header'")
    lines = raw[:end].decode("ascii", errors="replace").replace("\r", "").split("\n")
    fmt = None
    elements: list[tuple[str, int, list[list[str]]]] = []
    for i, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1:]
        elif words[0] == "element" and len(words) == 3:
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            elements[-1][2].append(words[1:])
        else:
            raise PlyFormatError(f"{path}: header line {i} not understood: {line!r}")
    if fmt != ["binary_little_endian", "1.0"]:
        raise PlyFormatError(
            f"{path}: format {' '.join(fmt or ['(missing)'])!r}; only 'binary_little_endian 1.0' "
            "is read")
    names = [e[0] for e in elements]
    if names != ["vertex", "face"]:
        raise PlyFormatError(
            f"{path}: elements {names}; expected exactly ['vertex', 'face'] in that order")
    (_, n_vert, vprops), (_, n_face, fprops) = elements
    if [p[-1] for p in vprops] != ["x", "y", "z"] or any(
            len(p) != 2 or p[0] not in _FLOAT_TYPES for p in vprops):
        raise PlyFormatError(
            f"{path}: vertex properties {[' '.join(p) for p in vprops]}; expected exactly "
            "'float x', 'float y', 'float z' (no normals, colours or texture coordinates)")
    if (len(fprops) != 1 or len(fprops[0]) != 4 or fprops[0][0] != "list"
            or fprops[0][1] not in _COUNT_TYPES or fprops[0][2] not in _INDEX_TYPES
            or fprops[0][3] not in ("vertex_indices", "vertex_index")):
        raise PlyFormatError(
            f"{path}: face properties {[' '.join(p) for p in fprops]}; expected exactly "
            "'list uchar int vertex_indices'")
    return nl + 1, n_vert, n_face, _INDEX_TYPES[fprops[0][2]]


def load_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh from a binary little-endian PLY (the layout in the module docstring).

    Returns ``(vertices, faces)``: float32 ``(V, 3)`` and int32 ``(F, 3)``, in file order (no
    reordering, no merging). Raises :class:`PlyFormatError` for any other layout, non-triangle
    faces, a truncated file or out-of-range indices.
    """
    path = Path(path)
    raw = path.read_bytes()
    start, n_vert, n_face, index_type = _parse_header(raw, path)
    body = len(raw) - start
    v_bytes = 12 * n_vert
    face_dtype = np.dtype([("n", "u1"), ("i", index_type, (3,))])
    expected = v_bytes + face_dtype.itemsize * n_face
    if body < v_bytes:
        raise PlyFormatError(f"{path}: truncated: {body} data bytes, {v_bytes} needed for "
                             f"{n_vert} vertices alone")
    if body != expected:
        # Find the first non-triangle face to say so, else it is truncation / trailing data.
        off = start + v_bytes
        for k in range(n_face):
            if off >= len(raw):
                break
            n = raw[off]
            if n != 3:
                raise PlyFormatError(f"{path}: face {k} has {n} vertices; only triangles are read")
            off += face_dtype.itemsize
        raise PlyFormatError(f"{path}: {body} data bytes, expected {expected} for {n_vert} "
                             f"vertices and {n_face} triangles (truncated or trailing data)")
    vertices = np.frombuffer(raw, dtype="<f4", count=3 * n_vert, offset=start).reshape(-1, 3)
    recs = np.frombuffer(raw, dtype=face_dtype, count=n_face, offset=start + v_bytes)
    if n_face and not np.all(recs["n"] == 3):
        k = int(np.argmax(recs["n"] != 3))
        raise PlyFormatError(f"{path}: face {k} has {recs['n'][k]} vertices; only triangles "
                             "are read")
    faces = recs["i"].astype(np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= n_vert):
        raise PlyFormatError(f"{path}: vertex index out of range [0, {n_vert}): "
                             f"min {faces.min()}, max {faces.max()}")
    return np.ascontiguousarray(vertices, dtype=np.float32), faces.astype(np.int32)


def load_mesh(name: str) -> tuple[np.ndarray, np.ndarray]:
    """:func:`load_ply` of :func:`mesh_path` ``(name)``."""
    return load_ply(mesh_path(name))


# --- Building scenes ---------------------------------------------------------------------------

def box_walls(lo: Sequence[float], hi: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """A closed axis-aligned box from ``lo`` to ``hi``: 8 vertices, 12 triangles.

    The triangles are wound so that their normals ``(p1 - p0) x (p2 - p0)`` point into the box
    (the side a camera inside sees). Corner ``k`` is ``(hi if bit b of k else lo)`` per axis b.
    """
    lo = np.asarray(lo, dtype=np.float32)
    hi = np.asarray(hi, dtype=np.float32)
    corners = np.array([[(hi if (k >> b) & 1 else lo)[b] for b in range(3)] for k in range(8)],
                       dtype=np.float32)
    faces = []
    for axis in range(3):
        a1, a2 = (axis + 1) % 3, (axis + 2) % 3
        for side in (0, 1):
            quad = [(side << axis) | (i << a1) | (j << a2) for i, j in ((0, 0), (1, 0), (1, 1), (0, 1))]
            # quad winds counter-clockwise about +axis; the lo wall faces +axis (inward).
            if side == 1:
                quad = quad[::-1]
            faces += [[quad[0], quad[1], quad[2]], [quad[0], quad[2], quad[3]]]
    return corners, np.array(faces, dtype=np.int32)


def combine(meshes: Iterable[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate meshes ``[(vertices, faces), ...]`` into one; face indices are offset.

    The faces of mesh ``k`` come after those of meshes ``0..k-1``, in their own order.
    """
    vs, fs, base = [], [], 0
    for v, f in meshes:
        v = np.asarray(v, dtype=np.float32).reshape(-1, 3)
        f = np.asarray(f, dtype=np.int64).reshape(-1, 3)
        vs.append(v)
        fs.append(f + base)
        base += len(v)
    if not vs:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    return np.concatenate(vs).astype(np.float32), np.concatenate(fs).astype(np.int32)


def normalize_mesh(vertices: np.ndarray, size: float = 1.0,
                   center: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Scale and move ``vertices`` so that their bounding box is centred on ``center`` and its
    largest side is ``size`` (computed in float64, returned as float32)."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    scale = size / float(np.max(hi - lo))
    return ((v - (lo + hi) / 2) * scale + np.asarray(center, np.float64)).astype(np.float32)


def mesh_in_box(mesh: str | tuple[np.ndarray, np.ndarray], size: float = 1.0
                ) -> tuple[np.ndarray, np.ndarray, dict]:
    """A mesh (a name for :func:`load_mesh`, or ``(vertices, faces)``) normalized to ``size``
    (largest bounding-box side) and centred on the origin, inside a closed box of 12 wall
    triangles. Returns ``(vertices, faces, info)``; the mesh's faces come first.

    The box is ``size * (-1, -0.625, -1)`` to ``size * (1, 1.25, 1.25)``: not centred on the mesh,
    nor the centre on the box, so that no symmetry hides a bug. The centre (a camera-like
    point, where the A-PIT cube goes) and the light are outside the mesh's bounding box.
    All these numbers are dyadic, so with ``size`` a power of two they are exact in float32 and
    rays built from them (see :mod:`.raysets`) can lie exactly on the cube's seam planes.

    ``info`` keys:

    - ``name``: the mesh name (or ``"mesh"``)
    - ``box_lo``, ``box_hi``: float64 (3,), the closed box; ``closed``: True
    - ``mesh_faces``, ``wall_faces``: ``(start, stop)`` face ranges
    - ``center``: float32 (3,); ``light``: float32 (3,), a point light position
    - ``diagonal``: float, length of the box diagonal (the scale for tolerances)
    """
    if isinstance(mesh, str):
        name = mesh
        v, f = load_mesh(mesh)
    else:
        name = "mesh"
        v, f = mesh
    v = normalize_mesh(v, size)
    lo = np.array([-1.0, -0.625, -1.0]) * size
    hi = np.array([1.0, 1.25, 1.25]) * size
    walls = box_walls(lo, hi)
    vertices, faces = combine([(v, f), walls])
    info = {
        "name": name,
        "box_lo": lo,
        "box_hi": hi,
        "closed": True,
        "mesh_faces": (0, len(f)),
        "wall_faces": (len(f), len(f) + len(walls[1])),
        "center": (np.array([0.125, 0.1875, 0.8125]) * size).astype(np.float32),
        "light": (np.array([-0.5, 1.0, 0.625]) * size).astype(np.float32),
        "diagonal": float(np.linalg.norm(hi - lo)),
    }
    return vertices, faces, info


def bunny_box(size: float = 1.0):
    """The Stanford Bunny (bunny.ply, 4,968 triangles) inside a closed box; see :func:`mesh_in_box`."""
    return mesh_in_box("bunny", size)


def armadillo_box(size: float = 1.0):
    """The Armadillo (armadillo.ply, 69,188 triangles) inside a closed box; see :func:`mesh_in_box`."""
    return mesh_in_box("armadillo", size)


def happy_buddha_box(size: float = 1.0):
    """The Happy Buddha (happy_buddha.ply, 100,000 triangles) inside a closed box; see
    :func:`mesh_in_box`."""
    return mesh_in_box("happy_buddha", size)


def open_scene_info(vertices: np.ndarray, faces: np.ndarray, center: Sequence[float],
                    light: Sequence[float] | None = None, name: str = "mesh",
                    margin: float = 0.25) -> dict:
    """``info`` (the keys of :func:`mesh_in_box`) for a scene that is not enclosed: the "box" is
    the bounding box of the vertices and the centre, grown by ``margin`` times its diagonal, and
    ``closed`` is False (rays may escape). All faces count as the mesh."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    c = np.asarray(center, np.float64)
    pts = np.vstack([v, c[None]])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = margin * max(float(np.linalg.norm(hi - lo)), 1e-3)
    lo, hi = lo - pad, hi + pad
    if light is None:
        light = hi - 0.1 * (hi - lo)
    return {
        "name": name,
        "box_lo": lo,
        "box_hi": hi,
        "closed": False,
        "mesh_faces": (0, len(faces)),
        "wall_faces": (len(faces), len(faces)),
        "center": np.asarray(center, np.float32),
        "light": np.asarray(light, np.float32),
        "diagonal": float(np.linalg.norm(hi - lo)),
    }


# --- Small synthetic meshes (for the brute-force reference) ------------------------------------

def single_triangle() -> tuple[np.ndarray, np.ndarray]:
    """One triangle in the plane z = 0: (0,0,0), (1,0,0), (0,1,0)."""
    return (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32),
            np.array([[0, 1, 2]], np.int32))


def tetrahedron() -> tuple[np.ndarray, np.ndarray]:
    """A closed, outward-wound tetrahedron around the origin (not regular, so nothing lines up
    with the cube's axes)."""
    v = np.array([[1.0, 0.1, -0.7], [-0.9, 0.8, -0.6], [-0.2, -1.0, -0.5], [0.1, 0.05, 1.1]],
                 np.float32)
    f = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]], np.int32)
    c = v.astype(np.float64).mean(axis=0)
    for k, (a, b, d) in enumerate(f):  # make every face wind outward
        nrm = np.cross(v[b] - v[a], v[d] - v[a])
        if np.dot(nrm, v[a] - c) < 0:
            f[k] = [a, d, b]
    return v, f


def icosphere(level: int = 2, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A closed sphere: an icosahedron subdivided ``level`` times (20 * 4^level triangles)."""
    g = (1 + 5 ** 0.5) / 2
    v = [[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g], [0, -1, -g],
         [0, 1, -g], [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    for _ in range(level):
        cache: dict = {}

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:
                p = verts[a] + verts[b]
                verts.append(p / np.linalg.norm(p))
                cache[key] = len(verts) - 1
            return cache[key]

        nf = []
        for a, b, c in f:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        f = nf
    return (np.array(verts) * radius).astype(np.float32), np.array(f, np.int32)


def triangle_soup(n: int = 200, seed: int = 0, extent: float = 1.0,
                  degenerate: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``n`` random triangles (sides 2 % .. 50 % of ``extent``) in ``[-extent, extent]^3``,
    intersecting each other freely; with ``degenerate``, two zero-area triangles are appended
    (one with a repeated vertex, one with collinear vertices)."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-extent, extent, size=(n, 1, 3))
    size = extent * 10.0 ** rng.uniform(np.log10(0.02), np.log10(0.5), size=(n, 1, 1))
    tris = centres + size * rng.normal(size=(n, 3, 3)) / 2
    v = tris.reshape(-1, 3)
    if degenerate:
        p, q = rng.uniform(-extent, extent, size=(2, 3))
        # Collinear along x: y and z are identical, so the cross product is exactly 0 in float32.
        line = p + np.array([[0.0, 0, 0], [0.3 * extent, 0, 0], [0.7 * extent, 0, 0]])
        v = np.vstack([v, [p, p, q], line])
    return v.astype(np.float32), np.arange(len(v), dtype=np.int32).reshape(-1, 3)
