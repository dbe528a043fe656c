# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Compiled inner loop of slrecon.identify: the cyclic alignment of neighbour colour stacks.

The caller validates shapes and dtypes; the kernel trusts them (tests/slrecon/test_identify_kernels.py
checks it against a plain statement of the alignment). Why compiled, and why Cython: setup.py.
"""
from libc.math cimport INFINITY
from libc.stdint cimport int64_t
import numpy as np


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
