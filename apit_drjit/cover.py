"""Coverage masks of the ``fast`` method's direct path (``FastOptions.cover``): which of the
4 x 8 sub-cells of a direct-grid pixel a fragment's clipped polygon, or a ray's stretch, may
touch, as one 32-bit word. Build (:func:`.fragments.build_candidates`) and query
(:func:`.walk_fast.stretch_cover`) both place boxes on the sub-grid with
:func:`cover_mask`, so a coordinate falls in the same sub-cell either way; the sub-cell
lists of crowded pixels (:func:`.node_lists.build_sub_lists`) are built from the masks.
"""
from __future__ import annotations

import drjit as dr

from .variant import types

T = types()

#: A coverage mask's sub-grid: ``COVER_U`` columns by ``COVER_V`` rows of each fine pixel,
#: bit ``COVER_U * row + column`` (a 32-bit word: Carpenter's A-buffer masks, 1984, were
#: 4 x 8 too).
COVER_U, COVER_V = 8, 4
ALL_COVER = 0xFFFFFFFF
#: The masks' widening (face coordinates) on both sides, the fragment's box at the build
#: and the ray's stretch at the query (which adds its own rounding allowance,
#: :data:`.walk_fast.COVER_ROUNDING`): 5e-6 of a face, about 40 float32 spacings at
#: ``|u| = 1``, over the rounding of a clipped polygon's projected corners and of the
#: vertices relative to the centre (a few spacings each). It was the fragments' ``pad_uv``
#: (2e-5) until 2026-12-22: so wide that 53 % of the Armadillo's slow camera-ray misses (10
#: or more loop iterations, no hit) had a mask of two bits or more and scanned their whole
#: pixel instead of a sub-list.
COVER_PAD = 5e-6


def cover_mask(ulo, uhi, vlo, vhi, u0, u1, v0, v1, pad):
    """The bits of the sub-cells of pixel ``[u0, u1] x [v0, v1]`` (face coordinates) that the
    box ``[ulo, uhi] x [vlo, vhi]``, widened by ``pad`` on each side, touches (clamped to the
    pixel's sub-grid). Build (a fragment's clipped polygon) and query (a ray's projected
    stretch) use this one function, so both place a coordinate alike; the widening covers
    the float32 rounding of either projection (``pad``: :data:`COVER_PAD`, the query adding
    its own rounding allowance).

    Exactness: a triangle the ray's stretch hits, at a point inside the pixel, has that
    point in its clipped polygon and on the stretch, so the two boxes share its sub-cell,
    and the masks share its bit: a fragment whose mask shares no bit with the ray's cannot
    be hit by the ray and need not be tested."""
    su = COVER_U / (u1 - u0)
    sv = COVER_V / (v1 - v0)

    def cell(x, lo, s, n):
        return T.UInt32(dr.clip(dr.floor((x - lo) * s), 0.0, n - 1.0))

    a0, a1 = cell(ulo - pad, u0, su, COVER_U), cell(uhi + pad, u0, su, COVER_U)
    b0, b1 = cell(vlo - pad, v0, sv, COVER_V), cell(vhi + pad, v0, sv, COVER_V)
    cols = (T.UInt32(2) << a1) - (T.UInt32(1) << a0)
    mask = T.UInt32(0)
    for row in range(COVER_V):
        mask = mask | dr.select((b0 <= row) & (row <= b1), cols << (COVER_U * row), 0)
    return mask
