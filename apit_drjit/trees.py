"""The paper's pseudo-interval tree (PIT), one per pixel, built by online insertion.

Online insertion (apit.md section 4), per pixel, fragments in their insertion order
(increasing triangle index): at a node with discriminant ``d`` an interval
``[wmin, wmax]`` that contains ``d`` is stored there; otherwise it goes left if
``wmax < d``, right if ``wmin > d``; reaching an empty child creates a node with
discriminant ``(wmin + wmax) / 2`` holding it.

Data-parallel form (same tree, bit for bit): a node's discriminant comes from the
*first* interval, in insertion order, that reaches its empty slot; every other interval
follows a path fixed by the discriminants above it. So the tree is built level by
level: in round ``r`` every unplaced fragment sits at a node of depth ``r``, is either
stored there or picks the child slot on its side; the minimum insertion index per slot
(an atomic min) elects the creator of each new node; the rest step into it. The Python
loop runs over tree levels (the height), never over pixels or fragments.

Layout (the paper's node list and entry matrix, flat):
``disc`` (float32), ``left``, ``right``, ``parent`` (int32, -1 = none),
``frag_begin``, ``frag_count`` (uint32: the node's fragments are contiguous in the
node-sorted fragment arrays, in insertion order; this replaces the paper's per-node
linked list, same content; those arrays are also pixel-contiguous, each pixel's fragments
in the same range as in the pixel-sorted A-Buffer), ``depth`` (uint32, root = 0), and ``entry`` (int32 per
pixel: root node or -1).
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr

from .variant import types

T = types()
NONE = 0xFFFFFFFF


@dataclass
class PitTrees:
    disc: object
    left: object
    right: object
    parent: object
    frag_begin: object
    frag_count: object
    depth: object
    entry: object
    order: object  # permutation: node-sorted position -> pixel-sorted fragment index
    node_of: object = None  # node of each pixel-sorted fragment (UInt32)


def build_pit(frag_pixel, wmin, wmax, count, offset, npix: int) -> PitTrees:
    """Build every pixel's PIT from pixel-sorted fragments (see module docstring)."""
    nf = dr.width(frag_pixel)
    g_all = dr.arange(T.UInt32, nf)
    # Round 0: the first fragment of each non-empty pixel creates the root.
    first = g_all == dr.gather(T.UInt32, offset, frag_pixel)
    roots = dr.compress(first)
    nroots = dr.width(roots)
    cap = max(nf, 1)
    disc = dr.zeros(T.Float, cap)
    child = dr.full(T.UInt32, NONE, 2 * cap)  # child[2*node + side], side 0 = left
    parent = dr.full(T.UInt32, NONE, cap)
    depth = dr.zeros(T.UInt32, cap)
    node_of = dr.full(T.UInt32, NONE, max(nf, 1))  # final node of each fragment
    entry = dr.full(T.UInt32, NONE, npix)
    if nroots:
        rid = dr.arange(T.UInt32, nroots)
        dr.scatter(disc, 0.5 * (dr.gather(T.Float, wmin, roots) + dr.gather(T.Float, wmax, roots)), rid)
        dr.scatter(node_of, rid, roots)
        dr.scatter(entry, rid, dr.gather(T.UInt32, frag_pixel, roots))
    dr.eval(disc, node_of, entry)
    nnodes = nroots
    # Active fragments: not yet placed, each with its current node.
    act = dr.compress(~first)
    cur = dr.gather(T.UInt32, entry, dr.gather(T.UInt32, frag_pixel, act))
    dr.eval(act, cur)
    level = 0
    slot_min = dr.full(T.UInt32, NONE, 2 * cap)
    # In round ``level`` every fragment still moving sits at depth ``level - 1`` of its
    # pixel's tree, whose nodes each hold a fragment of that pixel: no build needs more
    # rounds than the fullest pixel has fragments.
    rounds = int(dr.max(count)[0]) if dr.width(act) else 0
    while dr.width(act):
        level += 1
        if level > rounds:
            raise RuntimeError(
                f"build_pit: {dr.width(act)} fragment(s) still unplaced after {level - 1} "
                f"rounds, more than the {rounds} fragments of the fullest pixel allow: the "
                f"fragment arrays are inconsistent (each pixel's count[pixel] fragments must "
                f"be contiguous from offset[pixel]) or a device step went wrong")
        lo = dr.gather(T.Float, wmin, act)
        hi = dr.gather(T.Float, wmax, act)
        d = dr.gather(T.Float, disc, cur)
        here = (lo <= d) & (d <= hi)
        dr.scatter(node_of, cur, act, here)
        side = dr.select(lo > d, T.UInt32(1), T.UInt32(0))
        slot = 2 * cur + side
        go = ~here
        ch = dr.gather(T.UInt32, child, slot, go)
        empty = go & (ch == NONE)
        dr.scatter_reduce(dr.ReduceOp.Min, slot_min, act, slot, empty)
        dr.eval(node_of, slot_min, ch)
        won = empty & (dr.gather(T.UInt32, slot_min, slot, empty) == act)
        widx = dr.compress(won)
        k = dr.width(widx)
        if k:
            # Opaque: a literal would make every round compile a new kernel.
            new_id = dr.opaque(T.UInt32, nnodes) + dr.arange(T.UInt32, k)
            wa = dr.gather(T.UInt32, act, widx)
            ws = dr.gather(T.UInt32, slot, widx)
            dr.scatter(disc, 0.5 * (dr.gather(T.Float, wmin, wa) + dr.gather(T.Float, wmax, wa)), new_id)
            dr.scatter(parent, ws >> 1, new_id)
            dr.scatter(depth, dr.opaque(T.UInt32, level), new_id)
            dr.scatter(child, new_id, ws)
            dr.scatter(node_of, new_id, wa)
            dr.eval(disc, parent, depth, child, node_of)
            nnodes += k
        # Fragments that moved on (not stored here, not a creator) step into the child.
        moving = go & ~won
        nxt = dr.gather(T.UInt32, child, slot, moving)
        keep = dr.compress(moving)
        act = dr.gather(T.UInt32, act, keep)
        cur = dr.gather(T.UInt32, nxt, keep)
        dr.eval(act, cur)
    # Node-sorted fragment order (stable: insertion order inside each node), then stably
    # re-sorted by pixel: a pixel's fragments stay contiguous (the same range as in the
    # pixel-sorted arrays, so a pixel can also be scanned as a plain list) and inside it each
    # node's fragments stay contiguous.
    fcount = dr.zeros(T.UInt32, max(nnodes, 1))
    fbegin = dr.zeros(T.UInt32, max(nnodes, 1))
    if nf:
        by_node = dr.argsort(node_of)
        order = dr.gather(T.UInt32, by_node, dr.argsort(dr.gather(T.UInt32, frag_pixel, by_node)))
        dr.scatter_reduce(dr.ReduceOp.Add, fcount, T.UInt32(1), node_of)
        fbegin = dr.full(T.UInt32, NONE, max(nnodes, 1))
        dr.scatter_reduce(dr.ReduceOp.Min, fbegin, dr.arange(T.UInt32, nf),
                          dr.gather(T.UInt32, node_of, order))
    else:
        order = dr.zeros(T.UInt32, 0)
    n = max(nnodes, 1)
    ids = dr.arange(T.UInt32, n)
    valid = ids < nnodes

    def as_i32(a):
        a = dr.gather(T.UInt32, a, ids) if dr.width(a) != n else a
        return dr.select(valid & (a != NONE), T.Int32(a), T.Int32(-1))

    left = as_i32(dr.gather(T.UInt32, child, 2 * ids))
    right = as_i32(dr.gather(T.UInt32, child, 2 * ids + 1))
    par = as_i32(dr.gather(T.UInt32, parent, ids))
    disc_n = dr.gather(T.Float, disc, ids)
    depth_n = dr.gather(T.UInt32, depth, ids)
    entry_i = dr.select(entry != NONE, T.Int32(entry), T.Int32(-1))
    dr.eval(order, fcount, fbegin, left, right, par, disc_n, depth_n, entry_i)
    return PitTrees(disc_n, left, right, par, fbegin, fcount, depth_n, entry_i, order, node_of)
