"""The compiled kernel of slrecon.geometry (slrecon._geometry_kernels): the distance of points to
polylines against its definition (each segment's distance, written as a loop), on random walks
with a NaN vertex, and at ties. Tolerances: distances and parameters to 1e-12; the closest segment
is any of those within ``_TIE_PX`` of the least distance (the rounding of two formulations).
"""
import math

import numpy as np
import pytest

from slrecon._geometry_kernels import polyline_distance


def _segment_distances(point, line):
    """The definition: (distance (S-1,), t (S-1,)) of ``point`` to each segment of ``line`` (inf for a
    segment with a non-finite vertex, which the kernel skips)."""
    d, t = np.full(len(line) - 1, math.inf), np.zeros(len(line) - 1)
    for s in range(len(line) - 1):
        a, b = line[s], line[s + 1]
        ab = b - a
        if not np.all(np.isfinite(ab)):
            continue
        len2 = float(ab @ ab) or 1.0
        t[s] = min(max(float((point - a) @ ab) / len2, 0.0), 1.0)
        d[s] = float(np.linalg.norm(point - a - t[s] * ab))
    return d, t


#: Two segments whose distances differ by less than this are tied: the kernel compares squared
#: distances of its own products, the definition norms of numpy's, and the two round differently
#: (by a few ulps of coordinates of ~20 px: ~1e-14 px) on different CPUs' numpy kernels.
_TIE_PX = 1e-9


def _check_polyline_result(point, line, dist, seg, t):
    """The kernel's (distance, segment, t) for one point and polyline against the definition: the
    distance is the least segment distance; the segment is one of those within _TIE_PX of it (the
    only one where no other is that close), with that segment's own t."""
    d, tt = _segment_distances(point, line)
    best = d.min()
    assert dist == pytest.approx(best, rel=1e-12, abs=1e-12)
    tied = np.flatnonzero(d <= best + _TIE_PX)
    assert seg in tied
    assert t == pytest.approx(tt[seg], abs=1e-12)
    return tied


def _seed5_polylines():
    """The case that found the tie: random walks, one vertex behind the camera (NaN), 15 points."""
    rng = np.random.default_rng(5)
    lines = np.cumsum(rng.normal(0.0, 5.0, (4, 12, 2)), axis=1)
    lines[1, 4] = np.nan  # a vertex behind the camera: its two segments are skipped
    uv = rng.uniform(-20, 20, (15, 2))
    return lines, uv


def test_polyline_distance_whole_search_matches_the_definition():
    lines, uv = _seed5_polylines()
    dist, seg, t = polyline_distance(uv, lines, np.zeros((4, 12)), np.zeros((4, 2)), -1)
    for n in range(len(uv)):
        for f in range(len(lines)):
            _check_polyline_result(uv[n], lines[f], dist[n, f], seg[n, f], t[n, f])


def test_polyline_distance_tie_at_a_shared_vertex_accepts_either_segment():
    """A point nearest to the vertex two segments share is at the same distance from both (t = 1 on
    the first, t = 0 on the second): either answer is right, and which one a CPU's rounding picks is
    not a property of the kernel. The seed-5 walk has such a point; so has an exact construction."""
    lines, uv = _seed5_polylines()
    dist, seg, t = polyline_distance(uv, lines, np.zeros((4, 12)), np.zeros((4, 2)), -1)
    ties = [(n, f) for n in range(len(uv)) for f in range(len(lines))
            if len(_check_polyline_result(uv[n], lines[f], dist[n, f], seg[n, f], t[n, f])) > 1]
    assert ties, "the seed-5 case no longer holds a tie: this test would test nothing"
    for n, f in ties:
        assert t[n, f] in (0.0, 1.0)  # at the shared vertex: the end of one segment, the start of the next
    corner = np.array([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]])  # point (2, -1): sqrt(2) from (1, 0) on both
    d, s, tt = polyline_distance(np.array([[2.0, -1.0]]), corner, np.zeros((1, 3)), np.zeros((1, 2)), -1)
    assert d[0, 0] == pytest.approx(math.sqrt(2.0), rel=1e-15)
    assert (s[0, 0], tt[0, 0]) in ((0, 1.0), (1, 0.0))
