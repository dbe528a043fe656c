"""The compiled decoder kernels (slrecon._kernels) against plain-Python statements of what they compute.

Each reference is the definition written as loops, on small random cases where every branch is hit
(empty stacks, padding, pixels beyond reach, NaN vertices). Tolerances: the kernels add in the same
order as the references, so sums agree to a few ulps (1e-12 relative); integer outputs exactly.
"""
import math

import numpy as np
import pytest

from slrecon._kernels import halo_pair_sums, polyline_distance, stack_alignment


def _halo_reference(labels, uv, knots):
    B = len(knots) - 1
    R = knots[-1]
    acc = {}
    H, W = labels.shape
    for k, (u, v) in enumerate(uv):
        for j in range(H):
            for i in range(W):
                owner = labels[j, i] - 1
                if owner < 0 or owner == k:
                    continue
                d = math.sqrt((i - u) ** 2 + (j - v) ** 2)
                if not d < R:
                    continue
                x = min(max((d - knots[0]) / (knots[1] - knots[0]), 0.0), B)
                b = min(int(x), B - 1)
                row = acc.setdefault((k, owner), np.zeros(B + 1))
                row[b] += 1.0 - x + b
                row[b + 1] += x - b
    keys = sorted(acc)
    return (np.array([j for _, j in keys], dtype=np.int64), np.array([k for k, _ in keys], dtype=np.int64),
            np.array([acc[key][:B] for key in keys]).reshape(-1, B))


@pytest.mark.parametrize("seed", range(4))
def test_halo_pair_sums_match_the_definition(seed):
    rng = np.random.default_rng(seed)
    H, W, N = 40, 55, 9
    uv = rng.uniform([0, 0], [W - 1, H - 1], (N, 2))
    jj, ii = np.mgrid[:H, :W]
    d2 = (ii[..., None] - uv[:, 0]) ** 2 + (jj[..., None] - uv[:, 1]) ** 2
    labels = (np.argmin(d2, axis=2) + 1).astype(np.int32)
    labels[np.min(d2, axis=2) > 5.0**2] = 0  # discs of radius 5 around the centres (Voronoi-cut)
    knots = np.linspace(3.0, 14.0, 7)
    got = halo_pair_sums(labels, uv, knots)
    want = _halo_reference(labels, uv, knots)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    np.testing.assert_allclose(got[2], want[2], rtol=1e-12, atol=1e-12)
    assert len(got[0]) > 0 and not np.any(got[0] == got[1])  # pairs exist; a spot never pairs with itself
    # a box holding every labelled pixel (as Segmentation.box gives it) scans less, bit for bit the same
    rows, cols = np.flatnonzero(labels.any(axis=1)), np.flatnonzero(labels.any(axis=0))
    box = (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1)
    for a, b in zip(halo_pair_sums(labels, uv, knots, box), got):
        assert np.array_equal(a, b)
    # checkerboard: the definition over the pixels with i + j even, scaled by each segment's area
    # over its even pixels
    even = labels * ((ii + jj) % 2 == 0)
    half = halo_pair_sums(labels, uv, knots, box, True)
    want_j, want_k, want_s = _halo_reference(even, uv, knots)
    area = np.bincount(labels.ravel(), minlength=N + 1)[1:] / np.bincount(even.ravel(), minlength=N + 1)[1:]
    assert np.array_equal(half[0], want_j) and np.array_equal(half[1], want_k)
    np.testing.assert_allclose(half[2], want_s * area[want_j][:, None], rtol=1e-12, atol=1e-12)


def test_halo_pair_sums_without_segments_or_spots():
    knots = np.linspace(1.0, 5.0, 5)
    j, k, s = halo_pair_sums(np.zeros((8, 8), np.int32), np.array([[3.0, 3.0]]), knots)
    assert j.size == k.size == 0 and s.shape == (0, 4)
    j, k, s = halo_pair_sums(np.zeros((8, 8), np.int32), np.zeros((0, 2)), knots)
    assert s.shape == (0, 4)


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


def _smooth_random(rng, h, w):
    import cv2

    img = rng.random((h, w))
    return cv2.GaussianBlur(img, (7, 7), 2.0) if min(h, w) > 3 else img


