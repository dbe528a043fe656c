# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Compiled inner loop of slrecon.geometry: the distance of points to polylines (epipolar curves).

The caller validates shapes and dtypes; the kernel trusts them (tests/slrecon/test_geometry_kernels.py
checks it against a plain statement of the distance). Why compiled, and why Cython: setup.py.
"""
from libc.math cimport INFINITY, isfinite, sqrt
from libc.stdint cimport int64_t
import numpy as np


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
