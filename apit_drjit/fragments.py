"""Triangles -> fragments: the cube-map A-Buffer, built as count, scan, fill.

Stages (all data-parallel Dr.Jit kernels; no Python loop over triangles, pixels or
fragments):

1. **pairs**: one lane per (triangle, face). The triangle is clipped to the face's
   frustum (padded), giving the face-coordinate box of its projection, hence a
   rectangle of candidate pixels, and its nearest depth there. A triangle whose clipped
   depth comes within ``near_radius`` of the centre has no usable projection: it goes to
   the *near list* (tested by every ray) instead of producing fragments.
2. **candidates**: one lane per (pair, pixel of its rectangle), numbered from the prefix
   sum of the rectangle sizes (:func:`lanes_of`). Each lane clips the triangle exactly to the
   padded pixel frustum (:func:`.clip.clip_triangle`); a non-empty result is a fragment
   ``(tri, wmin, wmax)``, its depth interval padded.
3. **fill**: valid candidates are compacted (triangle-major order) and stably sorted by
   pixel, so each pixel's fragments are contiguous and in increasing triangle index
   (the insertion order of the trees). Per-pixel counts and offsets follow.

Padding (why no fragment can be lost to rounding): pixel bounds grow by ``pad_uv`` in
face coordinates (face coordinates computed in float32 err by ~1e-7 relative), depth
intervals by ``pad_w_rel`` relative plus ``pad_w_abs`` absolute.
"""
from __future__ import annotations

import drjit as dr

from .clip import clip_triangle
from .cover import COVER_PAD, cover_mask
from .cube import face_axes, comp, pixel_bounds
from .variant import types

T = types()

#: Bytes per candidate lane at the peak of stages 2-3 (outputs, compaction, sort copies,
#: and the tree build's per-fragment state), used for the estimate before allocating.
BYTES_PER_CANDIDATE = 96


def lanes_of(count, total: int):
    """``(owner, local)`` of each of the ``total`` (= the sum of ``count``) lanes that a
    per-owner ``count`` (UInt32, zeros allowed) asks for: owner-major, owners in order,
    ``local`` in ``[0, count[owner])``; evaluated. Used wherever one lane per item of a
    variable-length range is made (candidate pixels, sub-cell list copies, light-buffer
    cells).

    The owners with a count are compacted, so their exclusive offsets are distinct; a 1 at
    each one's offset, summed inclusively, numbers the lanes by owner. (A binary search
    would bake the owner count into the kernel and compile a new one for every scene.)"""
    if total == 0:
        z = dr.zeros(T.UInt32, 0)
        return z, z
    nz = dr.compress(count > 0)
    offs = dr.prefix_sum(dr.gather(T.UInt32, count, nz))
    starts = dr.zeros(T.UInt32, total)
    dr.scatter(starts, T.UInt32(1), offs)
    k = dr.cumsum(starts) - 1
    dr.eval(k)
    local = dr.arange(T.UInt32, total) - dr.gather(T.UInt32, offs, k)
    owner = dr.gather(T.UInt32, nz, k)
    dr.eval(owner, local)
    return owner, local
BYTES_PER_PAIR = 48


def _face_local(qv, f):
    """Triangle vertices ``qv`` (3 Array3f, relative to c) in face ``f``'s local coords."""
    k, s, t, sigma = face_axes(f)
    return [(comp(q, s), comp(q, t), sigma * comp(q, k)) for q in qv]


def gather_tri(qx, qy, qz, tri):
    """The 3 vertices (relative to the centre) of triangles ``tri`` from flat arrays."""
    out = []
    for c in range(3):
        idx = tri * 3 + c
        out.append(T.Array3f(dr.gather(T.Float, qx, idx), dr.gather(T.Float, qy, idx),
                             dr.gather(T.Float, qz, idx)))
    return out


