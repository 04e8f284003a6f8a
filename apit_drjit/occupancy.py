"""Depth-slice occupancy of pixel tiles: the empty-space skipping of the ``fast`` method.

A *tile* of level ``l`` is a square of ``2^l x 2^l`` pixels of one cube face (clipped at
the face border when N is not a power of two); level 0 is the pixel itself and the top
level ``L = ceil(log2 N)`` is the whole face. Each tile holds the depth range
``[lo, hi]`` of all fragments of its pixels and a 32-bit mask over 32 uniform slices of
that range: bit ``b`` is set when some fragment's depth interval reaches slice ``b``
(uniform depth subdivision of a cube-mapped A-Buffer, as in Vardis et al., I3D 2016, here
per tile, so that each tile's slices are as fine as its own contents allow). In a closed
room, a tile holding a near object and the far wall has the gap between them empty, and a
ray segment inside the gap skips the tile.

Slice of depth ``w`` in a tile: ``x(w) = (w - lo) * 32 / max(hi - lo, tiny)``,
``b = clamp(floor(x), 0, 31)`` (depth: view-space z along the face's major axis, world
units). Invariant (what makes skipping exact): a fragment ``[wmin, wmax]`` sets the bits
``b(wmin) .. b(wmax)``, a ray segment with depth range ``[wa, wb]`` asks for the bits
``b(wa) .. b(wb)``, and the tile is empty for it when ``wb < lo`` or ``wa > hi`` or no asked
bit is set. An overlap of the two intervals always shares a bit, exactly, with no margin: both
sides compute ``b`` by the same function (:func:`_slice` of :func:`slice_coordinate`) of the
same float32 ``(w, lo, hi)`` (the tile's own ``lo, hi``, gathered from the same arrays), and
every step of it (``w - lo``, the product with the same positive factor ``32 / max(hi - lo,
tiny)``, finite for any tile of finite range, ``floor``, the clamp; IEEE rounding is monotone)
is non-decreasing in ``w``. So if
the intervals overlap, ``w* = max(wa, wmin)`` lies in both, and ``b(w*)`` lies between
``b(wa)`` and ``b(wb)`` and between ``b(wmin)`` and ``b(wmax)``. Infinite ray ends (a
segment running to ``t = inf``) give ``x = +-inf``, clamped to slice 31 or 0, the same
monotone order. (A margin of 1/256 slice on the build side used to widen the fragment's
bits; it could not change an answer and was removed, issue 17. What does break skipping is
build and query computing ``b`` differently: ``tests/test_depth_margins.py`` checks touching
intervals against the exact overlap.) Empty tiles have ``lo = inf, hi = -inf``.

Layout: per level ``l``, at ``level_offset[l]``, tile ``(f, tj, ti)`` at
``level_offset[l] + (f * m_l + tj) * m_l + ti`` with ``m_l = ceil(N / 2^l)`` tiles per face
side; arrays ``lo``, ``hi`` (Float) and ``masks`` (UInt32).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr

from .variant import types

T = types()
BINS = 32
TINY = 1e-30


def levels(n: int) -> int:
    """Top level ``L`` (its single tile is the whole face) for N pixels per face side."""
    return math.ceil(math.log2(n)) if n > 1 else 0


def tiles_per_side(n: int, level: int) -> int:
    return ((n - 1) >> level) + 1


def slice_coordinate(w, lo, hi):
    """``x(w)`` of the module docstring (Float, slices; may be outside [0, 32) or inf)."""
    return (w - lo) * (BINS / dr.maximum(hi - lo, TINY))


def _bits(b0, b1):
    """Bits ``b0 .. b1`` (UInt32, ``0 <= b0 <= b1 <= 31``)."""
    full = T.UInt32(0xFFFFFFFF)
    return (full >> (31 - b1)) & (full << b0)


def _slice(x):
    return T.UInt32(dr.minimum(dr.maximum(dr.floor(x), 0.0), BINS - 1.0))


def wanted_bits(wa, wb, lo, hi):
    """Query side: the bits of the depth range ``[wa, wb]`` in a tile of range ``[lo, hi]``."""
    return _bits(_slice(slice_coordinate(wa, lo, hi)), _slice(slice_coordinate(wb, lo, hi)))


@dataclass
class Occupancy:
    """The tiles of every level (see module docstring)."""
    lo: object             # Float, all levels
    hi: object             # Float
    masks: object          # UInt32
    level_offset: object   # UInt32 per level
    top: int               # L
    nbytes: int


def build_occupancy(frag_pixel, wmin, wmax, n: int, top: int | None = None) -> Occupancy:
    """Tiles from pixel-indexed fragments (``frag_pixel = (f N + j) N + i``, depth
    intervals ``[wmin, wmax]``, already padded). ``top``: coarsest level kept (default
    :func:`levels`; ``0`` keeps the pixels only)."""
    L = levels(n) if top is None else int(top)
    offs, total = [], 0
    for lvl in range(L + 1):
        offs.append(total)
        total += 6 * tiles_per_side(n, lvl) ** 2
    lo = dr.full(T.Float, float("inf"), total)
    hi = dr.full(T.Float, -float("inf"), total)
    masks = dr.zeros(T.UInt32, total)
    if dr.width(frag_pixel):
        f = frag_pixel // (n * n)
        r = frag_pixel - f * (n * n)
        j = r // n
        i = r - j * n
        dr.eval(f, i, j)
        tiles = []
        for lvl in range(L + 1):
            m = tiles_per_side(n, lvl)
            tile = offs[lvl] + (f * m + (j >> lvl)) * m + (i >> lvl)
            dr.eval(tile)
            tiles.append(tile)
            dr.scatter_reduce(dr.ReduceOp.Min, lo, wmin, tile)
            dr.scatter_reduce(dr.ReduceOp.Max, hi, wmax, tile)
        dr.eval(lo, hi)
        for tile in tiles:
            tlo = dr.gather(T.Float, lo, tile)
            thi = dr.gather(T.Float, hi, tile)
            # The query's own function of the same (w, tlo, thi): exact, no margin (see the
            # invariant in the module docstring).
            b0 = _slice(slice_coordinate(wmin, tlo, thi))
            b1 = _slice(slice_coordinate(wmax, tlo, thi))
            dr.scatter_reduce(dr.ReduceOp.Or, masks, _bits(b0, b1), tile)
        dr.eval(masks)
    return Occupancy(lo, hi, masks, T.UInt32(offs), L, total * 12)
