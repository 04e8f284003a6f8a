"""The stackless pre-order walk of a pixel's pseudo-interval tree: one move per call, shared
by the ``pit`` walk (:mod:`.walk`) and the ``fast`` walk (:mod:`.walk_fast`).

The tree (:class:`.trees.PitTrees`) has parent links (``parent``, -1 at the root), so the walk
needs no stack: a lane carries only its current ``node`` (-1 = the walk is over) and the
direction it reached it from, ``from_``:

* ``FROM_PARENT``: the lane has just arrived at ``node`` from above (or entered the tree at
  its root). Only then are the node's fragments handed out (``arrive``): their range
  ``[begin, begin + count)`` in the node-sorted fragment arrays. Then the lane goes down to
  the left child if it is wanted, else to the right child if it is wanted, else back up.
* ``FROM_LEFT``: it came back up from the left subtree: down to the right child if wanted,
  else up.
* ``FROM_RIGHT``: it came back up from the right subtree: up.

Going up, ``from_`` becomes ``FROM_LEFT`` or ``FROM_RIGHT`` by which child of the parent the
node is; going up from the root gives ``node = -1``.

Which intervals prune (the PIT's search, apit.md section 4): a node with discriminant ``d``
stores fragments whose interval contains ``d``; its left subtree holds only intervals with
``wmax < d``, its right subtree only intervals with ``wmin > d``. So for the ray's depth
range ``[lo, hi]`` the left child is wanted only where ``lo < d`` and the right child only
where ``hi > d``; every node on the way is visited (its fragments may overlap either way),
and a fragment the pruned subtrees hold cannot overlap ``[lo, hi]``.
"""
from __future__ import annotations

from typing import NamedTuple

import drjit as dr

from .packets import node_links, node_range
from .variant import types

T = types()
FROM_PARENT, FROM_LEFT, FROM_RIGHT = 0, 1, 2


class TreeMove(NamedTuple):
    """One move's outcome, lane by lane: ``arrive`` (the lane arrived at its node from above:
    that node's fragments ``[begin, begin + count)`` are to be scanned now), the node's
    discriminant ``disc``, and where the walk goes next, ``node`` / ``from_``."""
    arrive: object
    disc: object
    begin: object
    count: object
    node: object
    from_: object


def tree_move(trees, node, from_, lo, hi, packets=None) -> TreeMove:
    """One move of the stackless pre-order walk of ``trees`` (a :class:`.trees.PitTrees`) from
    ``node`` (reached from ``from_``) for the ray's depth range ``[lo, hi]``; lanes with
    ``node < 0`` read nothing (and go to node -1). ``packets`` (:class:`.packets.Packets`,
    the ``fast`` method's): read the node from its packed record (two packet loads) instead
    of six gathers; the same values."""
    ok = node >= 0
    if packets is not None:
        nd, L, R, P = node_links(packets, node, ok)
    else:
        nd = dr.gather(T.Float, trees.disc, node, ok)
        L = dr.gather(T.Int32, trees.left, node, ok)
        R = dr.gather(T.Int32, trees.right, node, ok)
        P = dr.gather(T.Int32, trees.parent, node, ok)
    go_l = (lo < nd) & (L >= 0)
    go_r = (hi > nd) & (R >= 0)
    arrive = ok & (from_ == FROM_PARENT)
    if packets is not None:
        b0, cnt = node_range(packets, node, arrive)
    else:
        b0 = dr.gather(T.UInt32, trees.frag_begin, node, arrive)
        cnt = dr.gather(T.UInt32, trees.frag_count, node, arrive)
    down_l = arrive & go_l
    down_r = (arrive & ~go_l & go_r) | ((from_ == FROM_LEFT) & go_r)
    up = ~down_l & ~down_r
    pl = dr.gather(T.Int32, trees.left, P, up & (P >= 0))
    new_node = dr.select(down_l, L, dr.select(down_r, R, P))
    new_from = dr.select(up, dr.select(pl == node, T.UInt32(FROM_LEFT), T.UInt32(FROM_RIGHT)),
                         T.UInt32(FROM_PARENT))
    return TreeMove(arrive, nd, b0, cnt, new_node, new_from)
