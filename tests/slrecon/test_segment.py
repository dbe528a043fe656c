"""slrecon.segment: foreground (H-maxima + per-spot threshold), normalized cut (eq. 2-3), watershed."""
from __future__ import annotations

import inspect
import warnings

import numpy as np
import pytest
import scipy.sparse as sp
from scipy import ndimage as ndi
from skimage.morphology import h_maxima

from slrecon.preprocess import colour_vectors
from slrecon.segment import (SEGMENT_METHODS, Segmentation, SegmentationWarning, find_foreground, foreground,
                             kmeans_rows, laplacian_eigenvectors, ncut, segment, segment_ncut_components,
                             segment_watershed, similarity_graph, spectral)
from slrecon.synthetic import narrowband_colours, render_spots, synthetic_frame

METHODS = list(SEGMENT_METHODS)


def _unit(c):
    c = np.atleast_2d(np.asarray(c, dtype=np.float64))
    return c / np.linalg.norm(c, axis=1, keepdims=True)


def _check_invariants(seg: Segmentation, image: np.ndarray) -> None:
    """Shapes, dtypes and internal consistency every result must have, empty or not."""
    n = seg.n_spots
    assert seg.labels.shape == image.shape[:2] and seg.labels.dtype == np.int32
    assert seg.labels.min() >= 0 and seg.labels.max() == n
    assert seg.centroids_px.shape == (n, 2) and np.isfinite(seg.centroids_px).all()
    assert seg.colour.shape == (n, image.shape[2])
    assert seg.area_px.shape == (n,) and seg.intensity.shape == (n,)
    np.testing.assert_array_equal(seg.area_px, np.bincount(seg.labels.ravel(), minlength=n + 1)[1:])
    assert np.all(seg.area_px > 0)
    assert n <= seg.n_maxima and seg.maxima_px.shape == (seg.n_maxima, 2)
    if n:
        norm = np.linalg.norm(seg.colour, axis=1)
        assert np.all((np.abs(norm - 1) < 1e-9) | (norm == 0))
        # each centroid lies inside its spot's bounding box (u = column, v = row)
        for i, sl in enumerate(ndi.find_objects(seg.labels)):
            u, v = seg.centroids_px[i]
            assert sl[1].start - 1e-9 <= u <= sl[1].stop - 1 + 1e-9 and sl[0].start - 1e-9 <= v <= sl[0].stop - 1 + 1e-9