def test_reconstruction_by_dilation_equals_skimage():
    """Reconstruction copies values, never computes them: equality is exact."""
    from skimage.morphology import reconstruction

    from slrecon._kernels import reconstruct_dilation

    rng = np.random.default_rng(1)
    for _ in range(40):
        h, w = rng.integers(1, 50, 2)
        img = _smooth_random(rng, h, w)
        marker = img - rng.uniform(0.0, 0.1)
        ours = reconstruct_dilation(marker, img)
        assert np.array_equal(ours, reconstruction(marker, img, method="dilation", footprint=np.ones((3, 3))))


def test_watershed_equals_skimage():
    """Random smooth heights (no ties), 1-5 markers anywhere (outside the mask: dropped), masks of
    40-100 % of the pixels: the labels must be skimage's exactly."""
    from skimage.segmentation import watershed

    from slrecon._kernels import watershed_4

    rng = np.random.default_rng(2)
    for _ in range(120):
        h, w = rng.integers(1, 50, 2)
        img = _smooth_random(rng, h, w)
        markers = np.zeros((h, w), np.int32)
        k = min(int(rng.integers(1, 6)), h * w)
        markers.flat[rng.choice(h * w, k, replace=False)] = np.arange(1, k + 1)
        floor = np.quantile(img, rng.uniform(0.0, 0.6))
        ours = watershed_4(img, markers, floor)
        assert np.array_equal(ours, watershed(-img, markers, mask=img > floor))


def test_segment_sums_spread_and_block_means_match_numpy():
    """Per-segment sums and colour spread, block means and block-spot pairs against their numpy
    definitions (sums in float64 of float32 pixels: 1e-12 relative)."""
    from slrecon._kernels import gap_pairs, intensity_and_block_means, segment_channel_sums, segment_colour_spread

    rng = np.random.default_rng(7)
    H, W, C, n = 37, 50, 4, 6
    image = rng.random((H, W, C)).astype(np.float32)
    labels = rng.integers(0, n + 1, (H, W)).astype(np.int32)
    sums, area = segment_channel_sums(labels, image, n)
    x = image.reshape(-1, C).astype(np.float64)
    lab = labels.ravel()
    for k in range(n):
        np.testing.assert_allclose(sums[k], x[lab == k + 1].sum(axis=0), rtol=1e-12)
        assert area[k] == np.sum(lab == k + 1)
    scale = rng.uniform(0.5, 2.0, C)
    col = sums * scale / np.linalg.norm(sums * scale, axis=1, keepdims=True)
    spread = segment_colour_spread(labels, image, scale, col)
    inner = labels.copy()
    inner[:3], inner[-5:], inner[:, :2], inner[:, -4:] = 0, 0, 0, 0
    assert np.array_equal(segment_colour_spread(inner, image, scale, col, (3, H - 5, 2, W - 4)),
                          segment_colour_spread(inner, image, scale, col))  # a box holding every label
    for k in range(n):
        xs = x[lab == k + 1] * scale
        perp = xs - (xs @ col[k])[:, None] * col[k]
        assert spread[k] == pytest.approx(np.sum(perp**2), rel=1e-10)
    block, reach = 4, 9.0
    uv = rng.uniform(0, [W, H], (5, 2))
    s, means = intensity_and_block_means(image, block, False, True)
    # the intensity: float32 additions in channel order
    want_s = image[..., 0].copy()
    for c in range(1, C):
        want_s += image[..., c]
    np.testing.assert_array_equal(s, want_s.astype(np.float64))
    nv, nu = H // block, W // block
    want = image[:nv * block, :nu * block].astype(np.float64).reshape(nv, block, nu, block, C).mean(axis=(1, 3))
    np.testing.assert_allclose(means, want.reshape(-1, C).T, rtol=1e-12)
    knots = np.linspace(2.5, reach, 5)  # the halo model's gap: nearest spot centre in [2.5, 9) px
    nearest, gaps, pair_gap, pair_spot, knot, t = gap_pairs(uv, knots, block, nv, nu)
    jj, ii = np.divmod(np.arange(nv * nu), nu)
    d = np.hypot(ii[None] * block + 1.5 - uv[:, :1], jj[None] * block + 1.5 - uv[:, 1:])  # (spots, blocks)
    near_enough = np.isfinite(nearest)
    np.testing.assert_allclose(nearest[near_enough], d.min(axis=0)[near_enough], rtol=1e-12)
    assert np.all(d.min(axis=0)[~near_enough] >= reach)  # blocks left at inf are beyond the reach
    gap = (nearest >= knots[0]) & (nearest < knots[-1])
    assert np.array_equal(gaps, np.flatnonzero(gap)) and gaps.size > 0
    close = (d < reach) & gap[None, :]  # spot by spot, blocks in raster order
    number = np.cumsum(gap) - 1
    assert np.array_equal(pair_spot, np.nonzero(close)[0]) and np.array_equal(pair_gap, number[np.nonzero(close)[1]])
    x = np.clip((d[close] - knots[0]) / (knots[1] - knots[0]), 0.0, 4.0)  # linear interpolation on the knots
    want_knot = np.minimum(x.astype(np.int64), 3)
    assert np.array_equal(knot, want_knot)
    np.testing.assert_allclose(t, x - want_knot, rtol=0, atol=1e-12)
    # checkerboard: the blocks with row + column even exactly as above, the others left out
    no_s, half_means = intensity_and_block_means(image, block, True, False)
    half = gap_pairs(uv, knots, block, nv, nu, True)
    even = (jj + ii) % 2 == 0
    assert no_s is None and intensity_and_block_means(image, 0, False, True)[1] is None
    np.testing.assert_array_equal(half_means[:, even], means[:, even])
    assert np.all(half_means[:, ~even] == 0) and np.all(np.isnan(half[0][~even]))
    np.testing.assert_array_equal(half[0][even], nearest[even])
    assert np.array_equal(half[1], np.flatnonzero(gap & even))
    in_half = even[gaps[pair_gap]]
    renumber = np.cumsum(gap & even) - 1
    np.testing.assert_array_equal(half[2], renumber[gaps[pair_gap[in_half]]])
    for a, b in zip(half[3:], (pair_spot[in_half], knot[in_half], t[in_half])):
        np.testing.assert_array_equal(a, b)


