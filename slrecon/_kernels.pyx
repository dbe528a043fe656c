# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Compiled inner loops of the decoder (built with the package; see pyproject.toml).

Each kernel is a loop nest that numpy could only express with large temporary arrays or a Python
loop per spot. Callers (slrecon.preprocess, slrecon.segment, slrecon.identify, slrecon.geometry)
validate shapes and dtypes; the kernels trust them. Floating-point operations follow the order of
the numpy formulations they replaced, so results are the same to the last bit where the tests
say so (tests/test_slrecon_kernels.py checks each against a plain-Python reference).

Not numba: loading llvmlite's LLVM into a process that runs Mitsuba's LLVM backend (drjit) breaks
drjit's code generation ("LLVM ERROR: Cannot select"), and slbench renders and decodes in one process.
"""
from libc.math cimport floor, INFINITY, isfinite, sqrt
from libc.stdint cimport int32_t, int64_t
import numpy as np


def halo_pair_sums(const int32_t[:, ::1] labels, const double[:, ::1] uv, const double[::1] knots):
    """For every pair (segment j, other spot k) within reach R = knots[-1]: the sums over j's pixels
    x of the hat functions of the knots at max(|x - x_k|, r0) (linear interpolation weights).

    labels : (H, W) int32, 0 background, 1..N. uv : (N, 2) spot centres (u, v) px. knots : (B + 1,)
    equally spaced radii px. Returns (j (P,) int64, k (P,) int64, sums (P, B) float64), pairs sorted
    by k, then j. Each segment's pixels are visited in raster order against the spots within R of
    the segment's bounding box (found in a grid of R x R cells).
    """
    cdef Py_ssize_t H = labels.shape[0], W = labels.shape[1], N = uv.shape[0], B = knots.shape[0] - 1
    cdef double R = knots[B], k0 = knots[0], step = knots[1] - knots[0], d, x, t, dx, dy
    cdef Py_ssize_t i, j, k, b, c, owner, q, n_px = 0, cell, gx, gy, cx, cy, slot, n_touched, e
    if N == 0 or not R > 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, B))
    # labelled pixels grouped by owner (counting sort; raster order within each owner)
    cdef Py_ssize_t[::1] start = np.zeros(N + 1, dtype=np.intp)
    for j in range(H):
        for i in range(W):
            owner = labels[j, i]
            if 0 < owner <= N:
                start[owner] += 1
    for k in range(N):
        start[k + 1] += start[k]
    n_px = start[N]
    cdef Py_ssize_t[::1] fill = np.asarray(start[:N]).copy()
    cdef int32_t[::1] px_i = np.empty(n_px, dtype=np.int32), px_j = np.empty(n_px, dtype=np.int32)
    for j in range(H):
        for i in range(W):
            owner = labels[j, i]
            if 0 < owner <= N:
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
    cdef double[:, ::1] left = np.zeros((N, B + 1))   # per touched spot slot: sum of (1 - t) at knot b
    cdef double[:, ::1] right = np.zeros((N, B + 1))  # ... and of t at knot b + 1
    cdef Py_ssize_t[::1] slot_of = np.full(N, -1, dtype=np.intp)
    cdef Py_ssize_t[::1] touched = np.empty(N, dtype=np.intp)
    cdef Py_ssize_t[::1] cand = np.empty(N, dtype=np.intp)
    cdef Py_ssize_t q0, q1, n_cand, imin, imax, jmin, jmax
    cdef double[:, ::1] sums_view
    out_j, out_k, out_s = [], [], []
    for owner in range(N):
        n_touched = 0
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
        for q in range(q0, q1):
            i, j = px_i[q], px_j[q]
            for e in range(n_cand):
                k = cand[e]
                dx, dy = i - uv[k, 0], j - uv[k, 1]
                d = sqrt(dx * dx + dy * dy)
                if not d < R:
                    continue
                x = (d - k0) / step
                if x < 0.0:
                    x = 0.0
                elif x > B:
                    x = B
                b = min(<Py_ssize_t>x, B - 1)
                t = x - b
                slot = slot_of[k]
                if slot < 0:
                    slot = n_touched
                    slot_of[k] = slot
                    touched[slot] = k
                    n_touched += 1
                left[slot, b] += 1.0 - t
                right[slot, b + 1] += t
        if n_touched == 0:
            continue
        sums = np.empty((n_touched, B))
        sums_view = sums
        for slot in range(n_touched):
            for c in range(B):
                sums_view[slot, c] = left[slot, c] + right[slot, c]
            for c in range(B + 1):
                left[slot, c] = 0.0
                right[slot, c] = 0.0
            slot_of[touched[slot]] = -1
        out_j.append(np.full(n_touched, owner, dtype=np.int64))
        out_k.append(np.asarray(touched[:n_touched]).astype(np.int64))
        out_s.append(sums)
    if not out_j:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, B))
    pj, pk, ps = np.concatenate(out_j), np.concatenate(out_k), np.concatenate(out_s)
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
    cdef Py_ssize_t P = a.shape[0], M = a.shape[1], p, s, i, j, plen, qlen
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
            for j in range(M):
                bs[j] = b[p, (j + s) % qlen] if j < qlen else -1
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
