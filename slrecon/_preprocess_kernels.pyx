# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Compiled inner loops of slrecon.preprocess (and of the spot colours in slrecon.decode).

One pass over an image for its channel sum and block means; per-segment channel sums and colour
spread; the halo model's sums: (segment, spot) hat-function pair sums, the gap blocks and their
(block, spot) pairs, the gap design tensor. Callers validate shapes and dtypes; the kernels trust
them. Floating-point operations follow the order of the numpy formulations they replaced, so
results are the same to the last bit where the tests say so (tests/slrecon/test_preprocess_kernels.py
checks each against a plain statement of what it computes). Why compiled, and why Cython: setup.py.
"""
from libc.math cimport ceil, floor, INFINITY, isfinite, NAN, sqrt
from libc.stdint cimport int32_t, int64_t
import numpy as np


def _box_rows_cols(box, Py_ssize_t H, Py_ssize_t W):
    """(row0, row1, col0, col1) of ``box`` clipped to an (H, W) image; None: the whole image."""
    if box is None:
        return 0, H, 0, W
    r0, r1, c0, c1 = box
    return max(r0, 0), min(r1, H), max(c0, 0), min(c1, W)

def intensity_and_block_means(const float[:, :, ::1] image, Py_ssize_t block, bint checkerboard, bint intensity):
    """One pass over an (H, W, C) float32 image for its intensity and its block means.

    intensity : also return the channel sum (H, W) float64 of each pixel, added in float32 in
    channel order (the precision and, for the frames here, the values of a BLAS matrix-vector
    product). block : > 0: also the block x block means (C, G) float64 (channel-major; blocks
    row-major, the last partial row/column dropped); checkerboard: only those of the blocks (row j,
    column i) with j + i even, the others 0. Returns (intensity or None, means or None)."""
    cdef Py_ssize_t H = image.shape[0], W = image.shape[1], C = image.shape[2], j, i, c, bj, bi, ii, x
    cdef Py_ssize_t nv = H // block if block > 0 else 0, nu = W // block if block > 0 else 0, first, n_cols
    cdef Py_ssize_t parity = 2 if checkerboard else 1
    cdef double inv = 1.0 / (block * block) if block > 0 else 0.0
    cdef float a
    cdef const float* row
    s_arr = np.empty((H, W)) if intensity else None
    means = np.zeros((C, nv * nu)) if block > 0 else None
    cdef double[:, ::1] S
    cdef double[:, ::1] M
    cdef double[:, ::1] acc
    if intensity:
        S = s_arr
    if block > 0:
        M = means
        acc = np.zeros((nu, C))
    for j in range(H):
        row = &image[j, 0, 0]
        if intensity:
            for i in range(W):
                a = 0.0
                for c in range(C):
                    a += row[i * C + c]
                S[j, i] = a
        bj = j // block if block > 0 else nv
        if bj >= nv:
            continue
        first = bj % parity
        n_cols = (nu - first + parity - 1) // parity  # (a counter: a variable-step range is Python's)
        for ii in range(n_cols):
            bi = first + ii * parity
            for i in range(bi * block, bi * block + block):
                x = i * C
                for c in range(C):
                    acc[bi, c] += row[x + c]
        if j % block == block - 1:  # the block row is complete
            for ii in range(n_cols):
                bi = first + ii * parity
                for c in range(C):
                    M[c, bj * nu + bi] = acc[bi, c] * inv
                    acc[bi, c] = 0.0
    return s_arr, means

def segment_channel_sums(const int32_t[:, ::1] labels, const float[:, :, ::1] image, Py_ssize_t n):
    """Each segment's summed channel values and its pixel count, one pass in raster order.

    labels : (H, W) int32, 0 background, 1..n (others ignored); image : (H, W, C) float32.
    Returns (sums (n, C) float64, area (n,) float64)."""
    cdef Py_ssize_t H = labels.shape[0], W = labels.shape[1], C = image.shape[2], i, j, c, k
    sums = np.zeros((n, C))
    area = np.zeros(n)
    cdef double[:, ::1] S = sums
    cdef double[::1] A = area
    for j in range(H):
        for i in range(W):
            k = labels[j, i] - 1
            if k < 0 or k >= n:
                continue
            A[k] += 1.0
            for c in range(C):
                S[k, c] += image[j, i, c]
    return sums, area

def segment_colour_spread(const int32_t[:, ::1] labels, const float[:, :, ::1] image, const double[::1] scale,
                          const double[:, ::1] colour, box=None):
    """Per segment, sum over its pixels x (channels multiplied by ``scale``) of |x - (x . c) c|^2,
    c the segment's unit colour (n, C): the spread of the pixels' colours about the segment's.
    box : (row0, row1, col0, col1) holding every labelled pixel (None: the whole image), the only
    part scanned. Returns (n,) float64."""
    cdef Py_ssize_t H = labels.shape[0], W = labels.shape[1], C = image.shape[2], n = colour.shape[0], i, j, c, k
    cdef Py_ssize_t r0, r1, c0, c1
    r0, r1, c0, c1 = _box_rows_cols(box, H, W)
    cdef double dot, r, acc
    spread = np.zeros(n)
    cdef double[::1] out = spread
    for j in range(r0, r1):
        for i in range(c0, c1):
            k = labels[j, i] - 1
            if k < 0 or k >= n:
                continue
            dot = 0.0
            for c in range(C):
                dot += image[j, i, c] * scale[c] * colour[k, c]
            acc = 0.0
            for c in range(C):
                r = image[j, i, c] * scale[c] - dot * colour[k, c]
                acc += r * r
            out[k] += acc
    return spread

def halo_pair_sums(const int32_t[:, ::1] labels, const double[:, ::1] uv, const double[::1] knots, box=None,
                   bint checkerboard=False):
    """For every pair (segment j, other spot k) within reach R = knots[-1]: the sums over j's pixels
    x of the hat functions of the knots at max(|x - x_k|, r0) (linear interpolation weights).

    labels : (H, W) int32, 0 background, 1..N. uv : (N, 2) spot centres (u, v) px. knots : (B + 1,)
    equally spaced radii px. box : (row0, row1, col0, col1) holding every labelled pixel (None: the
    whole image), the only part scanned. Returns (j (P,) int64, k (P,) int64, sums (P, B) float64),
    pairs sorted by k, then j. Each segment's pixels are visited in raster order against the spots
    within R of the segment's bounding box (found in a grid of R x R cells).
    """
    cdef Py_ssize_t H = labels.shape[0], W = labels.shape[1], N = uv.shape[0], B = knots.shape[0] - 1
    cdef Py_ssize_t r0, r1, c0, c1
    r0, r1, c0, c1 = _box_rows_cols(box, H, W)
    cdef double R = knots[B], k0 = knots[0], step = knots[1] - knots[0], d, x, t, dx, dy, weight
    cdef double R2 = R * R * (1.0 + 1e-9)
    cdef Py_ssize_t i, j, k, b, c, owner, q, n_px = 0, cell, gx, gy, cx, cy, e
    if N == 0 or not R > 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, B))
    # labelled pixels grouped by owner (counting sort; raster order within each owner); checkerboard:
    # only those with i + j even (all of a segment that has none), each sum scaled by the segment's
    # pixels over the ones taken
    cdef Py_ssize_t[::1] start = np.zeros(N + 1, dtype=np.intp)
    cdef Py_ssize_t[::1] n_all = np.zeros(N + 1, dtype=np.intp)
    cdef Py_ssize_t[::1] n_even = np.zeros(N + 1, dtype=np.intp)
    for j in range(r0, r1):
        for i in range(c0, c1):
            owner = labels[j, i]
            if 0 < owner <= N:
                n_all[owner] += 1
                n_even[owner] += (i + j + 1) % 2
    for k in range(1, N + 1):
        start[k] = n_even[k] if checkerboard and n_even[k] > 0 else n_all[k]
    for k in range(N):
        start[k + 1] += start[k]
    n_px = start[N]
    cdef Py_ssize_t[::1] fill = np.asarray(start[:N]).copy()
    cdef int32_t[::1] px_i = np.empty(n_px, dtype=np.int32), px_j = np.empty(n_px, dtype=np.int32)
    for j in range(r0, r1):
        for i in range(c0, c1):
            owner = labels[j, i]
            if 0 < owner <= N:
                if checkerboard and (i + j) % 2 and n_even[owner] > 0:
                    continue
                q = fill[owner - 1]
                px_i[q], px_j[q] = i, j
                fill[owner - 1] += 1
    # spot centres in a grid of R x R cells
    cdef Py_ssize_t ncx = <Py_ssize_t>(W / R) + 1, ncy = <Py_ssize_t>(H / R) + 1
    cdef Py_ssize_t[::1] spot_cell = np.empty(N, dtype=np.intp)
    cdef Py_ssize_t[::1] cell_start = np.zeros(ncx * ncy + 1, dtype=np.intp)
    for k in range(N):
        if not (isfinite(uv[k, 0]) and isfinite(uv[k, 1])):
            spot_cell[k] = -1
            continue
        cx = min(max(<Py_ssize_t>floor(uv[k, 0] / R), 0), ncx - 1)
        cy = min(max(<Py_ssize_t>floor(uv[k, 1] / R), 0), ncy - 1)
        spot_cell[k] = cy * ncx + cx
        cell_start[spot_cell[k] + 1] += 1
    for c in range(ncx * ncy):
        cell_start[c + 1] += cell_start[c]
    cdef Py_ssize_t[::1] cell_fill = np.asarray(cell_start[:ncx * ncy]).copy()
    cdef Py_ssize_t[::1] cell_spots = np.empty(N, dtype=np.intp)
    for k in range(N):
        if spot_cell[k] >= 0:
            cell_spots[cell_fill[spot_cell[k]]] = k
            cell_fill[spot_cell[k]] += 1
    cdef double[::1] acc_l = np.zeros(B + 1)  # sum of (1 - t) at knot b, for one (segment, spot) pair
    cdef double[::1] acc_r = np.zeros(B + 1)  # ... and of t at knot b + 1
    cdef Py_ssize_t[::1] cand = np.empty(N, dtype=np.intp)
    cdef Py_ssize_t q0, q1, n_cand, imin, imax, jmin, jmax, n_out = 0, capacity = 16 * N
    cdef double u, v
    cdef bint hit
    out_j_arr = np.empty(capacity, dtype=np.int64)
    out_k_arr = np.empty(capacity, dtype=np.int64)
    out_s_arr = np.empty((capacity, B))
    cdef int64_t[::1] oj = out_j_arr, ok_ = out_k_arr
    cdef double[:, ::1] os_ = out_s_arr
    for owner in range(N):
        q0, q1 = start[owner], start[owner + 1]
        if q0 == q1:
            continue
        # the segment's bounding box, and the spots within R of it (the only ones that can reach it)
        imin, imax, jmin, jmax = px_i[q0], px_i[q0], px_j[q0], px_j[q1 - 1]  # rows come in raster order
        for q in range(q0, q1):
            imin = min(imin, px_i[q])
            imax = max(imax, px_i[q])
        n_cand = 0
        for gy in range(max(<Py_ssize_t>floor((jmin - R) / R), 0), min(<Py_ssize_t>floor((jmax + R) / R) + 1, ncy)):
            for gx in range(max(<Py_ssize_t>floor((imin - R) / R), 0), min(<Py_ssize_t>floor((imax + R) / R) + 1, ncx)):
                cell = gy * ncx + gx
                for e in range(cell_start[cell], cell_start[cell + 1]):
                    k = cell_spots[e]
                    if k == owner:
                        continue
                    dx = max(max(imin - uv[k, 0], uv[k, 0] - imax), 0.0)
                    dy = max(max(jmin - uv[k, 1], uv[k, 1] - jmax), 0.0)
                    if dx * dx + dy * dy < R * R:
                        cand[n_cand] = k
                        n_cand += 1
        for e in range(n_cand):  # each candidate against the segment's pixels, in raster order
            k = cand[e]
            u, v = uv[k, 0], uv[k, 1]
            for c in range(B + 1):
                acc_l[c] = 0.0
                acc_r[c] = 0.0
            hit = 0
            for q in range(q0, q1):
                dx, dy = px_i[q] - u, px_j[q] - v
                d = dx * dx + dy * dy
                if d > R2:  # surely out of reach (R2 a little above R^2): no square root
                    continue
                d = sqrt(d)
                if not d < R:
                    continue
                x = (d - k0) / step
                if x < 0.0:
                    x = 0.0
                elif x > B:
                    x = B
                b = min(<Py_ssize_t>x, B - 1)
                t = x - b
                acc_l[b] += 1.0 - t
                acc_r[b + 1] += t
                hit = 1
            if not hit:
                continue
            if n_out == capacity:
                capacity *= 2
                out_j_arr = np.resize(out_j_arr, capacity)
                out_k_arr = np.resize(out_k_arr, capacity)
                out_s_arr = np.resize(out_s_arr, (capacity, B))
                oj, ok_, os_ = out_j_arr, out_k_arr, out_s_arr
            oj[n_out], ok_[n_out] = owner, k
            weight = <double>n_all[owner + 1] / (q1 - q0)
            for c in range(B):
                os_[n_out, c] = (acc_l[c] + acc_r[c]) * weight
            n_out += 1
    pj, pk, ps = out_j_arr[:n_out], out_k_arr[:n_out], out_s_arr[:n_out]
    order = np.lexsort((pj, pk))
    return pj[order], pk[order], ps[order]

def gap_pairs(const double[:, ::1] uv, const double[::1] knots, Py_ssize_t block, Py_ssize_t nv, Py_ssize_t nu,
              bint checkerboard=False):
    """The halo model's gap blocks and their (gap block, spot) pairs with hat-function weights.

    Blocks: an nv x nu grid of block x block pixel blocks (row-major, a block's centre at
    ((i + 0.5) block - 0.5, (j + 0.5) block - 0.5)); checkerboard: only those (row j, column i) with
    j + i even. A gap block's nearest spot centre (uv (N, 2) px) is at r0 <= d < R, knots (B + 1,)
    equally spaced from r0 to R. Returns (nearest (G,) distance px of each block centre to its
    nearest spot centre (inf outside every spot's window of ceil(R / block) + 1 blocks, NaN for a
    block the checkerboard leaves out), gaps (n_gap,) the gap blocks in raster order, and every
    pair of a gap block and a spot closer than R, spot by spot, each spot's blocks in raster order,
    as (gap number (E,) into ``gaps``, spot (E,), left knot b (E,) in 0..B-1, weight t (E,) of knot
    b + 1): linear interpolation at clip((d - r0) / (knot spacing), 0, B))."""
    cdef Py_ssize_t N = uv.shape[0], B = knots.shape[0] - 1, bi, bj, k, n_reach, e = 0, g, j0, i0, i_lo, i_hi, ii
    cdef Py_ssize_t step = 2 if checkerboard else 1, pass_, n_gap = 0, b
    cdef double centre = (block - 1) / 2.0, d, u, v, du, dv, x
    cdef double r0 = knots[0], R = knots[B], spacing = knots[1] - knots[0]
    nearest = np.empty(nv * nu)
    cdef double[::1] near = nearest
    for bj in range(nv):
        for bi in range(nu):
            near[bj * nu + bi] = NAN if checkerboard and (bi + bj) % 2 else INFINITY
    gap_number = np.full(nv * nu, -1, dtype=np.int64)
    cdef int64_t[::1] number = gap_number
    n_reach = <Py_ssize_t>ceil(R / block) + 1
    cdef Py_ssize_t cap = max(N * (2 * n_reach + 1) * (2 * n_reach + 1), 1)
    pair_gap = np.empty(cap, dtype=np.int64)
    pair_spot = np.empty(cap, dtype=np.int64)
    knot = np.empty(cap, dtype=np.int64)
    weight = np.empty(cap)
    cdef int64_t[::1] PG = pair_gap, PS = pair_spot, PK = knot
    cdef double[::1] PT = weight
    for pass_ in range(2):  # the nearest distances first, then the pairs of the gap blocks they make
        if pass_ == 1:
            for g in range(nv * nu):
                if near[g] >= r0 and near[g] < R:
                    number[g] = n_gap
                    n_gap += 1
        for k in range(N):
            u, v = uv[k, 0], uv[k, 1]
            if not (isfinite(u) and isfinite(v)):
                continue
            j0 = <Py_ssize_t>floor(v / block)
            i0 = <Py_ssize_t>floor(u / block)
            for bj in range(max(j0 - n_reach, 0), min(j0 + n_reach + 1, nv)):
                i_lo, i_hi = max(i0 - n_reach, 0), min(i0 + n_reach + 1, nu)
                if checkerboard and (i_lo + bj) % 2:
                    i_lo += 1  # the first block of the row's colour
                for ii in range((i_hi - i_lo + step - 1) // step):  # (a counter: a variable-step range is Python's)
                    bi = i_lo + ii * step
                    g = bj * nu + bi
                    if pass_ == 1 and number[g] < 0:
                        continue
                    du, dv = bi * block + centre - u, bj * block + centre - v
                    d = sqrt(du * du + dv * dv)
                    if pass_ == 0:
                        if d < near[g]:
                            near[g] = d
                    elif d < R:
                        x = (d - r0) / spacing
                        x = 0.0 if x < 0.0 else (<double>B if x > B else x)
                        b = min(<Py_ssize_t>x, B - 1)
                        PG[e], PS[e], PK[e], PT[e] = number[g], k, b, x - b
                        e += 1
    gaps = np.flatnonzero(gap_number >= 0)
    return nearest, gaps, pair_gap[:e].copy(), pair_spot[:e].copy(), knot[:e].copy(), weight[:e].copy()

def gap_design(const int64_t[::1] gap, const int64_t[::1] spot, const int64_t[::1] knot, const double[::1] t,
               const double[:, ::1] P, Py_ssize_t n_gap, Py_ssize_t B):
    """The halo model's design tensor D[c, g, b] = sum over pairs (g, k) of P[k, c] phi_b(d_gk), phi_b
    the hat function of knot b (weights 1 - t at ``knot``, t at knot + 1; the last knot, where the
    kernel is 0, has no column). Pairs: gap block g (E,), spot k (E,), knot (E,), t (E,).
    P : (N, C). Returns (C, n_gap, B) float64."""
    cdef Py_ssize_t E = gap.shape[0], C = P.shape[1], e, c, g, b
    cdef double w0, w1, p
    out = np.zeros((C, n_gap, B))
    cdef double[:, :, ::1] D = out
    for c in range(C):
        for e in range(E):
            g, b = gap[e], knot[e]
            p = P[spot[e], c]
            D[c, g, b] += p * (1.0 - t[e])
            if b + 1 < B:
                D[c, g, b + 1] += p * t[e]
    return out