def test_update_block_means_measures_the_changed_blocks_again():
    """After pixels change (a highlight filled in), patching the blocks they touch equals measuring
    the whole image again, for either checkerboard parity of the patch's first block."""
    from slrecon.preprocess import channel_sum_and_block_means, update_block_means

    rng = np.random.default_rng(3)
    image = rng.random((41, 57, 3)).astype(np.float32)
    for r0, c0 in ((9, 13), (9, 17), (0, 2), (38, 50)):
        changed = np.zeros(image.shape[:2], dtype=bool)
        changed[r0:r0 + 3, c0:c0 + 6] = True
        _, means = channel_sum_and_block_means(image)
        edited = image.copy()
        edited[changed] = rng.random((changed.sum(), 3)).astype(np.float32)
        patched = update_block_means(means, edited, changed)
        np.testing.assert_array_equal(patched, channel_sum_and_block_means(edited)[1])


def test_gap_design_is_the_hat_function_sum():
    """D[c, g, b] = sum_k P[k, c] phi_b(d_gk): built here from its definition with dense arrays."""
    from slrecon._kernels import gap_design

    rng = np.random.default_rng(8)
    E, N, C, G, B = 300, 7, 3, 20, 5
    gap = rng.integers(0, G, E)
    spot = rng.integers(0, N, E)
    knot = rng.integers(0, B, E)  # knot B - 1: its right neighbour (the zero knot) has no column
    t = rng.random(E)
    P = rng.normal(size=(N, C))
    want = np.zeros((C, G, B + 1))
    for e in range(E):
        want[:, gap[e], knot[e]] += P[spot[e]] * (1 - t[e])
        want[:, gap[e], knot[e] + 1] += P[spot[e]] * t[e]
    got = gap_design(gap, spot, knot, t, P, G, B)
    np.testing.assert_allclose(got, want[:, :, :B], rtol=1e-12, atol=1e-12)


