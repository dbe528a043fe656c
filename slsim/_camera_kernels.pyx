# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Compiled inner loop of slsim.camera: the fixed-point inverse of the Brown-Conrady distortion.

``CameraConfig.undistort`` ran it as numpy array expressions: 30 iterations of ~20 full-length
temporaries each, 0.7 s for the 786 432 pixel rays of a 1024 x 768 frame (the truth and the
vignetting need them). The loop here does the same operations in the same order per point (C
doubles, no fused multiply-add: setup.py), a few milliseconds.
"""
import numpy as np


def undistort_points(const double[::1] xd, const double[::1] yd, double k1, double k2, double p1, double p2,
                     double k3, int iterations):
    """(N,) normalised distorted coordinates -> (x (N,), y (N,)) undistorted: ``iterations`` of
    x <- (xd - 2 p1 x y - p2 (r2 + 2 x^2)) / s, y <- (yd - p1 (r2 + 2 y^2) - 2 p2 x y) / s with
    s = 1 + r2 (k1 + r2 (k2 + r2 k3)), r2 = x^2 + y^2, starting at (xd, yd) (as OpenCV)."""
    cdef Py_ssize_t n = xd.shape[0], i
    cdef int it
    cdef double x, y, r2, s, two_p1 = 2 * p1, two_p2 = 2 * p2
    out_x = np.array(xd)
    out_y = np.array(yd)
    cdef double[::1] ox = out_x, oy = out_y
    for it in range(iterations):  # points inner: independent, so the compiler can vectorise them
        for i in range(n):
            x, y = ox[i], oy[i]
            r2 = x * x + y * y
            s = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            ox[i] = ((xd[i] - two_p1 * x * y) - p2 * (r2 + 2 * x * x)) / s
            oy[i] = ((yd[i] - p1 * (r2 + 2 * y * y)) - two_p2 * x * y) / s
    return out_x, out_y