def build_pairs(qx, qy, qz, tri_ids, n: int, pad_uv: float, near_radius: float):
    """Stage 1. ``tri_ids``: the triangles to place (UInt32). Returns evaluated arrays
    ``(pair_tri, pair_face, i0, j0, width, count)`` for pairs with count > 0, and the
    mask of near triangles per entry of ``tri_ids``."""
    nt = dr.width(tri_ids)
    if nt == 0:  # empty scene (or every triangle left out): no pairs, no near list
        z = dr.zeros(T.UInt32, 0)
        return (z, z, z, z, z, z, dr.zeros(T.Bool, 0))
    lane = dr.arange(T.UInt32, nt * 6)
    slot = lane // 6
    f = lane - slot * 6
    tri = dr.gather(T.UInt32, tri_ids, slot)
    V = _face_local(gather_tri(qx, qy, qz, tri), f)
    lo, hi = -1.0 - pad_uv, 1.0 + pad_uv
    r = clip_triangle(V, lo, hi, lo, hi, want_uv=True)
    near_pair = r["valid"] & (r["zmin"] < near_radius)
    near_tri = dr.zeros(T.UInt32, nt)
    dr.scatter_reduce(dr.ReduceOp.Max, near_tri, T.UInt32(1), slot, near_pair)
    half_n = 0.5 * n

    def rng(a, b):
        lo_i = dr.clip(dr.floor((a + 1.0) * half_n - pad_uv * half_n), 0.0, n - 1.0)
        hi_i = dr.clip(dr.floor((b + 1.0) * half_n + pad_uv * half_n), 0.0, n - 1.0)
        return T.UInt32(lo_i), T.UInt32(hi_i)

    i0, i1 = rng(r["umin"], r["umax"])
    j0, j1 = rng(r["vmin"], r["vmax"])
    near = dr.gather(T.UInt32, near_tri, slot) != 0
    ok = r["valid"] & ~near
    width = i1 - i0 + 1
    count = dr.select(ok, width * (j1 - j0 + 1), 0)
    dr.eval(count, near_tri)
    keep = dr.compress(count > 0)
    out = [dr.gather(type(a), a, keep) for a in (tri, f, i0, j0, width, count)]
    dr.eval(*out)
    return (*out, near_tri != 0)


def build_candidates(qx, qy, qz, pairs, n: int, pad_uv: float, pad_w_rel: float, pad_w_abs: float,
                      want_cover: bool = False):
    """Stages 2 and 3. Returns evaluated ``(frag_tri, frag_pixel, wmin, wmax)`` sorted by
    pixel (stable: triangle index order inside each pixel); with ``want_cover`` a fifth
    array, each fragment's coverage mask in its pixel (:func:`.cover.cover_mask` of
    its clipped polygon's face-coordinate box)."""
    pair_tri, pair_face, i0, j0, width, count = pairs
    npairs = dr.width(count)
    total = int(dr.sum(count)[0]) if npairs else 0
    if total == 0:
        z = dr.zeros(T.UInt32, 0)
        empty = (z, z, dr.zeros(T.Float, 0), dr.zeros(T.Float, 0))
        return (empty + (z,) if want_cover else empty), 0
    p, local = lanes_of(count, total)  # the pair of each lane, and its pixel's rank in it
    # max(., 1): masked tail lanes of a SIMD packet gather 0, and integer division by
    # zero traps (SIGFPE) even in lanes whose result is discarded.
    wdt = dr.maximum(dr.gather(T.UInt32, width, p), 1)
    jj = local // wdt
    ii = local - jj * wdt
    i = dr.gather(T.UInt32, i0, p) + ii
    j = dr.gather(T.UInt32, j0, p) + jj
    f = dr.gather(T.UInt32, pair_face, p)
    tri = dr.gather(T.UInt32, pair_tri, p)
    V = _face_local(gather_tri(qx, qy, qz, tri), f)
    u0, u1 = pixel_bounds(i, n)
    v0, v1 = pixel_bounds(j, n)
    r = clip_triangle(V, u0 - pad_uv, u1 + pad_uv, v0 - pad_uv, v1 + pad_uv,
                      want_uv=want_cover)
    pad = pad_w_rel * dr.maximum(dr.abs(r["zmin"]), dr.abs(r["zmax"])) + pad_w_abs
    wmin = r["zmin"] - pad
    wmax = r["zmax"] + pad
    pixel = (f * n + j) * n + i
    valid = r["valid"]
    extra = ()
    if want_cover:
        extra = (cover_mask(r["umin"], r["umax"], r["vmin"], r["vmax"], u0, u1, v0, v1,
                            COVER_PAD),)
    dr.eval(valid, wmin, wmax, pixel, tri, *extra)
    keep = dr.compress(valid)
    frag_pixel = dr.gather(T.UInt32, pixel, keep)
    order = dr.argsort(frag_pixel)  # stable (checked in tests): keeps triangle order
    keep = dr.gather(T.UInt32, keep, order)
    out = (dr.gather(T.UInt32, tri, keep), dr.gather(T.UInt32, pixel, keep),
           dr.gather(T.Float, wmin, keep), dr.gather(T.Float, wmax, keep))
    out += tuple(dr.gather(T.UInt32, e, keep) for e in extra)
    dr.eval(*out)
    return out, total


def pixel_offsets(frag_pixel, npix: int):
    """Per-pixel ``(count, offset)`` of pixel-sorted fragments (offset: exclusive prefix sum)."""
    count = dr.zeros(T.UInt32, npix)
    if dr.width(frag_pixel):
        dr.scatter_reduce(dr.ReduceOp.Add, count, T.UInt32(1), frag_pixel)
    offset = dr.prefix_sum(count)
    dr.eval(count, offset)
    return count, offset
