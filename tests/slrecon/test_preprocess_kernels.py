"""The compiled kernels of slrecon.preprocess (slrecon._preprocess_kernels) against plain-Python
statements of what they compute: the halo model's pair sums, block means, gap pairs and design, the
segments' channel sums and colour spread.

Each reference is the definition written as loops or dense numpy, on small random cases where every
branch is hit (pixels beyond reach, segments without pixels, no spots, checkerboard halves).
Tolerances: the kernels add in the same order as the references, so sums agree to a few ulps
(1e-12 relative); integer outputs exactly.
"""
import math

import numpy as np
import pytest

from slrecon._preprocess_kernels import (gap_design, gap_pairs, halo_pair_sums, intensity_and_block_means,
                                         segment_channel_sums, segment_colour_spread)
from slrecon.preprocess import channel_sum_and_block_means, update_block_means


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


def test_segment_sums_spread_and_block_means_match_numpy():
    """Per-segment sums and colour spread, block means and block-spot pairs against their numpy
    definitions (sums in float64 of float32 pixels: 1e-12 relative)."""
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
