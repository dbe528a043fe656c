# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Compiled inner loops of the decoder (built when the package is installed: setup.py).

Each kernel is a loop nest that numpy could only express with large temporary arrays or a Python
loop per spot. Callers (slrecon.preprocess, slrecon.segment, slrecon.identify, slrecon.geometry)
validate shapes and dtypes; the kernels trust them. Floating-point operations follow the order of
the numpy formulations they replaced, so results are the same to the last bit where the tests
say so (tests/test_slrecon_kernels.py checks each against a plain-Python reference).

Not numba: loading llvmlite's LLVM into a process that runs Mitsuba's LLVM backend (drjit) breaks
drjit's code generation ("LLVM ERROR: Cannot select"), and slbench renders and decodes in one process.
"""
from libc.math cimport ceil, fabs, floor, INFINITY, isfinite, NAN, sqrt
from libc.stdint cimport int32_t, int64_t
from libc.string cimport memchr
import numpy as np


def _box_rows_cols(box, Py_ssize_t H, Py_ssize_t W):
    """(row0, row1, col0, col1) of ``box`` clipped to an (H, W) image; None: the whole image."""
    if box is None:
        return 0, H, 0, W
    r0, r1, c0, c1 = box
    return max(r0, 0), min(r1, H), max(c0, 0), min(c1, W)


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


def stack_alignment(const int64_t[:, ::1] a, const int64_t[:, ::1] b, const double[:, ::1] cost, double cap):
    """Best cyclic alignment of P pairs of neighbour stacks (slrecon.identify.stack_costs).

    a : (P, M) spot-neighbour indices (rows of ``cost``), clockwise, real entries first, -1 padded.
    b : (P, M) fibre-neighbour indices (columns of ``cost``), likewise. cost : (N, F) pair costs
    (capped at ``cap`` here). For every cyclic shift of the fibre stack, dynamic programming over
    (i, j) in (M + 1)^2 (match: the pair cost; gap on a real entry: cap / 2; padding: free); ties
    keep the first of (gap in the fibre stack, gap in the spot stack, match). Returns ((P,) the
    lowest total over shifts (the first shift on ties), (P,) matches below the cap on that path).
    Pairs with an empty stack: cost cap / 2 x the longer stack, support 0.
    """
    cdef Py_ssize_t P = a.shape[0], M = a.shape[1], p, s, i, j, k, plen, qlen
    cdef int64_t good, g_best
    cdef double gap = cap / 2.0, best, cand, c, total_best
    cdef double[:, ::1] D = np.empty((M + 1, M + 1))
    cdef int64_t[:, ::1] G = np.empty((M + 1, M + 1), dtype=np.int64)
    cdef int64_t[::1] bs = np.empty(M, dtype=np.int64)
    out_cost = np.empty(P)
    out_support = np.zeros(P, dtype=np.int64)
    cdef double[::1] oc = out_cost
    cdef int64_t[::1] osup = out_support
    for p in range(P):
        plen = 0
        qlen = 0
        for i in range(M):
            if a[p, i] >= 0:
                plen += 1
            if b[p, i] >= 0:
                qlen += 1
        if plen == 0 or qlen == 0:
            oc[p] = gap * max(plen, qlen)
            osup[p] = 0
            continue
        total_best = INFINITY
        g_best = 0
        for s in range(qlen):
            k = s  # (j + s) mod qlen, counted: no division
            for j in range(M):
                if j < qlen:
                    bs[j] = b[p, k]
                    k = k + 1 if k + 1 < qlen else 0
                else:
                    bs[j] = -1
            D[0, 0] = 0.0
            G[0, 0] = 0
            for i in range(M + 1):
                for j in range(M + 1):
                    if i == 0 and j == 0:
                        continue
                    best = INFINITY
                    good = 0
                    if i > 0:
                        cand = D[i - 1, j] + (gap if a[p, i - 1] >= 0 else 0.0)
                        if cand < best:
                            best, good = cand, G[i - 1, j]
                    if j > 0:
                        cand = D[i, j - 1] + (gap if bs[j - 1] >= 0 else 0.0)
                        if cand < best:
                            best, good = cand, G[i, j - 1]
                    if i > 0 and j > 0:
                        if a[p, i - 1] >= 0 and bs[j - 1] >= 0:
                            c = cost[a[p, i - 1], bs[j - 1]]
                            if c > cap:
                                c = cap
                        else:
                            c = INFINITY
                        cand = D[i - 1, j - 1] + c
                        if cand < best:
                            best, good = cand, G[i - 1, j - 1] + (1 if c < cap else 0)
                    D[i, j] = best
                    G[i, j] = good
            if D[M, M] < total_best:
                total_best, g_best = D[M, M], G[M, M]
        oc[p] = total_best
        osup[p] = g_best
    return out_cost, out_support


def polyline_distance(const double[:, ::1] uv, const double[:, :, ::1] lines, const double[:, ::1] along,
                      const double[:, ::1] direction, Py_ssize_t window):
    """Distance of N points to F polylines, searching a window of segments around each point's
    projection onto the polyline's chord (slrecon.geometry.Calibration.epipolar_distance).

    uv : (N, 2). lines : (F, S, 2) vertices (NaN allowed: such segments are skipped). along : (F, S)
    vertex positions along the chord. direction : (F, 2) unit chord direction (0: search the whole
    polyline). window : segments searched on each side (< 0: every segment).
    Returns (distance (N, F), segment index (N, F) int64 of the closest point, its parameter t (N, F)
    in [0, 1] along that segment). Ties keep the lower segment.
    """
    cdef Py_ssize_t N = uv.shape[0], F = lines.shape[0], S = lines.shape[1], n, f, w, first, width, lo, hi, mid
    cdef Py_ssize_t s_best, count
    cdef double pu, pv, proj, ax, ay, bx, by, abx, aby, len2, t, dx, dy, d2, best, t_best, e0, e1
    dist = np.empty((N, F))
    seg = np.zeros((N, F), dtype=np.int64)
    param = np.zeros((N, F))
    cdef double[:, ::1] od = dist, ot = param
    cdef int64_t[:, ::1] os = seg
    width = min(2 * window + 1, S - 1) if window >= 0 else S - 1
    for n in range(N):
        pu, pv = uv[n, 0], uv[n, 1]
        for f in range(F):
            e0, e1 = direction[f, 0], direction[f, 1]
            if window >= 0:
                proj = (pu - lines[f, 0, 0]) * e0 + (pv - lines[f, 0, 1]) * e1
                # count of vertices with along <= proj (along increases): binary search
                lo, hi = 0, S
                while lo < hi:
                    mid = (lo + hi) // 2
                    if along[f, mid] <= proj:
                        lo = mid + 1
                    else:
                        hi = mid
                count = lo
                first = count - 1 - window
                if first > S - 2 - 2 * window:
                    first = S - 2 - 2 * window
                if first < 0:
                    first = 0
            else:
                first = 0
            best = INFINITY
            s_best = first
            t_best = 0.0
            for w in range(first, first + width):
                ax, ay = lines[f, w, 0], lines[f, w, 1]
                bx, by = lines[f, w + 1, 0], lines[f, w + 1, 1]
                abx, aby = bx - ax, by - ay
                len2 = abx * abx + aby * aby
                if not isfinite(len2):
                    continue
                if not len2 > 0:
                    len2 = 1.0
                dx, dy = pu - ax, pv - ay
                t = (dx * abx + dy * aby) / len2
                if t < 0.0:
                    t = 0.0
                elif t > 1.0:
                    t = 1.0
                dx, dy = dx - t * abx, dy - t * aby
                d2 = dx * dx + dy * dy
                if d2 < best:
                    best, s_best, t_best = d2, w, t
            od[n, f] = sqrt(best)
            os[n, f] = s_best
            ot[n, f] = t_best
    return dist, seg, param


def h_maxima_mask(const double[:, ::1] s, double h, double floor):
    """skimage.morphology.h_maxima(max(s, floor), h), 8-connected, as a bool (H, W) array: the
    reconstruction by dilation of max(s' - h - r, floor) under s' = max(s, floor), r = 2 eps |s'|
    (skimage's rounding margin), and the pixels where s' - reconstruction >= h. (s' is s itself,
    not a copy, when s >= floor everywhere, as the decoder's clamped crop is.)"""
    cdef Py_ssize_t H = s.shape[0], W = s.shape[1], i, j
    cdef double v, eps = 2 * np.finfo(np.float64).resolution
    cdef bint clamped = True
    for j in range(H):
        for i in range(W):
            if not s[j, i] >= floor:
                clamped = False
    top = np.asarray(s) if clamped else np.maximum(np.asarray(s), floor)
    rec = np.empty((H, W))
    cdef const double[:, ::1] t = top
    cdef double[:, ::1] m = rec
    for j in range(H):
        for i in range(W):
            v = t[j, i]
            v = v - h - eps * (v if v >= 0 else -v)
            m[j, i] = v if v > floor else floor
    _reconstruct_in_place(m, t)
    out = np.empty((H, W), dtype=np.bool_)
    cdef char[:, ::1] o = out.view(np.int8)
    for j in range(H):
        for i in range(W):
            o[j, i] = t[j, i] - m[j, i] >= h
    return out


def reconstruct_dilation(const double[:, ::1] marker, const double[:, ::1] mask):
    """Morphological reconstruction by dilation of ``marker`` under ``mask`` (marker <= mask),
    8-connected: the limit of J <- min(dilate_3x3(J), mask). Vincent's hybrid algorithm (a raster
    and an anti-raster scan, then a FIFO queue); values are copied, never computed, so the result
    equals the iterated dilation exactly. Returns (H, W) float64."""
    out = np.array(marker, dtype=np.float64, copy=True)
    _reconstruct_in_place(out, mask)
    return out


cdef void _reconstruct_in_place(double[:, ::1] J, const double[:, ::1] mask):
    """``reconstruct_dilation`` with the marker in J, which becomes the reconstruction."""
    cdef Py_ssize_t H = J.shape[0], W = J.shape[1], i, j, di, dj, ni, nj, head = 0, tail = 0
    cdef double v
    if H == 0 or W == 0:
        return
    cdef Py_ssize_t cap = H * W + 1
    cdef Py_ssize_t[::1] qrow = np.empty(cap, dtype=np.intp), qcol = np.empty(cap, dtype=np.intp)
    cdef char[:, ::1] queued = np.zeros((H, W), dtype=np.int8)
    # a pixel whose mask is at the marker's minimum can neither rise nor raise a neighbour: skipped
    # (the floor-clamped background of an SL image, most of its pixels)
    cdef double lowest = INFINITY
    for j in range(H):
        for i in range(W):
            if J[j, i] < lowest:
                lowest = J[j, i]
    # the neighbours already visited by a raster scan (row above, pixel to the left), and their mirror
    cdef Py_ssize_t fdj[4]
    cdef Py_ssize_t fdi[4]
    fdj[:] = [-1, -1, -1, 0]
    fdi[:] = [-1, 0, 1, -1]
    cdef Py_ssize_t t
    for j in range(H):  # forward scan
        for i in range(W):
            if mask[j, i] <= lowest:
                continue
            v = J[j, i]
            for t in range(4):
                nj, ni = j + fdj[t], i + fdi[t]
                if 0 <= nj and 0 <= ni < W and J[nj, ni] > v:
                    v = J[nj, ni]
            J[j, i] = v if v < mask[j, i] else mask[j, i]
    for j in range(H - 1, -1, -1):  # backward scan, queueing the pixels that can still raise a neighbour
        for i in range(W - 1, -1, -1):
            if mask[j, i] <= lowest:
                continue
            v = J[j, i]
            for t in range(4):
                nj, ni = j - fdj[t], i - fdi[t]
                if nj < H and 0 <= ni < W and J[nj, ni] > v:
                    v = J[nj, ni]
            v = v if v < mask[j, i] else mask[j, i]
            J[j, i] = v
            for t in range(4):
                nj, ni = j - fdj[t], i - fdi[t]
                if nj < H and 0 <= ni < W and J[nj, ni] < v and J[nj, ni] < mask[nj, ni] and not queued[j, i]:
                    queued[j, i] = 1
                    qrow[tail], qcol[tail] = j, i
                    tail += 1
    # propagation (the queue is circular: a pixel is in it at most once at a time; rows and
    # columns are queued, so that the loop needs no division)
    while head != tail:
        j, i = qrow[head], qcol[head]
        head = head + 1 if head + 1 < cap else 0
        queued[j, i] = 0
        v = J[j, i]
        for dj in range(-1, 2):
            nj = j + dj
            if nj < 0 or nj >= H:
                continue
            for di in range(-1, 2):
                ni = i + di
                if (di == 0 and dj == 0) or ni < 0 or ni >= W:
                    continue
                if J[nj, ni] < v and J[nj, ni] != mask[nj, ni]:
                    J[nj, ni] = v if v < mask[nj, ni] else mask[nj, ni]
                    if not queued[nj, ni]:
                        queued[nj, ni] = 1
                        qrow[tail], qcol[tail] = nj, ni
                        tail = tail + 1 if tail + 1 < cap else 0


cdef inline bint _before(const double* val, const int32_t* age, int32_t a, int32_t b) noexcept nogil:
    return val[a] < val[b] or (val[a] == val[b] and age[a] < age[b])


cdef void _sift_down(int32_t* heap, Py_ssize_t n, Py_ssize_t k, const double* val, const int32_t* age) noexcept nogil:
    cdef int32_t item = heap[k]
    cdef Py_ssize_t child
    while True:
        child = 2 * k + 1
        if child >= n:
            break
        if child + 1 < n and _before(val, age, heap[child + 1], heap[child]):
            child += 1
        if not _before(val, age, heap[child], item):
            break
        heap[k] = heap[child]
        k = child
    heap[k] = item


cdef void _sift_up(int32_t* heap, Py_ssize_t k, const double* val, const int32_t* age) noexcept nogil:
    cdef int32_t item = heap[k]
    cdef Py_ssize_t parent
    while k > 0:
        parent = (k - 1) // 2
        if not _before(val, age, item, heap[parent]):
            break
        heap[k] = heap[parent]
        k = parent
    heap[k] = item


def watershed_4(const double[:, ::1] s, const int32_t[:, ::1] markers, double floor):
    """Marker-controlled watershed of -s (flooding from the markers in order of decreasing ``s``),
    4-connected, limited to the mask s > ``floor``: the algorithm of
    skimage.segmentation.watershed(-s, markers, mask=s > floor) (a priority queue ordered by
    (height -s, age of insertion); a pixel takes the label of the neighbour it is first reached
    from), which gives the same labels wherever heights do not tie. s : (H, W) float64; markers :
    (H, W) int32, 0 unlabelled (labelled pixels in the mask are the seeds, pushed in raster order;
    those outside it are dropped, as skimage does). Returns (H, W) int32.

    The queue is exact but bucketed: entries wait unsorted in buckets of equal height ranges and
    enter a binary heap when the flood reaches their bucket (an entry at or below the current
    bucket enters the heap at once), so the heap stays small; pops come in (height, age) order.
    """
    cdef Py_ssize_t H = s.shape[0], W = s.shape[1], i, j, d, p, q, e, n_entries = 0, hn = 0, top, b
    out = np.array(markers, dtype=np.int32, copy=True)
    cdef int32_t[:, ::1] lab = out
    cdef double vmin = INFINITY, vmax = -INFINITY, scale, v
    for j in range(H):
        for i in range(W):
            if lab[j, i] != 0 and not s[j, i] > floor:
                lab[j, i] = 0
            if s[j, i] > floor:
                n_entries += 1
                v = -s[j, i]
                if v < vmin:
                    vmin = v
                if v > vmax:
                    vmax = v
    if n_entries == 0:
        return out
    if H * W >= 2**30:  # the queue's int32 indices (7 % faster than 64-bit ones on a bowel frame)
        raise ValueError(f"watershed_4: at most 2^30 pixels, got {H} x {W}")
    cdef Py_ssize_t nb = max(2 * n_entries, 1)  # ~0.5 entries a bucket: 4-10 % faster than 2 (bowel frames)
    scale = nb / (vmax - vmin) if vmax > vmin else 0.0
    val_arr = np.empty(n_entries)
    age_arr = np.empty(n_entries, dtype=np.int32)
    idx_arr = np.empty(n_entries, dtype=np.int32)
    col_arr = np.empty(n_entries, dtype=np.int32)
    nxt_arr = np.empty(n_entries, dtype=np.int32)
    heap_arr = np.empty(n_entries, dtype=np.int32)
    head_arr = np.full(nb, -1, dtype=np.int32)
    cdef double[::1] val = val_arr
    cdef int32_t[::1] age = age_arr
    cdef int32_t[::1] idx = idx_arr, col = col_arr, nxt = nxt_arr, heap = heap_arr, head = head_arr
    cdef const double* sp = &s[0, 0]
    cdef int32_t* lb = &lab[0, 0]
    cdef Py_ssize_t nbr[4]
    cdef Py_ssize_t dcol[4]
    dcol[:] = [0, -1, 1, 0]
    cdef int32_t clock = 0
    cdef Py_ssize_t cur = -1
    e = 0  # the pool: every mask pixel enters at most once (the seeds first, age 0, raster order)
    for j in range(H):
        for i in range(W):
            if lab[j, i] != 0:
                val[e], age[e], idx[e], col[e] = -s[j, i], 0, j * W + i, i
                b = min(max(<Py_ssize_t>((val[e] - vmin) * scale), 0), nb - 1)
                nxt[e] = head[b]
                head[b] = e
                e += 1
    while True:
        if hn == 0:  # the next non-empty bucket becomes the heap
            cur += 1
            while cur < nb and head[cur] < 0:
                cur += 1
            if cur >= nb:
                break
            p = head[cur]
            head[cur] = -1
            while p >= 0:
                heap[hn] = p
                hn += 1
                p = nxt[p]
            for q in range(hn // 2 - 1, -1, -1):
                _sift_down(&heap[0], hn, q, &val[0], &age[0])
        top = heap[0]
        hn -= 1
        if hn > 0:
            heap[0] = heap[hn]
            _sift_down(&heap[0], hn, 0, &val[0], &age[0])
        p, i = idx[top], col[top]
        # the 4 neighbours in skimage's order (up, left, right, down), -1 off the image: flat
        # indices and the stored column, no division in the loop
        nbr[0] = p - W if p >= W else -1
        nbr[1] = p - 1 if i > 0 else -1
        nbr[2] = p + 1 if i < W - 1 else -1
        nbr[3] = p + W if p + W < H * W else -1
        for d in range(4):
            q = nbr[d]
            if q < 0 or lb[q] != 0 or not sp[q] > floor:
                continue
            clock += 1
            lb[q] = lb[p]
            val[e], age[e], idx[e], col[e] = -sp[q], clock, q, i + dcol[d]
            b = min(max(<Py_ssize_t>((val[e] - vmin) * scale), 0), nb - 1)
            if b <= cur:
                heap[hn] = e
                hn += 1
                _sift_up(&heap[0], hn - 1, &val[0], &age[0])
            else:
                nxt[e] = head[b]
                head[b] = e
            e += 1
    return out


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


def segment_measures(const int32_t[:, ::1] labels, const double[:, :] s, const double[::1] level,
                     const float[:, :, :] image, Py_ssize_t k):
    """Per label 1..k, in one raster pass: pixel count, intensity sum (of ``s``), centroid sums with
    weights w = max(s - level[label - 1], 0) (sum w, sum w x column, sum w x row), the unweighted
    column and row sums (for a plain mean), and the channel sums of ``image`` (H, W, C). ``s`` and
    ``image`` may be strided views (crops): they are not copied.
    Returns (count (k,), intensity (k,), weighted (k, 3), plain (k, 2), channels (k, C)), float64."""
    cdef Py_ssize_t H = labels.shape[0], W = labels.shape[1], C = image.shape[2], i, j, c, m
    cdef double w
    count = np.zeros(k)
    intensity = np.zeros(k)
    weighted = np.zeros((k, 3))
    plain = np.zeros((k, 2))
    channels = np.zeros((k, C))
    cdef double[::1] n_ = count, s_ = intensity
    cdef double[:, ::1] w_ = weighted, p_ = plain, c_ = channels
    for j in range(H):
        for i in range(W):
            m = labels[j, i] - 1
            if m < 0 or m >= k:
                continue
            n_[m] += 1.0
            s_[m] += s[j, i]
            w = s[j, i] - level[m]
            if w > 0.0:
                w_[m, 0] += w
                w_[m, 1] += w * i
                w_[m, 2] += w * j
            p_[m, 0] += i
            p_[m, 1] += j
            for c in range(C):
                c_[m, c] += image[j, i, c]
    return count, intensity, weighted, plain, channels


cdef Py_ssize_t _flood8(const char[:, ::1] allowed, char[:, ::1] mark, Py_ssize_t[::1] queue, Py_ssize_t[::1] cols,
                        Py_ssize_t tail) noexcept:
    """8-connected flood fill: queue[:tail] holds marked start pixels (flat indices; cols[:tail]
    their columns, so that the loop needs no division); every allowed, unmarked pixel connected to
    them is marked and appended. Returns the queue's new length."""
    cdef Py_ssize_t H = allowed.shape[0], W = allowed.shape[1], head = 0, p, i, q, t, dj, di, n = H * W
    cdef const char* a = &allowed[0, 0]
    cdef char* m = &mark[0, 0]
    cdef Py_ssize_t rows[3]
    rows[:] = [-W, 0, W]
    while head < tail:
        p, i = queue[head], cols[head]
        head += 1
        for t in range(3):  # the rows above, at and below, each from left to right
            dj = rows[t]
            if p + dj < 0 or p + dj >= n:
                continue
            for di in range(-1, 2):
                if (di < 0 and i == 0) or (di > 0 and i == W - 1):
                    continue
                q = p + dj + di
                if a[q] and not m[q]:
                    m[q] = 1
                    queue[tail], cols[tail] = q, i + di
                    tail += 1
    return tail


def regions_rising_to(const double[:, ::1] s, double floor, double level):
    """The pixels of the 8-connected regions of s > floor whose maximum reaches ``level``
    (flood fill of each region, its pixels kept when its maximum is >= level). Returns (H, W) bool."""
    cdef Py_ssize_t H = s.shape[0], W = s.shape[1], i, j, tail, q
    cdef double top
    out = np.zeros((H, W), dtype=np.bool_)
    if H == 0 or W == 0:
        return out
    cdef char[:, ::1] keep = out.view(np.int8)
    cdef char[:, ::1] seen = np.zeros((H, W), dtype=np.int8)
    above = np.asarray(s) > floor
    cdef char[:, ::1] allowed = above.view(np.int8)
    cdef Py_ssize_t[::1] queue = np.empty(H * W, dtype=np.intp)
    cdef Py_ssize_t[::1] cols = np.empty(H * W, dtype=np.intp)
    cdef const char* row
    cdef const char* hit
    cdef const double* sp = &s[0, 0]
    cdef char* kp = &keep[0, 0]
    for j in range(H):
        row = &allowed[j, 0]
        i = 0
        while i < W:
            # the next pixel above the floor (memchr: most of a frame is background), then the rest
            # of its run, which is one region (horizontal neighbours are 8-connected)
            hit = <const char*>memchr(row + i, 1, W - i)
            if hit == NULL:
                break
            i = hit - row
            if not seen[j, i]:
                seen[j, i] = 1
                queue[0], cols[0] = j * W + i, i
                tail = _flood8(allowed, seen, queue, cols, 1)
                top = -INFINITY
                for q in range(tail):  # (flat indices: no division)
                    if sp[queue[q]] > top:
                        top = sp[queue[q]]
                if top >= level:
                    for q in range(tail):
                        kp[queue[q]] = 1
            while i < W and row[i]:
                i += 1
    return out


def spot_mask(const double[:, ::1] s, int32_t[:, ::1] basins, const double[::1] level, const int64_t[:, ::1] seeds):
    """The spot mask: pixels of basin b (1..K) with s >= level[b - 1], kept only in the 8-connected
    pieces of that mask that hold a seed pixel (seeds (K, 2) row, column). ``basins`` is zeroed in
    place outside the mask. Returns the mask (H, W) bool."""
    cdef Py_ssize_t H = s.shape[0], W = s.shape[1], K = level.shape[0], i, j, tail = 0, m
    cdef int32_t b
    inside = np.zeros((H, W), dtype=np.int8)
    cdef char[:, ::1] ins = inside
    out = np.zeros((H, W), dtype=np.bool_)
    cdef char[:, ::1] keep = out.view(np.int8)
    for j in range(H):
        for i in range(W):
            b = basins[j, i]
            if 0 < b <= K and s[j, i] >= level[b - 1]:
                ins[j, i] = 1
    cdef Py_ssize_t[::1] queue = np.empty(max(H * W, 1), dtype=np.intp)
    cdef Py_ssize_t[::1] cols = np.empty(max(H * W, 1), dtype=np.intp)
    for m in range(seeds.shape[0]):
        j, i = seeds[m, 0], seeds[m, 1]
        if 0 <= j < H and 0 <= i < W and ins[j, i] and not keep[j, i]:
            keep[j, i] = 1
            queue[tail], cols[tail] = j * W + i, i
            tail += 1
    _flood8(ins, keep, queue, cols, tail)
    for j in range(H):
        for i in range(W):
            if not keep[j, i]:
                basins[j, i] = 0
    return out


def row_differences(const double[:, ::1] s, Py_ssize_t step):
    """The non-zero |s(j, i + 1) - s(j, i)| for every ``step``-th row j and column i, of s and of
    max(s, 0), in one pass. Returns (positive differences of s, of max(s, 0), the number of
    differences)."""

    cdef Py_ssize_t H = s.shape[0], W = s.shape[1], i, j, n = 0, nu = 0, nc = 0
    cdef double d, a, b
    cdef Py_ssize_t rows = (H + step - 1) // step if H else 0
    cdef Py_ssize_t cols = (W - 1 + step - 1) // step if W > 1 else 0
    total = rows * cols
    out_u = np.empty(total)
    out_c = np.empty(total)
    cdef double[::1] u = out_u, c = out_c
    cdef Py_ssize_t jj, ii
    for jj in range(rows):  # (not range(0, H, step): a variable step compiles to Python's range)
        j = jj * step
        for ii in range(cols):
            i = ii * step
            d = fabs(s[j, i + 1] - s[j, i])
            if d > 0:
                u[nu] = d
                nu += 1
            a = s[j, i + 1] if s[j, i + 1] > 0 else 0.0
            b = s[j, i] if s[j, i] > 0 else 0.0
            d = fabs(a - b)
            if d > 0:
                c[nc] = d
                nc += 1
    return out_u[:nu], out_c[:nc], total
