"""The pseudo-interval tree build (``apit_drjit.trees.build_pit``) on hand-made pixels.

References: the trees below are worked out by hand from the insertion rule of
``docs/apit.md`` (a fragment stays at the first node whose discriminant its interval holds,
else goes left or right, and creates the node of an empty slot; the lowest fragment index
wins a contested slot). A build that cannot finish is an error that names the limit, not a
loop without end.
"""
from __future__ import annotations

import apit_mitsuba  # noqa: F401  (first: libLLVM, variant, plugin)

import numpy as np
import pytest

from apit_drjit.trees import build_pit
from apit_drjit.variant import types

T = types()


def _build(intervals, count):
    """``build_pit`` of pixel-sorted fragments: ``count[p]`` of ``intervals`` per pixel."""
    lo = np.array([a for a, _ in intervals], np.float32)
    hi = np.array([b for _, b in intervals], np.float32)
    count = np.array(count, np.uint32)
    offset = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.uint32)
    pixel = np.repeat(np.arange(len(count), dtype=np.uint32), count)
    return build_pit(T.UInt32(pixel), T.Float(lo), T.Float(hi), T.UInt32(count),
                     T.UInt32(offset), len(count))


def test_chain_of_disjoint_intervals_builds_the_hand_made_tree():
    # [0,1] is the root (disc 0.5); [2,3] goes right and creates node 1 (disc 2.5) in round
    # 1, where [4,5] loses the slot; [4,5] goes right of node 1 in round 2 (node 2, disc
    # 4.5). [0.25, 0.75] holds 0.5: it stays at the root.
    tr = _build([(0, 1), (2, 3), (4, 5), (0.25, 0.75)], [4])
    assert np.array(tr.disc).tolist() == [0.5, 2.5, 4.5]
    assert np.array(tr.right).tolist() == [1, 2, -1]
    assert np.array(tr.left).tolist() == [-1, -1, -1]
    assert np.array(tr.depth).tolist() == [0, 1, 2]
    assert np.array(tr.node_of).tolist() == [0, 1, 2, 0]


def test_inconsistent_counts_are_an_error_not_an_endless_build():
    # The chain above, its pixel's count given as 1: it needs 2 rounds, which no consistent
    # input with at most 1 fragment per pixel could.
    with pytest.raises(RuntimeError, match=r"still unplaced after 1 rounds.*fullest pixel"):
        build_pit(T.UInt32([0, 0, 0]), T.Float([0, 2, 4]), T.Float([1, 3, 5]), T.UInt32([1]),
                  T.UInt32([0]), 1)
