"""The compiled kernel of slrecon.identify (slrecon._identify_kernels): the cyclic alignment of
neighbour stacks against its definition (an edit distance per cyclic shift, written as loops), on
random stacks where every branch is hit (empty stacks, padding, impossible pairs).
Tolerances: the kernels add in the same order as the references, so sums agree to a few ulps
(1e-12 relative); integer outputs exactly.
"""
import math

import numpy as np

from slrecon._identify_kernels import stack_alignment


def _stack_reference(a, b, cost, cap):
    """min over cyclic shifts of the fibre stack of the edit-distance alignment (gaps cap / 2)."""
    p = [x for x in a if x >= 0]
    q = [x for x in b if x >= 0]
    gap = cap / 2
    if not p or not q:
        return gap * max(len(p), len(q)), 0
    best = (math.inf, 0)
    for s in range(len(q)):
        qs = q[s:] + q[:s]
        D = [[(math.inf, 0)] * (len(qs) + 1) for _ in range(len(p) + 1)]
        D[0][0] = (0.0, 0)
        for i in range(len(p) + 1):
            for j in range(len(qs) + 1):
                if i == j == 0:
                    continue
                options = []
                if i:
                    options.append((D[i - 1][j][0] + gap, D[i - 1][j][1]))
                if j:
                    options.append((D[i][j - 1][0] + gap, D[i][j - 1][1]))
                if i and j:
                    c = min(cost[p[i - 1], qs[j - 1]], cap)
                    options.append((D[i - 1][j - 1][0] + c, D[i - 1][j - 1][1] + (c < cap)))
                D[i][j] = min(options, key=lambda o: o[0])  # first of equal costs, as the kernel
        if D[-1][-1][0] < best[0]:
            best = D[-1][-1]
    return best


def test_stack_alignment_matches_the_definition():
    rng = np.random.default_rng(3)
    n, f, M, cap = 12, 10, 6, 9.0
    cost = rng.uniform(0.0, 14.0, (n, f))
    cost[rng.random((n, f)) < 0.2] = np.inf  # impossible pairs (off the epipolar candidates)
    P = 200
    a = np.full((P, M), -1, dtype=np.int64)
    b = np.full((P, M), -1, dtype=np.int64)
    for r in range(P):
        la, lb = rng.integers(0, M + 1, 2)
        a[r, :la] = rng.choice(n, la, replace=False)
        b[r, :lb] = rng.choice(f, lb, replace=False)
    got_cost, got_support = stack_alignment(a, b, cost, cap)
    want = [_stack_reference(a[r], b[r], cost, cap) for r in range(P)]
    np.testing.assert_allclose(got_cost, [w[0] for w in want], rtol=1e-12)
    assert np.array_equal(got_support, [w[1] for w in want])
