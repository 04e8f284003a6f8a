"""Packed records of the ``fast`` method (``FastOptions.packets``): what one walk step reads
of a triangle, a fragment or a tree node, stored contiguously so that Dr.Jit loads it with
packet loads (``dr.gather`` of a power-of-two group of adjacent values,
``JitFlag.PacketOps``) instead of one scattered gather per value.

Layouts (all 32-bit words, little-endian as the arrays they copy):

- ``tris``: Float, 12 words per triangle record: record ``s``'s corner ``c`` at
  ``[4 (3 s + c), 4 (3 s + c) + 3)`` as ``(x, y, z, w)``; one ``Array4f`` gather per corner
  (3 per test, against 9 scalar ones). The records may be in an order of their own
  (``FastOptions.spatial_order``: Morton order of the centroids, so that the triangles of
  one pixel lie near each other in memory): corner 0's ``w`` is ``bits(t)``, the triangle
  (the caller's row of ``faces``) the record holds, which a hit reports without a further
  gather. The other corners' ``w`` is 0.
- ``frags``: Float, 4 words per fragment (the walk's fragment order): ``(wmin, wmax,
  bits(record of its triangle), bits(cover))``; one ``Array4f`` gather per fragment read
  (against 2 + 1 + 1);
  ``cover`` is the direct path's coverage mask (:func:`.cover.cover_mask`), all bits
  set where there is none.
- ``pixels`` (the direct grid, :class:`.node_lists.PixelLists`): UInt32, 4 words per fine
  pixel: ``(offset, count, bits(first wmin of list A), bits(first wmax of list B))``, the
  pixel's list range and depth range in one ``Array4u`` gather (against 4); ``(0, 0, 0, 0)``
  without a direct grid. A crowded pixel (one with sub-cell lists,
  :func:`.node_lists.build_sub_lists`) has :data:`CROWDED` set in the count and its rank
  among the crowded pixels in place of list B's first wmax.
- ``near``: UInt32, the record of each triangle of the near list (``NearList.tris``).
- ``nodes``: UInt32, 8 words per tree node: ``(bits(disc), left, right, parent, frag_begin,
  frag_count, 0, 0)``; one ``Array4u`` gather per tree move and one more on arrival at a node
  (against 4 + 2). ``left``/``right``/``parent`` are Int32 bit patterns (-1: none).

Invariant: the records are copies of :class:`.accel.TriangleArrays`,
:class:`.accel.FragmentArrays` and :class:`.trees.PitTrees` (built from them at the end of
the build, never written after), so the walk reads the same values either way (a triangle
named by its record instead of its index); the ``pit`` and ``abuffer`` methods do not use
them. Memory: 48 bytes per triangle, 16 per fragment, 32 per node, 4 per near triangle,
counted in ``stats["bytes"]``.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr

from .cover import ALL_COVER
from .node_lists import NONE32
from .variant import types

T = types()


@dataclass(frozen=True)
class Packets:
    tris: object
    frags: object
    nodes: object
    nbytes: int
    pixels: object = None
    near: object = None


#: The count word's flag of a crowded pixel's record.
CROWDED = 0x80000000


def build_packets(tris, frags, trees, pixel_lists=None, order=None, near=None) -> Packets:
    """The packed copies of ``tris`` (:class:`.accel.TriangleArrays`: px, py, pz per corner),
    ``frags`` (:class:`.accel.FragmentArrays`, with the coverage masks of ``pixel_lists``,
    :class:`.node_lists.PixelLists`, where the structure has a direct grid), ``trees``
    (:class:`.trees.PitTrees`), the direct grid's per-pixel records and the near list
    ``near`` (:class:`.accel.NearList`). ``order`` (int64 NumPy permutation of the
    triangles, None: their own order): record ``s`` holds triangle ``order[s]``."""
    cover = None if pixel_lists is None else pixel_lists.cover
    nc = dr.width(tris.px)  # corners = 3 x triangles
    nt = nc // 3
    record_of = None  # record of each triangle (None: its own index)
    if order is None or nt == 0:
        tri_rec = triangle_records(tris.px, tris.py, tris.pz)
    else:
        rec_tri = T.UInt32(order.astype("uint32"))
        record_of = dr.zeros(T.UInt32, nt)
        dr.scatter(record_of, dr.arange(T.UInt32, nt), rec_tri)
        k = dr.arange(T.UInt32, nc)
        src = dr.gather(T.UInt32, rec_tri, k // 3) * 3 + k % 3  # the corner each slot copies
        tri_rec = triangle_records(*(dr.gather(T.Float, a, src) for a in (tris.px, tris.py, tris.pz)),
                                   rec_tri)
    nf = dr.width(frags.tri)
    frag_rec = dr.zeros(T.Float, 4 * nf)
    k = dr.arange(T.UInt32, nf) * 4
    dr.scatter(frag_rec, frags.wmin, k)
    dr.scatter(frag_rec, frags.wmax, k + 1)
    frag_records = (T.UInt32(frags.tri) if record_of is None
                    else dr.gather(T.UInt32, record_of, T.UInt32(frags.tri)))
    dr.scatter(frag_rec, dr.reinterpret_array(T.Float, frag_records), k + 2)
    if cover is not None and dr.width(cover) == nf:
        dr.scatter(frag_rec, dr.reinterpret_array(T.Float, T.UInt32(cover)), k + 3)
    else:
        dr.scatter(frag_rec, dr.reinterpret_array(T.Float, dr.full(T.UInt32, ALL_COVER, nf)),
                   k + 3)
    nn = dr.width(trees.disc)
    node_rec = dr.zeros(T.UInt32, 8 * nn)
    k = dr.arange(T.UInt32, nn) * 8
    for c, a in enumerate((dr.reinterpret_array(T.UInt32, T.Float(trees.disc)),
                           dr.reinterpret_array(T.UInt32, T.Int32(trees.left)),
                           dr.reinterpret_array(T.UInt32, T.Int32(trees.right)),
                           dr.reinterpret_array(T.UInt32, T.Int32(trees.parent)),
                           T.UInt32(trees.frag_begin), T.UInt32(trees.frag_count))):
        dr.scatter(node_rec, a, k + c)
    npx = 0 if pixel_lists is None or pixel_lists.resolution == 0 else dr.width(pixel_lists.count)
    pix_rec = dr.zeros(T.UInt32, 4 * max(npx, 1))
    if npx:
        k = dr.arange(T.UInt32, npx) * 4
        off, cnt = T.UInt32(pixel_lists.offset), T.UInt32(pixel_lists.count)
        has = cnt > 0
        first_a = dr.gather(T.Float, frags.wmin, pixel_lists.a + off, has)
        first_b = dr.gather(T.Float, frags.wmax, pixel_lists.b + off, has)
        fourth = dr.reinterpret_array(T.UInt32, first_b)
        if pixel_lists.crowd is not None:
            crowded = pixel_lists.crowd != NONE32
            fourth = dr.select(crowded, pixel_lists.crowd, fourth)
            cnt = dr.select(crowded, cnt | CROWDED, cnt)
        for c, a in enumerate((off, cnt, dr.reinterpret_array(T.UInt32, first_a), fourth)):
            dr.scatter(pix_rec, a, k + c)
    near_rec = None
    if near is not None:
        near_rec = (dr.gather(T.UInt32, record_of, T.UInt32(near.tris))
                    if record_of is not None and near.count else T.UInt32(near.tris))
    dr.eval(tri_rec, frag_rec, node_rec, pix_rec, near_rec)
    nn_near = 0 if near is None else dr.width(near.tris)
    return Packets(tri_rec, frag_rec, node_rec,
                   16 * nc + 16 * nf + 32 * nn + 16 * npx + 4 * nn_near, pix_rec, near_rec)


def pixel_record(p: Packets, pixel, active):
    """``(offset, count, first wmin of list A, first wmax of list B)`` of direct-grid pixel
    ``pixel``: one packet load."""
    r = dr.gather(T.Array4u, p.pixels, pixel, active)
    return r[0], r[1], dr.reinterpret_array(T.Float, r[2]), dr.reinterpret_array(T.Float, r[3])


def triangle_records(px, py, pz, prim_of=None):
    """The packed triangle records (Float, 12 words per triangle, the ``tris`` layout) of
    the corner arrays ``px, py, pz`` (corner ``c`` of record ``t`` at ``3 t + c``);
    corner 0's fourth word is ``bits(prim_of[t])`` (``t`` where ``prim_of`` is None)."""
    nc = dr.width(px)
    rec = dr.zeros(T.Float, 4 * nc)
    k = dr.arange(T.UInt32, nc) * 4
    for c, a in enumerate((px, py, pz)):
        dr.scatter(rec, a, k + c)
    nt = nc // 3
    if nt == 0:  # (an empty scene's placeholder corner: no triangle, no row)
        return rec
    prim = dr.arange(T.UInt32, nt) if prim_of is None else T.UInt32(prim_of)
    dr.scatter(rec, dr.reinterpret_array(T.Float, prim), dr.arange(T.UInt32, nt) * 12 + 3)
    return rec