def _match(found: np.ndarray, truth: np.ndarray, radius: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """For each true spot the index of the nearest found centroid (-1 if none within radius), and the distance."""
    if len(found) == 0:
        return np.full(len(truth), -1), np.full(len(truth), np.inf)
    d = np.linalg.norm(truth[:, None, :] - found[None, :, :], axis=2)
    j = d.argmin(axis=1)
    dist = d[np.arange(len(truth)), j]
    return np.where(dist < radius, j, -1), dist


# --- the foreground stage (segment.foreground) ------------------------------------------------------------

def test_h_maxima_equals_skimage():
    """The compiled reconstruction gives exactly skimage.morphology.h_maxima of the floor-clamped image."""
    rng = np.random.default_rng(11)
    for _ in range(6):  # bounded randomized: smooth random landscapes, random h and floor
        s = ndi.gaussian_filter(rng.normal(size=(int(rng.integers(20, 60)), int(rng.integers(20, 60)))), 2.0)
        s = s - s.min()
        h = float(rng.uniform(0.01, 0.3) * np.ptp(s))
        floor = float(np.percentile(s, rng.uniform(0, 60)))
        ours = foreground.h_maxima(s, h, floor)
        ref = h_maxima(np.maximum(s, floor), h).astype(bool)
        np.testing.assert_array_equal(ours, ref)


def test_mask_is_a_fraction_of_each_spots_own_height():
    """A spot 50x dimmer than its neighbour is masked at the same relative level (the paper's dim blue spots)."""
    colours = _unit(narrowband_colours([450.0, 650.0]))
    centres = np.array([[20.0, 20.0], [50.0, 20.0]])
    image = render_spots((40, 70), centres, colours, radius_px=8.0, amplitude=[1.0, 0.02])
    fg = find_foreground(image, mask_fraction=0.2)
    assert fg.n_maxima == 2
    areas = np.bincount(fg.basins.ravel(), minlength=3)[1:]
    # biweight (1 - rho^2)^2 >= 0.2 inside rho < 0.74, area ~ pi (0.74 x 8)^2 ~ 110 px, smoothed a little
    assert abs(areas[0] - areas[1]) <= 0.1 * areas.max()
    assert 80 < areas.min() and areas.max() < 160


# --- the normalized cut (segment.spectral): graph, eigenvectors, k-means against references -------------

def _tiny_case(third_spot: bool = False):
    """Colour vectors and mask of a half-size grid: two touching spots of different colours (and a
    separate third one), 60-100 mask pixels."""
    centres = [[6.0, 7.0], [11.5, 7.5]] + ([[20.0, 7.0]] if third_spot else [])
    wl = [470.0, 610.0] + ([540.0] if third_spot else [])
    image = render_spots((15, 26), np.array(centres), _unit(narrowband_colours(wl)), radius_px=4.0)
    s = image.sum(axis=2)
    mask = s > 0.15 * s.max()
    return colour_vectors(image.astype(np.float64)), mask, len(centres)


def _dense_w(colours, mask, r=3.0, eps1=0.2, eps2=5.0):
    """Eq. 2 element by element, all pairs (i, j), i = j included: the reference for similarity_graph."""
    rows, cols = np.nonzero(mask)
    vec = colours[rows, cols]
    n = len(rows)
    W = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            d = np.hypot(rows[i] - rows[j], cols[i] - cols[j])
            if d < r:
                cos = np.dot(vec[i], vec[j]) / (np.linalg.norm(vec[i]) * np.linalg.norm(vec[j]))
                theta = np.arccos(np.clip(cos, -1.0, 1.0))
                W[i, j] = np.exp(-theta**2 / eps1**2) * np.exp(-d**2 / eps2**2)
    return W


@pytest.mark.parametrize("params", [{}, {"r": 2.5, "eps1": 0.5, "eps2": 2.0}])
def test_similarity_graph_equals_eq2(params):
    colours, mask, _ = _tiny_case()
    W, nodes = similarity_graph(colours, mask, **params)
    assert 50 <= W.shape[0] <= 100
    np.testing.assert_array_equal(nodes, np.flatnonzero(mask))  # raster order
    # arccos vs the atan2 form near theta = 0 differ by ~1e-8 rad, i.e. ~1e-15 in w
    np.testing.assert_allclose(W.toarray(), _dense_w(colours, mask, **params), rtol=0, atol=1e-12)
    assert abs(W - W.T).max() == 0


def _dense_projector(W: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    d = W.sum(axis=1)
    L = np.eye(len(W)) - W / np.sqrt(np.outer(d, d))
    vals, vecs = np.linalg.eigh(L)
    assert vals[k] - vals[k - 1] > 1e-6, "test case must have a gap after the k-th eigenvalue"
    return vals[:k], vecs[:, :k] @ vecs[:, :k].T


@pytest.mark.parametrize("third_spot", [False, True], ids=["one component", "two components"])
@pytest.mark.parametrize("dense_max", [600, 8], ids=["dense blocks", "subspace iteration"])
def test_eigenvectors_equal_dense_eigh(third_spot, dense_max, monkeypatch):
    monkeypatch.setattr(spectral, "EIGH_DENSE_MAX", dense_max)  # 8 (and no K rule): every block goes through
    monkeypatch.setattr(spectral, "EIGH_DENSE_K_RATIO", 0 if dense_max == 8 else 16)  # subspace_eigh
    colours, mask, k = _tiny_case(third_spot)
    W, _ = similarity_graph(colours, mask)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SegmentationWarning)  # the subspace iteration must converge
        vals, vecs = laplacian_eigenvectors(W, k)
    ref_vals, ref_proj = _dense_projector(W.toarray(), k)
    np.testing.assert_allclose(vals, ref_vals, atol=1e-10)
    np.testing.assert_allclose(vecs.T @ vecs, np.eye(k), atol=1e-10)  # orthonormal columns
    # Eigenvectors are defined up to sign / rotation within degenerate eigenspaces (the 0 of each
    # component): compare the projectors onto the spanned subspace.
    np.testing.assert_allclose(vecs @ vecs.T, ref_proj, atol=1e-7)


def test_eigenvectors_of_separate_spots_are_the_closed_form_null_space():
    """k = number of graph components: the answer is D^1/2 1 on each component (no solver)."""
    image = render_spots((12, 30), np.array([[6.0, 6.0], [22.0, 6.0]]), _unit(narrowband_colours([480.0, 600.0])),
                         radius_px=4.0)
    s = image.sum(axis=2)
    colours, mask = colour_vectors(image.astype(np.float64)), s > 0.15 * s.max()
    W, _ = similarity_graph(colours, mask)
    vals, vecs = laplacian_eigenvectors(W, 2)
    ref_vals, ref_proj = _dense_projector(W.toarray(), 2)
    np.testing.assert_allclose(vals, ref_vals, atol=1e-12)
    np.testing.assert_allclose(vecs @ vecs.T, ref_proj, atol=1e-9)


def _grid_laplacian(rows: int, cols: int) -> "sp.csr_matrix":
    """Normalised Laplacian of a 4-connected rows x cols grid with smoothly varying weights: its
    small eigenvalues are spread (no near-zero cluster), so the subspace iteration shifts."""
    rng = np.random.default_rng(3)
    idx = np.arange(rows * cols).reshape(rows, cols)
    src = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    dst = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    w = rng.uniform(0.5, 1.5, src.size)
    W = sp.csr_matrix((np.concatenate([w, w]), (np.concatenate([src, dst]), np.concatenate([dst, src]))),
                        shape=(rows * cols,) * 2)
    return spectral.normalised_laplacian(W)


def test_count_below_is_the_inertia():
    L = _grid_laplacian(12, 15)
    vals = np.linalg.eigvalsh(L.toarray())
    for tau in (0.5 * (vals[0] + vals[1]), 0.01, 0.1, 0.5 * (vals[40] + vals[41]), 0.7):
        assert spectral.count_below(L, tau) == int((vals < tau).sum())


@pytest.mark.parametrize("settled", [spectral.SHIFT_SETTLED, np.inf],
                         ids=["shift when settled", "shift asked too early"])
def test_shifted_subspace_iteration_finds_the_smallest_eigenpairs(settled, monkeypatch):
    """The shift moves to theta_k / 2 once theta_k settles. Asked after the first step (np.inf),
    theta_k is still far above lambda_{m+1} and a shift there would converge to the eigenvalues
    nearest it: the inertia count must refuse it (more than m eigenvalues below 1.5 theta_k)."""
    monkeypatch.setattr(spectral, "SHIFT_SETTLED", settled)
    L = _grid_laplacian(30, 30)
    k, m = 30, 48  # (measured: 43 eigenvalues below 1.5 theta_k when settled, 52 after the first step)
    counts = []
    count_below = spectral.count_below
    monkeypatch.setattr(spectral, "count_below", lambda *a: counts.append(count_below(*a)) or counts[-1])
    start = np.random.default_rng(0).standard_normal((L.shape[0], m))
    with warnings.catch_warnings():
        warnings.simplefilter("error", SegmentationWarning)  # must converge
        vals, vecs = spectral.subspace_eigh(L, k, start)
    ref_vals, ref_vecs = np.linalg.eigh(L.toarray())
    assert ref_vals[k] - ref_vals[k - 1] > 1e-4  # a gap: the subspace is well defined
    np.testing.assert_allclose(vals, ref_vals[:k], atol=1e-12)  # residual 1e-8: eigenvalues to ~1e-16
    np.testing.assert_allclose(vecs.T @ vecs, np.eye(k), atol=1e-10)
    np.testing.assert_allclose(vecs @ vecs.T, ref_vecs[:, :k] @ ref_vecs[:, :k].T, atol=1e-7)
    assert len(counts) == 1 and (counts[0] <= m) == (settled != np.inf)  # shifted when settled only


def test_shift_that_cannot_be_factorised_is_not_taken(monkeypatch):
    """SuperLU refuses an exactly singular L - sigma I (the shift an eigenvalue to rounding): the
    iteration must keep its unshifted factor and still converge, not fail."""
    factor = spectral.factor_shifted
    positive = []  # the shifts asked for: first the inertia count's (1.5 theta_k), then the move's

    def refusing(L, sigma):
        if sigma > 0:
            positive.append(sigma)
            if len(positive) == 2:
                raise RuntimeError("Factor is exactly singular")
        return factor(L, sigma)

    monkeypatch.setattr(spectral, "factor_shifted", refusing)
    L = _grid_laplacian(30, 30)
    start = np.random.default_rng(0).standard_normal((L.shape[0], 48))
    with warnings.catch_warnings():
        warnings.simplefilter("error", SegmentationWarning)
        vals, _ = spectral.subspace_eigh(L, 30, start)
    assert len(positive) == 2  # the count passed and the move was refused
    np.testing.assert_allclose(vals, np.linalg.eigvalsh(L.toarray())[:30], atol=1e-12)


def test_block_asked_for_more_eigenpairs_when_the_count_says_so(monkeypatch):
    """Two components: a long grid strip (many small eigenvalues) with one seed and a small
    well-connected block with many seeds. The strip is first asked for 2 pairs; its eigenvalues
    below the k-th are counted (inertia) and it is solved again: the result is the dense answer."""
    monkeypatch.setattr(spectral, "EIGH_DENSE_MAX", 8)
    strip = _grid_laplacian(4, 60)
    W_strip = sp.identity(strip.shape[0]) - strip  # D^-1/2 W D^-1/2 of the strip, as a similarity
    block = np.ones((12, 12)) - np.eye(12)
    W = sp.block_diag([W_strip, sp.csr_matrix(block)]).tocsr()
    W.data = np.abs(W.data)
    k = 14
    seeds = np.concatenate([[0], strip.shape[0] + np.arange(12)])
    vals, vecs = laplacian_eigenvectors(W, k, seeds=seeds)
    ref_vals, ref_proj = _dense_projector(W.toarray(), k)
    np.testing.assert_allclose(vals, ref_vals, atol=1e-10)
    np.testing.assert_allclose(vecs @ vecs.T, ref_proj, atol=1e-7)
    assert np.count_nonzero(np.abs(vecs[:strip.shape[0]]).sum(axis=0) > 0) >= 3  # the strip gave > 2 of them


def _lloyd(A, seeds, max_iter=100):
    """Plain Lloyd's k-means, every distance recomputed each iteration. Distances by the same
    formula |a|^2 - 2 a.c + |c|^2 as kmeans_rows (and centres as sums / counts): the zeroed rows
    below make exact ties, which (a - c)^2 summed per coordinate would round differently. The tie
    rule of kmeans_rows: after the first assignment a row moves only to a centre closer by > tie."""
    centres = np.array(seeds, dtype=np.float64)
    a2 = np.einsum("ij,ij->i", A, A)
    tie = 1e-12 * (1.0 + a2.max())
    assign = np.full(len(A), -1)
    rows = np.arange(len(A))
    for it in range(max_iter):
        d2 = a2[:, None] - 2.0 * (A @ centres.T) + np.einsum("ij,ij->i", centres, centres)[None, :]
        new = np.argmin(d2, axis=1)
        if it > 0:
            new = np.where(d2[rows, new] > d2[rows, assign] - tie, assign, new)
        if np.array_equal(new, assign):
            break
        assign = new
        for c in range(len(centres)):
            if np.any(assign == c):
                centres[c] = A[assign == c].sum(axis=0) / np.sum(assign == c)
    return assign


def test_kmeans_rows_equals_lloyds_iterations():
    """The bounds only skip rows whose assignment cannot change: the result must be Lloyd's, on
    overlapping clusters (many rows near boundaries), dense and block-sparse embeddings, K = 1..9."""
    rng = np.random.default_rng(0)
    for _ in range(60):
        n, d, k = int(rng.integers(5, 300)), int(rng.integers(1, 10)), int(rng.integers(1, 10))
        A = rng.normal(size=(n, d)) + rng.integers(0, 4, (n, 1)) * 1.5
        if d > 3:
            A[rng.random((n, d)) < 0.8] = 0.0  # mostly zeros: the sparse path
        A /= np.maximum(np.linalg.norm(A, axis=1, keepdims=True), 1e-300)
        seeds = A[rng.choice(n, min(k, n), replace=False)]
        assert np.array_equal(kmeans_rows(A, seeds), _lloyd(A, seeds))


def test_kmeans_rows_keeps_tied_rows_between_coincident_centres():
    """Two maxima with the same embedding row give two centres equal to rounding; the rows tied
    between them must not trade places on rounding: they stay where the first assignment (the
    rounding) put them, and the result is Lloyd's with the tie rule, the same however many more
    iterations are allowed (it has ended)."""
    rng = np.random.default_rng(1)
    v = _unit(rng.normal(size=6))[0]
    tied = np.tile(v, (40, 1)) * (1.0 + rng.uniform(-4e-16, 4e-16, (40, 1)))  # equal to rounding
    other = rng.normal(size=(60, 6))
    other = _unit(other - np.outer(other @ v, v))  # orthogonal to v: never in the tied rows' clusters
    A = np.vstack([tied, other])
    seeds = np.vstack([v, v * (1.0 + 2.2e-16), other[:3]])
    assign = kmeans_rows(A, seeds)
    first = np.argmin(np.einsum("ij,ij->i", A, A)[:, None] - 2.0 * (A @ seeds.T)
                      + np.einsum("ij,ij->i", seeds, seeds)[None, :], axis=1)
    assert set(assign[:40]) <= {0, 1} and np.array_equal(assign[:40], first[:40])
    assert np.array_equal(assign, _lloyd(A, seeds))
    assert np.array_equal(assign, kmeans_rows(A, seeds, max_iter=1000))


def test_kmeans_rows_separates_clear_clusters():
    rng = np.random.default_rng(5)
    centres = np.eye(3)
    truth = rng.integers(0, 3, 300)
    A = centres[truth] + rng.normal(0, 0.05, (300, 3))
    assign = kmeans_rows(A, centres + 0.2)
    np.testing.assert_array_equal(assign, truth)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("distance", [8.0, 9.5])
def test_two_touching_spots_of_different_colours_are_separated(method, distance):
    centres = np.array([[16.0, 15.3], [16.0 + distance, 15.8]])
    colours = _unit(narrowband_colours([460.0, 620.0]))
    image = render_spots((32, 44), centres, colours, radius_px=6.0)
    seg = SEGMENT_METHODS[method](image)
    _check_invariants(seg, image)
    assert seg.n_maxima == 2 and seg.n_spots == 2
    j, dist = _match(seg.centroids_px, centres)
    assert sorted(j) == [0, 1]
    # The overlap (supports 12 px wide at 8-9.5 px apart) pulls each centroid towards the other
    # spot by up to ~0.25 px; the colours are recovered to within 0.1 rad.
    assert dist.max() < 0.4
    angle = np.arccos(np.clip(np.sum(seg.colour[j] * colours, axis=1), -1, 1))
    assert angle.max() < 0.1
    # Each spot's label covers the pixels where its own light dominates (10:1; the cut works on
    # 2 x 2 blocks, so its boundary may sit one pixel off the 1:1 line).
    own = [render_spots((32, 44), centres[i:i + 1], colours[i:i + 1], radius_px=6.0).sum(axis=2) for i in range(2)]
    for i in range(2):
        dominant = (own[i] > 10 * own[1 - i]) & (seg.labels > 0)
        assert np.all(seg.labels[dominant] == j[i] + 1)


# --- the three methods (segment.methods) on a probe-like frame -------------------------------------------

@pytest.fixture(scope="module")
def frames():
    clean = synthetic_frame(shape=(384, 512), n_rings=6, pitch_px=24.0, radius_px=6.0, seed=3)
    noisy = synthetic_frame(shape=(384, 512), n_rings=6, pitch_px=24.0, radius_px=6.0, seed=3, noise_sigma=0.002)
    results = {}
    for name, f in (("clean", clean), ("noisy", noisy)):
        with warnings.catch_warnings():
            warnings.simplefilter("error", SegmentationWarning)  # no partial results on these frames
            results[name] = (f, {m: SEGMENT_METHODS[m](f.image) for m in METHODS})
    return results


@pytest.mark.parametrize("kind, truth_tol_px", [("clean", 0.1), ("noisy", 0.5)])
def test_methods_agree_on_a_127_spot_frame(frames, kind, truth_tol_px):
    """Issue acceptance (fast vs ncut): the same spots on >= 99 %, centroids within 0.1 px of each other,
    and (noise-free) within 0.1 px of the truth. Noisy: peak SNR 25..500, the truth within 0.5 px."""
    f, segs = frames[kind]
    matched = {}
    for m, seg in segs.items():
        _check_invariants(seg, f.image)
        j, dist = _match(seg.centroids_px, f.centres_px)
        assert np.mean(j >= 0) >= 0.99, m
        assert len(set(j[j >= 0])) == np.sum(j >= 0), m  # one-to-one
        assert dist[j >= 0].max() < truth_tol_px, m  # clean: measured max 0.008 px; noisy: 0.17 px
        matched[m] = j
    ref = matched["ncut"]
    for m in METHODS:
        both = (ref >= 0) & (matched[m] >= 0)
        assert np.mean(both) >= 0.99
        gap = np.linalg.norm(segs[m].centroids_px[matched[m][both]] - segs["ncut"].centroids_px[ref[both]], axis=1)
        assert gap.max() < 0.1, m


def test_spot_colours_decode_to_their_wavelengths(frames):
    """The segmentation's mean colour vector feeds the wavelength lookup: noise-free within 1 nm."""
    from slrecon.synthetic import MS8_CENTRES_NM, gaussian_filter_set
    from slrecon.wavelength import WavelengthLUT

    f, segs = frames["clean"]
    grid = np.arange(380.0, 780.05, 0.1)
    lut = WavelengthLUT.from_filter_set(gaussian_filter_set(MS8_CENTRES_NM, 50.0, grid), grid)
    j, _ = _match(segs["ncut"].centroids_px, f.centres_px)
    est, _ = lut.estimate(segs["ncut"].colour[j])
    assert np.abs(est - f.wavelength_nm).max() < 1.0


# --- robustness --------------------------------------------------------------------------------------------

def _run(method, image):
    before = image.copy()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        seg = SEGMENT_METHODS[method](image)
    np.testing.assert_array_equal(image, before)  # never modified (NaNs compare equal here)
    _check_invariants(seg, image)
    return seg, [w for w in caught if issubclass(w.category, (SegmentationWarning, RuntimeWarning))]


@pytest.mark.parametrize("method", METHODS)
def test_degenerate_images_warn_and_return_empty(method):
    for image in (np.zeros((40, 50, 8), np.float32), np.ones((40, 50, 3), np.float32),
                  np.full((40, 50, 8), 7.5, np.float64), np.zeros((1, 1, 1), np.float32)):
        seg, caught = _run(method, image)
        assert seg.n_spots == 0 and caught, image.shape
        assert any(issubclass(w.category, SegmentationWarning) for w in caught)


@pytest.mark.parametrize("method", METHODS)
def test_single_spot_and_nan_images(method):
    centre = np.array([[20.3, 17.6]])
    image = render_spots((40, 45), centre, _unit(narrowband_colours([530.0])), radius_px=6.0)
    seg, caught = _run(method, image)
    assert seg.n_spots == 1 and not caught
    assert np.linalg.norm(seg.centroids_px[0] - centre[0]) < 0.05
    bad = image.copy()
    bad[2, 3, 1] = np.nan
    bad[30, 40, :] = np.inf
    seg, caught = _run(method, bad)
    assert any("non-finite" in str(w.message) for w in caught)
    assert seg.n_spots == 1 and np.linalg.norm(seg.centroids_px[0] - centre[0]) < 0.05


@pytest.mark.parametrize("method", METHODS)
def test_random_images_never_crash(method):
    """Bounded randomized: 25 images of random size, channels and content (noise, saturation, NaN,
    negative values, single hot pixels, spot fields); the result is consistent or empty with a warning."""
    rng = np.random.default_rng(2024)
    for trial in range(25):
        h, w = int(rng.integers(1, 60)), int(rng.integers(1, 60))
        c = int(rng.choice([1, 3, 8, 16]))
        kind = trial % 5
        if kind == 0:  # pure noise, possibly negative
            image = rng.normal(0.0, 1.0, (h, w, c))
        elif kind == 1:  # uniform noise with saturated patches
            image = np.minimum(rng.uniform(0, 2, (h, w, c)), 1.0)
        elif kind == 2:  # random spots on noise
            n = int(rng.integers(0, 6))
            centres = rng.uniform(0, [w, h], (n, 2))
            image = render_spots((h, w), centres, rng.uniform(0, 1, (n, c)), radius_px=float(rng.uniform(1, 8)),
                                 noise_sigma=float(rng.uniform(0, 0.05)), rng=rng)
        elif kind == 3:  # hot pixels on black
            image = np.zeros((h, w, c))
            image[rng.integers(0, h, 3), rng.integers(0, w, 3)] = rng.uniform(0, 10, (3, c))
        else:  # NaN sprinkled over a spot field
            image = render_spots((h, w), rng.uniform(0, [w, h], (3, 2)), rng.uniform(0, 1, (3, c)), radius_px=4.0)
            image[rng.uniform(size=(h, w)) < 0.05] = np.nan
        image = image.astype(rng.choice([np.float32, np.float64]))
        seg, caught = _run(method, image)
        if seg.n_spots == 0:
            assert caught, (trial, image.shape)


@pytest.mark.parametrize("method", METHODS)
def test_bad_inputs_raise_clear_errors(method):
    fn = SEGMENT_METHODS[method]
    with pytest.raises(ValueError, match="floating-point"):
        fn(np.zeros((10, 10, 3), np.uint16))
    with pytest.raises(ValueError, match="floating-point"):
        fn(np.zeros((10, 10, 3), bool))
    with pytest.raises(ValueError, match=r"\(H, W, C\) with ndim 3.*image\[\.\.\., None\]"):
        fn(np.zeros((10, 10), np.float32))
    with pytest.raises(ValueError, match="ndim 3"):
        fn(np.zeros((2, 10, 10, 3), np.float32))
    with pytest.raises(ValueError, match="numpy array"):
        fn([[[0.0]]])
    with pytest.raises(ValueError, match="mask_fraction"):
        fn(np.zeros((10, 10, 3), np.float32), mask_fraction=1.5)


def test_registry_and_dispatch():
    assert set(SEGMENT_METHODS) == {"ncut", "ncut_components", "watershed"}
    common = {"smooth_sigma", "ksize", "h_rel", "noise_k", "mask_fraction"}
    for fn in SEGMENT_METHODS.values():
        params = inspect.signature(fn).parameters
        assert next(iter(params)) == "image"
        assert all(p.kind is inspect.Parameter.KEYWORD_ONLY for name, p in params.items() if name != "image")
        assert common <= set(params)
        assert fn.__doc__ and "Returns a Segmentation" in fn.__doc__
    image = render_spots((30, 30), np.array([[15.0, 15.0]]), np.ones((1, 3)), radius_px=5.0)
    assert segment(image, method="watershed").n_spots == 1
    with pytest.raises(ValueError, match="unknown method 'fast'.*ncut, ncut_components, watershed"):
        segment(image, method="fast")


def test_deterministic():
    f = synthetic_frame(shape=(200, 260), n_rings=3, pitch_px=22.0, seed=9, noise_sigma=0.01)
    for m in METHODS:
        a, b = SEGMENT_METHODS[m](f.image), SEGMENT_METHODS[m](f.image)
        np.testing.assert_array_equal(a.labels, b.labels)
        np.testing.assert_array_equal(a.centroids_px, b.centroids_px)


def test_ncut_components_gives_each_component_its_maxima():
    """Three touching spots of which two share nearly one colour, next to an isolated spot: per
    component the cut gets K_c clusters, so all four spots come out."""
    centres = np.array([[12.0, 14.0], [21.0, 14.0], [30.0, 14.0], [60.0, 14.0]])
    colours = _unit(narrowband_colours([500.0, 505.0, 640.0, 560.0]))
    image = render_spots((28, 76), centres, colours, radius_px=6.0)
    seg = segment_ncut_components(image)
    assert seg.n_spots == 4
    j, dist = _match(seg.centroids_px, centres)
    assert sorted(j) == [0, 1, 2, 3] and dist.max() < 0.5


@pytest.mark.parametrize("method", ["ncut", "ncut_components"])
def test_oversized_graph_falls_back_to_watershed(method, monkeypatch):
    monkeypatch.setattr(ncut, "MAX_EMBEDDING_BYTES", 0)
    centres = np.array([[12.0, 14.0], [21.0, 14.0]])
    image = render_spots((28, 34), centres, _unit(narrowband_colours([480.0, 640.0])), radius_px=6.0)
    with pytest.warns(SegmentationWarning, match="too large"):
        seg = SEGMENT_METHODS[method](image)
    np.testing.assert_array_equal(seg.labels, segment_watershed(image).labels)


@pytest.mark.parametrize("method", METHODS)
def test_half_saturated_image_warns(method):
    """A saturated half-frame is one big plateau: at most one 'spot', flagged as implausible."""
    image = np.zeros((200, 220, 3), np.float32)
    image[:, :110] = 1.0
    seg, caught = _run(method, image)
    assert seg.n_spots <= 1
    assert any("larger than" in str(w.message) or "no spots" in str(w.message) for w in caught)


def test_noise_median_with_many_zeros_equals_numpys():
    """The noise estimate's median skips the exact zeros of a clipped image (np.partition is slow
    on ties); it must equal np.median to the bit, whatever the share of zeros."""
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 10, 11, 1000):
        for zero_share in (0.0, 0.3, 0.5, 0.7, 1.0):
            d = np.abs(rng.normal(size=n))
            d[rng.random(n) < zero_share] = 0.0
            assert foreground.median_with_zeros(d[d > 0], d.size) == np.median(d)
