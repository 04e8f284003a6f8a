"""Sorted node lists of the ``fast`` method: each PIT node's fragments twice, once by
interval start and once by interval end, as in a centred interval tree.

Every fragment stored at a node with discriminant ``d`` contains ``d`` (the PIT's
invariant, :mod:`.trees`). For a ray depth range ``[lo, hi]`` in that pixel:

* ``hi < d``: a fragment overlaps iff ``wmin <= hi``; scanned by increasing ``wmin`` the
  scan stops at the first ``wmin > hi`` (list A);
* ``lo > d``: a fragment overlaps iff ``wmax >= lo``; scanned by decreasing ``wmax`` the
  scan stops at the first ``wmax < lo`` (list B);
* ``lo <= d <= hi``: every fragment of the node overlaps.

So a node costs its overlapping fragments plus at most one. The stop rules hold for any
``[lo, hi]`` because each list is sorted; which list is chosen only changes how early the
scan stops, never what is found.

Layout: fragment arrays of length ``2 F``: ``[0, F)`` is list A, ``[F, 2F)`` list B, each
node-contiguous with the same ranges as the PIT's node-sorted arrays (node ``k`` at
``node_begin[k] .. + node_count[k]`` in A, ``F + node_begin[k] ..`` in B). Each list's
order inside a node is a stable sort, so the layout depends on the input only.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr

from .cover import COVER_U, COVER_V
from .fragments import lanes_of
from .variant import types

T = types()


@dataclass
class NodeLists:
    frag_tri: object   # UInt32, 2F
    frag_wmin: object  # Float, 2F
    frag_wmax: object  # Float, 2F
    half: object       # F, the offset of list B (an opaque UInt32: no kernel depends on it)


def build_node_lists(frag_tri, wmin, wmax, order, node_of, node_begin) -> NodeLists:
    """``frag_tri, wmin, wmax``: pixel-sorted fragments; ``order``: the PIT's node-sorted
    position -> pixel-sorted index; ``node_of``: node of each pixel-sorted fragment;
    ``node_begin``: first node-sorted position of each node."""
    nf = dr.width(order)
    if nf == 0:
        z = dr.zeros(T.UInt32, 0)
        return NodeLists(z, dr.zeros(T.Float, 0), dr.zeros(T.Float, 0), dr.opaque(T.UInt32, 0))
    # Key of each node-sorted position: the start of its node's range (monotone in the
    # position, equal inside a node), so a stable sort by it restores the node ranges.
    range_key = dr.gather(T.UInt32, node_begin, dr.gather(T.UInt32, node_of, order))
    lo = dr.gather(T.Float, wmin, order)
    hi = dr.gather(T.Float, wmax, order)
    dr.eval(range_key, lo, hi)
    out = []
    for key in (lo, -hi):  # A: by wmin ascending; B: by wmax descending
        p = dr.argsort(key)  # stable
        p = dr.gather(T.UInt32, p, dr.argsort(dr.gather(T.UInt32, range_key, p)))
        out.append(dr.gather(T.UInt32, order, p))
    src = dr.zeros(T.UInt32, 2 * nf)
    dr.scatter(src, out[0], dr.arange(T.UInt32, nf))
    # Opaque: a literal size would compile a new kernel for every scene.
    dr.scatter(src, out[1], dr.opaque(T.UInt32, nf) + dr.arange(T.UInt32, nf))
    res = NodeLists(dr.gather(T.UInt32, frag_tri, src), dr.gather(T.Float, wmin, src),
                    dr.gather(T.Float, wmax, src), dr.opaque(T.UInt32, nf))
    dr.eval(res.frag_tri, res.frag_wmin, res.frag_wmax)
    return res


@dataclass
class PixelLists:
    """Each pixel's fragments sorted by depth, for the ``fast`` walk's direct path: a ray
    whose stretch in a pixel reaches the end of the ray (a ray from the centre, or one aimed
    at it: camera rays, shadow rays to a light-centred structure) scans that pixel's list
    instead of walking its tree (:mod:`.walk_fast`).

    The lists belong to their own, finer A-Buffer of the same centre (``resolution`` pixels
    per face side, a multiple of the structure's N, with the same exact padded fragments):
    fewer triangles per pixel, so a camera ray tests fewer. Stored in the structure's
    fragment arrays after the node lists: list A (pixel-contiguous, ``wmin`` ascending inside
    a pixel) from ``a``, list B (``wmax`` descending) from ``b``; fine pixel ``p``'s entries
    are ``a + offset[p] .. + count[p]`` (and likewise from ``b``). The stop rules of the node
    lists hold unchanged (each list is sorted): A stops at the first ``wmin > hi``, B at the
    first ``wmax < lo``. ``a`` and ``b`` are opaque UInt32 (no kernel depends on them)."""
    a: object
    b: object
    count: object
    offset: object
    resolution: int
    #: Per entry of the structure's fragment arrays (UInt32): the fragment's coverage mask
    #: in its fine pixel (:func:`.cover.cover_mask`; every bit set on the node lists' entries, which
    #: the direct path never reads); None without a direct grid.
    cover: object = None
    #: The face-coordinate padding the masks were built with (:data:`.cover.COVER_PAD`).
    pad_uv: float = 0.0
    #: Sub-cell lists of the crowded pixels (:func:`build_sub_lists`; None without them):
    #: per fine pixel its crowded rank (NONE: not crowded), the table of ``SUB_SLOTS``
    #: ``(offset, count)`` pairs per crowded pixel, and the bases of the sub-lists' entries
    #: in the fragment arrays, in list A and list B order (opaque UInt32).
    crowd: object = None
    sub_table: object = None
    sub_a: object = None
    sub_b: object = None
    #: Per entry of the structure's fragment arrays (Float): its list's reach up to it
    #: (:func:`running_reach`: list A's largest ``wmax`` so far, list B's smallest
    #: ``wmin``), for the direct path's skip over a long list's entries that lie wholly
    #: before the ray's depth range (:func:`.walk_fast.skip_ahead`); None: no skip.
    reach: object = None


#: A fine pixel with more fragments than this gets sub-cell lists (:func:`build_sub_lists`).
SUB_LIST_MIN = 8
#: Slots per crowded pixel in the sub-list table: one per sub-cell, and the whole pixel.
SUB_SLOTS = COVER_U * COVER_V + 1
NONE32 = 0xFFFFFFFF


def build_sub_lists(frag_pixel, cover, order_a, order_b, count, offset, max_entries: int):
    """Sub-cell lists of the crowded fine pixels (more than :data:`SUB_LIST_MIN`
    fragments, whose sub-cell lists would be at most half as long as the pixel's on
    average): for each sub-cell ``b`` of such a pixel, the pixel's fragments whose
    coverage mask has bit ``b``, in list A's order (``order_a``: the pixel-sorted
    fragments' permutation, ``wmin`` ascending in each pixel) and in list B's, so that the
    stop rules hold unchanged. A ray whose stretch's mask is the one bit ``b`` can hit no
    other fragment of the pixel (:func:`.cover.cover_mask`), so it scans that sub-list instead of
    the pixel's.

    Returns None where no pixel is crowded, or where the sub-lists would hold more than
    ``max_entries`` entries (the caller's memory budget; they are an economy, never needed
    for an answer), else ``(src_a, src_b, table, crowd, first_a, first_b)``:
    ``src_a`` / ``src_b`` the sub-lists' entries as indices into the pixel-sorted
    fragments (sub-list ``(rank, b)`` contiguous, ranks and bits in order); ``table``,
    UInt32, ``2 SUB_SLOTS`` words per crowded pixel, slot ``b < 32``: the sub-list's
    ``(offset from the sub-lists' base, count)``, slot 32: the pixel's own ``(offset,
    count)``; ``crowd``, per fine pixel, its rank among the crowded ones or NONE;
    ``first_a`` / ``first_b``, per entry of ``src_a`` / ``src_b``, where its sub-list starts
    (from the sub-lists' base: the offset of its table slot)."""
    # Crowded: more than SUB_LIST_MIN fragments, and a sub-cell's list at most half the
    # pixel's on average (sum of the masks' bits <= 16 x count): a pixel whose fragments
    # mostly cover it whole (walls) gains little and would copy each of them 32 times.
    bits = dr.zeros(T.UInt32, dr.width(count))
    dr.scatter_reduce(dr.ReduceOp.Add, bits, dr.popcnt(cover), frag_pixel)
    crowded = (count > SUB_LIST_MIN) & (2 * bits <= COVER_U * COVER_V * count)
    ncrowd = int(dr.count(crowded)[0]) if dr.width(count) else 0
    if ncrowd == 0:
        return None
    rank = dr.prefix_sum(T.UInt32(crowded))
    crowd = dr.select(crowded, rank, T.UInt32(NONE32))
    nsub = COVER_U * COVER_V

    def expand(order):
        pix = dr.gather(T.UInt32, frag_pixel, order)
        cov = dr.gather(T.UInt32, cover, order)
        r = dr.gather(T.UInt32, crowd, pix)
        nb = dr.select(r != NONE32, dr.popcnt(cov), 0)
        dr.eval(nb)
        total = int(dr.sum(nb)[0])
        if total > max_entries:
            return None
        e, j = lanes_of(nb, total)  # the entry of each copy, and which of its bits
        bits = dr.gather(T.UInt32, cov, e)
        # the j-th set bit of the entry's mask
        bits, j = dr.while_loop((bits, j), lambda b, k: k > 0,
                                lambda b, k: (b & (b - 1), k - 1))
        key = dr.gather(T.UInt32, r, e) * nsub + dr.tzcnt(bits)
        dr.eval(key)
        srt = dr.argsort(key)  # stable: each sub-list keeps the list's order
        src = dr.gather(T.UInt32, order, dr.gather(T.UInt32, e, srt))
        return src, dr.gather(T.UInt32, key, srt)

    first = expand(order_a)
    if first is None:
        return None
    src_a, key_a = first
    src_b, key_b = expand(order_b)
    sub_count = dr.zeros(T.UInt32, ncrowd * nsub)
    dr.scatter_reduce(dr.ReduceOp.Add, sub_count, T.UInt32(1), key_a)
    sub_off = dr.prefix_sum(sub_count)
    table = dr.zeros(T.UInt32, 2 * SUB_SLOTS * ncrowd)
    slot = dr.arange(T.UInt32, ncrowd * nsub)
    row = slot // nsub
    at = 2 * (row * SUB_SLOTS + (slot - row * nsub))
    dr.scatter(table, sub_off, at)
    dr.scatter(table, sub_count, at + 1)
    which = dr.compress(crowded)
    at = 2 * (dr.arange(T.UInt32, ncrowd) * SUB_SLOTS + nsub)
    dr.scatter(table, dr.gather(T.UInt32, offset, which), at)
    dr.scatter(table, dr.gather(T.UInt32, count, which), at + 1)
    first_a = dr.gather(T.UInt32, sub_off, key_a)
    first_b = dr.gather(T.UInt32, sub_off, key_b)
    dr.eval(src_a, src_b, table, crowd, first_a, first_b)
    return src_a, src_b, table, crowd, first_a, first_b


def running_reach(wmin, wmax, start, is_b, longest: int):
    """Per entry of sorted lists laid out contiguously (entry ``k``'s list starts at
    ``start[k]``): in a list A (``is_b`` False) the largest ``wmax`` of the list's entries up
    to ``k`` (inclusive), in a list B the smallest ``wmin``. Along a list A it never falls
    and along a list B it never rises, so a binary search finds the first entry whose reach
    meets a depth range: every entry before it lies wholly in front of the range (A) or
    behind it (B) (:func:`.walk_fast.skip_ahead`). ``longest``: the longest list's length
    (the scan takes ``ceil(log2(longest))`` evaluated rounds, a Hillis-Steele scan clipped
    at each list's start)."""
    v = dr.select(is_b, -wmin, wmax)
    idx = dr.arange(T.UInt32, dr.width(v))
    dr.eval(v)
    step = 1
    while step < longest:
        ok = idx >= start + step
        v = dr.select(ok, dr.maximum(v, dr.gather(T.Float, v, idx - step, ok)), v)
        dr.eval(v)
        step *= 2
    out = dr.select(is_b, -v, v)
    dr.eval(out)
    return out


def pixel_sorted(frag_pixel, key):
    """Permutation of the pixel-sorted fragments that keeps pixels contiguous (in pixel
    order) and sorts each pixel's fragments by ``key`` ascending (stable)."""
    p = dr.argsort(key)
    return dr.gather(T.UInt32, p, dr.argsort(dr.gather(T.UInt32, frag_pixel, p)))