def _records(records, tri, active):
    """The three corner records (Array4f) of triangle record ``tri``: three packet loads."""
    return [dr.gather(T.Array4f, records, tri * 3 + c, active) for c in range(3)]


def corners(records, tri, active):
    """The three corners (Array3f) of triangle ``tri`` in ``records``
    (:func:`triangle_records`): three packet loads."""
    return [T.Array3f(r[0], r[1], r[2]) for r in _records(records, tri, active)]


def tri_vertices_prim(p: Packets, tri, active):
    """``(p0, p1, p2, prim)``: the corners of triangle record ``tri`` (a packed fragment's or
    :attr:`Packets.near`'s) and the triangle it holds (UInt32): three packet loads."""
    rs = _records(p.tris, tri, active)
    return (*(T.Array3f(r[0], r[1], r[2]) for r in rs), dr.reinterpret_array(T.UInt32, rs[0][3]))


def fragment(p: Packets, idx, active):
    """``(wmin, wmax, tri)`` of fragment ``idx``: one packet load."""
    r = dr.gather(T.Array4f, p.frags, idx, active)
    return r[0], r[1], dr.reinterpret_array(T.UInt32, r[2])


def fragment_cover(p: Packets, idx, active):
    """``(wmin, wmax, tri, cover)`` of fragment ``idx``: one packet load."""
    r = dr.gather(T.Array4f, p.frags, idx, active)
    return (r[0], r[1], dr.reinterpret_array(T.UInt32, r[2]),
            dr.reinterpret_array(T.UInt32, r[3]))


def node_links(p: Packets, node, active):
    """``(disc, left, right, parent)`` of tree node ``node``: one packet load."""
    r = dr.gather(T.Array4u, p.nodes, T.UInt32(node) * 2, active)
    return (dr.reinterpret_array(T.Float, r[0]), dr.reinterpret_array(T.Int32, r[1]),
            dr.reinterpret_array(T.Int32, r[2]), dr.reinterpret_array(T.Int32, r[3]))


def node_range(p: Packets, node, active):
    """``(frag_begin, frag_count)`` of tree node ``node``: one packet load."""
    r = dr.gather(T.Array4u, p.nodes, T.UInt32(node) * 2 + 1, active)
    return r[0], r[1]