def test_regions_rising_to_and_segment_measures_match_scipy():
    """The foreground's region test against scipy's 8-connected labelling, and the per-segment
    measures against bincounts (1e-12 relative)."""
    from scipy import ndimage as ndi

    from slrecon._kernels import regions_rising_to, segment_measures

    rng = np.random.default_rng(9)
    for _ in range(20):
        h, w = rng.integers(1, 40, 2)
        s = _smooth_random(rng, h, w)
        floor, level = np.quantile(s, 0.5), np.quantile(s, 0.9)
        regions, n = ndi.label(s > floor, structure=np.ones((3, 3)))
        top = ndi.maximum(s, regions, np.arange(1, n + 1)) if n else np.zeros(0)
        want = np.isin(regions, 1 + np.flatnonzero(top >= level))
        assert np.array_equal(regions_rising_to(s, floor, level), want)
    H, W, C, k = 30, 40, 3, 5
    labels = rng.integers(0, k + 1, (H, W)).astype(np.int32)
    labels[labels == 3] = 0  # label 3 empty
    s = rng.random((H, W))
    level = rng.uniform(0.3, 0.7, k)
    image = rng.random((H, W, C)).astype(np.float32)
    count, intensity, weighted, plain, channels = segment_measures(labels, s, level, image, k)
    jj, ii = np.mgrid[:H, :W]
    for m in range(k):
        px = labels == m + 1
        wgt = np.maximum(s[px] - level[m], 0.0)
        assert count[m] == px.sum()
        np.testing.assert_allclose([intensity[m], *weighted[m], *plain[m]],
                                   [s[px].sum(), wgt.sum(), (wgt * ii[px]).sum(), (wgt * jj[px]).sum(),
                                    ii[px].sum(), jj[px].sum()], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(channels[m], image[px].astype(np.float64).sum(axis=0), rtol=1e-12, atol=1e-12)


def test_spot_mask_matches_scipy_pieces():
    """Pixels above their basin's level, kept in the 8-connected pieces holding a seed, against
    scipy's labelling of the same definition."""
    from scipy import ndimage as ndi

    from slrecon._kernels import spot_mask

    rng = np.random.default_rng(10)
    for _ in range(20):
        h, w = rng.integers(2, 40, 2)
        s = _smooth_random(rng, h, w)
        K = int(rng.integers(1, 5))
        basins = rng.integers(0, K + 1, (h, w)).astype(np.int32)
        level = rng.uniform(s.min(), s.max(), K)
        seeds = np.stack([rng.integers(0, h, K), rng.integers(0, w, K)], axis=1).astype(np.int64)
        mask = (basins > 0) & (s >= np.concatenate([[np.inf], level])[basins])
        pieces, _ = ndi.label(mask, structure=np.ones((3, 3)))
        keep = np.zeros(pieces.max() + 1, dtype=bool)
        keep[pieces[seeds[:, 0], seeds[:, 1]]] = True
        keep[0] = False
        want = mask & keep[pieces]
        got_basins = basins.copy()
        assert np.array_equal(spot_mask(s, got_basins, level, seeds), want)
        assert np.array_equal(got_basins, np.where(want, basins, 0))


def test_row_differences_are_numpys():
    """The non-zero neighbour differences of s and of max(s, 0) at every step-th row and column."""
    from slrecon._kernels import row_differences

    rng = np.random.default_rng(11)
    s = rng.normal(size=(17, 23))
    s[3:6] = 0.0  # flat rows: zero differences are dropped, but counted
    pos, pos_clipped, n = row_differences(s, 3)
    c = np.maximum(s, 0.0)
    d = np.abs(s[::3, 1::3] - s[::3, 0:-1:3]).ravel()  # pairs (i, i + 1), i = 0, 3, ..., < 22
    dc = np.abs(c[::3, 1::3] - c[::3, 0:-1:3]).ravel()
    assert n == d.size
    assert np.array_equal(pos, d[d > 0]) and np.array_equal(pos_clipped, dc[dc > 0])
