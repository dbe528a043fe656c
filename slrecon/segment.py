"""Spot segmentation: foreground mask from regional maxima, then spots by normalized cut (paper Section 2.4).

Three methods share one signature and one foreground stage (``SEGMENT_METHODS``)::

    segment_fn(image (H, W, C) float, *, options...) -> Segmentation

* ``"ncut"``: the paper's algorithm: resize by 0.5, similarity graph of eq. 2 over the mask pixels,
  the K eigenvectors of the normalised Laplacian (eq. 3), rows normalised, k-means with K = the
  number of regional maxima, labels back at full resolution.
* ``"ncut_components"``: the same normalized cut run on each connected component of the mask
  separately, with K per component = the maxima in it (faster; equal to ``"ncut"`` wherever the
  global cut gives each component as many clusters as it has maxima).
* ``"watershed"``: the fast mode: marker-controlled watershed of the smoothed intensity, markers =
  the maxima, limited to the mask.

Foreground stage (all methods), on the intensity s = sum of the channels (negative values clipped
to 0), smoothed like the paper's pre-processing (Gaussian, sigma 1 px, 7 x 7):

1. Background b = median of s (robust to the spots, which cover well under half of a frame; a
   dark, roughly uniform background is assumed, as in the endoscope with its white light off: a
   flat bright image, median > 0.9 x maximum (saturated, white-lit), gives no spots and a warning).
   Noise sigma_n of the smoothed s, from the median absolute difference of neighbouring raw
   pixels (blind to spots and smooth shading) times the smoothing's noise gain.
   h = max(h_rel x (max s - b), noise_k x sigma_n, 1e-6 x max s): the H-maxima height, relative
   to the image's dynamic range, never below the noise nor the float rounding of the smoothing.
2. Floor f = b + h / 2: s is clamped to >= f (everything dimmer is background), and so is every
   connected region above the floor that does not rise to f + h (it cannot hold a maximum).
3. Markers (K = ``n_maxima``): the H-maxima of the clamped s, exactly as
   ``skimage.morphology.h_maxima`` (8-connected plateaus from which every path to a higher plateau
   dips by >= h, and which rise >= h above the floor); computed by a compiled reconstruction
   (slrecon._kernels; tests check it against skimage).
4. Basins: marker-controlled watershed of -s over the pixels above the floor, 4-connected: the
   algorithm of ``skimage.segmentation.watershed``, compiled in slrecon._kernels (tests check
   they agree).
5. Mask, the "morphological transform that covers as many spots as possible": in the basin of
   marker k, the pixels with s >= b + mask_fraction x (p_k - b), p_k the marker's height: a
   threshold at a fraction of *each* spot's own height, so dim (blue) spots are covered as well as
   bright ones (never below the floor); connected pieces that contain no marker are dropped.
   The fast mode's spots are these basins restricted to the mask.

Outputs at full resolution: labels 1..N ordered like the markers (raster order of their first
pixel; a marker whose cluster comes out empty is skipped), centroids weighted by the un-smoothed
channel sum above half the spot's height (``CENTROID_FRACTION``: on tissue the halos of touching
spots make the segment edges, where methods differ, carry light), the spot colour (see ``Segmentation``). The image is
processed in float32, the intensity in float64.

Defaults were checked on slsim's demo frame (plane at 100 mm, 8 bands, 127 spots whose peak
brightness spans 130:1): all 127 found, centroids within 0.03 px of the ray-cast truth.
"""
from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy import ndimage as ndi
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu
from slrecon._kernels import (h_maxima_mask, regions_rising_to, row_differences, segment_measures, spot_mask,
                              watershed_4)
from slrecon.preprocess import blur, finite_image, row_medians, channel_sum, check_image, colour_vectors

__all__ = ["Segmentation", "SegmentationWarning", "SEGMENT_METHODS", "segment", "segment_ncut",
           "segment_ncut_components", "segment_watershed", "find_foreground", "Foreground",
           "similarity_graph", "laplacian_eigenvectors", "kmeans_rows"]

_EIGH_DENSE_MAX = 1500      # graph components up to this many nodes use dense LAPACK (~0.3 s at 1500, one core)
_EIGH_DENSE_K_RATIO = 16     # ... and larger ones when K >= nodes / 16: a big block converges slowly there
_SHIFT_SETTLED = 0.05        # the subspace iteration's shift moves once theta_k changes by less than this in a step
CENTROID_FRACTION = 0.5  # a spot's centroid is taken over its pixels above half its height (FWHM centroid)
BRIGHT_BACKGROUND_FRACTION = 0.9  # median above this fraction of the maximum: a flat bright image, no spots
_MAX_EMBEDDING_BYTES = 2**29  # (nodes x K) float64 embedding above 512 MiB: ncut falls back to watershed
_MAX_BLOCK_NODES = 40000      # ... and so does a graph component this large that needs eigenvectors
_MAX_SPOT_FRACTION = 0.05     # a "spot" larger than this fraction of the image ...
_MAX_SPOT_PX = 10000          # ... and than this many pixels (127 such would not fit a frame) gets a warning
_CONN8 = np.ones((3, 3), dtype=bool)


class SegmentationWarning(RuntimeWarning):
    """An image gave an empty or partial segmentation (no spots, merged spots, a fallback)."""


@dataclass(frozen=True, eq=False)
class Segmentation:
    """Spots found in one image (N spots, K regional maxima).

    labels : (H, W) int32, 0 background, 1..N spots.
    centroids_px : (N, 2) float64 (u, v), intensity-weighted over each spot's pixels, weights = the
        un-smoothed channel sum minus the spot's half-height level (``CENTROID_FRACTION``, clipped at
        0), full resolution, OpenCV convention (pixel centres at integers).
    area_px : (N,) int64 pixels per spot.
    colour : (N, C) float64 mean colour vector: the unit vector of the spot's summed channel values
        (= the mean of its pixels' colour vectors weighted by pixel brightness, renormalised).
    n_maxima : K, the regional maxima (markers) found; N <= K (a cluster may come out empty).
    intensity : (N,) float64 summed channel sum over the spot's pixels, image units x pixels.
    maxima_px : (K, 2) float64 (u, v) of each maximum (centroid of its plateau).
    method : the method's name. noise_k : the noise multiple the H-maxima height was held to.
    channel_sums : (N, C) float64 each spot's summed channel values (``colour`` is their unit vector).
    box : (row0, row1, col0, col1): every labelled pixel lies in labels[row0:row1, col0:col1] (None:
        anywhere).
    """

    labels: np.ndarray
    centroids_px: np.ndarray
    area_px: np.ndarray
    colour: np.ndarray
    n_maxima: int
    intensity: np.ndarray = field(default_factory=lambda: np.zeros(0))
    maxima_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    method: str = ""
    noise_k: float = float("nan")
    channel_sums: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    box: tuple[int, int, int, int] | None = None

    @property
    def n_spots(self) -> int:
        return len(self.centroids_px)


@dataclass(frozen=True, eq=False)
class Foreground:
    """The shared foreground stage, cropped to the box ``crop`` = (row0, row1, col0, col1).

    image : (h, w, C) float32 input crop (finite); s : (h, w) float64 un-smoothed channel sum (>= 0);
    s_smooth : (h, w) float64 smoothed, clamped to >= floor; markers : (h, w) int32 maxima 1..K;
    marker_rc : (K, 2) int row/col (crop) of one pixel per marker (nearest its plateau centroid);
    maxima_rc : (K, 2) float64 plateau centroids (crop); basins : (h, w) int32 watershed labels;
    mask : (h, w) bool; level : (K,) mask threshold of each marker's spot; centroid_level : (K,) the
    level above which a spot's pixels weigh in its centroid; background, h, floor : scalars of s
    (image units); noise_k : the noise multiple h was held to (raised by ``real_noise_k``).
    """

    crop: tuple[int, int, int, int]
    image: np.ndarray
    s: np.ndarray
    s_smooth: np.ndarray
    markers: np.ndarray
    marker_rc: np.ndarray
    maxima_rc: np.ndarray
    basins: np.ndarray
    mask: np.ndarray
    level: np.ndarray
    centroid_level: np.ndarray
    background: float
    h: float
    floor: float
    noise_k: float = float("nan")

    @property
    def n_maxima(self) -> int:
        return len(self.marker_rc)


def _warn(message: str) -> None:
    warnings.warn(message, SegmentationWarning, stacklevel=3)


def _h_maxima(s: np.ndarray, h: float, floor: float) -> np.ndarray:
    """skimage.morphology.h_maxima(max(s, floor), h) (8-connected): reconstruction by dilation of
    (s - h) under s (compiled: slrecon._kernels.h_maxima_mask), started from max(s - h, floor),
    which gives the same reconstruction wherever a maximum exists."""
    return h_maxima_mask(np.ascontiguousarray(s, dtype=np.float64), float(h), float(floor))


def _noise_sigmas(s: np.ndarray, step: int) -> tuple[float, float]:
    """Robust pixel-noise sigma of an (H, W) image from horizontal neighbour differences:
    1.4826 x median |s(j, i+1) - s(j, i)| / sqrt 2, at every ``step``-th row and column; of s and
    of max(s, 0) (one compiled pass). Differences cancel smooth backgrounds and the spots (a minority
    of pixels), so this sees only the noise."""
    if s.shape[1] < 2:
        return 0.0, 0.0
    pos, pos_clipped, n = row_differences(np.ascontiguousarray(s, dtype=np.float64), int(step))
    k = 1.4826 / np.sqrt(2.0)
    return k * _median_positive(pos, n), k * _median_positive(pos_clipped, n)


def _median_positive(positive: np.ndarray, n: int) -> float:
    """np.median of n values >= 0 of which ``positive`` are the non-zero ones (a clipped or flat
    image's differences hold many exact zeros): the zeros are the lowest ranks, so only the
    positive values are partitioned (np.partition slows down ~10x on so many ties)."""
    zeros = n - positive.size
    lo, hi = (n - 1) // 2, n // 2
    if hi < zeros:
        return 0.0
    part = np.partition(positive, max(lo - zeros, 0))
    below = 0.0 if lo < zeros else float(part[lo - zeros])
    above = float(part[hi - zeros]) if hi == lo else float(part[max(lo - zeros, 0) + (lo >= zeros):].min())
    return (below + above) / 2.0


def _smoothing_gain(sigma: float, ksize: int) -> float:
    """Noise sigma after the Gaussian smoothing / before, for white noise: the kernel's L2 norm."""
    if sigma <= 0:
        return 1.0
    g = cv2.getGaussianKernel(ksize, sigma).ravel()
    return float(np.sum(g**2))  # separable 2-D kernel: sqrt(sum_ij (g_i g_j)^2) = sum_i g_i^2


def find_foreground(image: np.ndarray, *, smooth_sigma: float = 1.0, ksize: int = 7, h_rel: float = 0.002,
                    noise_k: float = 5.0, mask_fraction: float = 0.2, where: str = "segment",
                    intensity: np.ndarray | None = None, real_noise_k: float | None = None) -> Foreground | None:
    """The foreground stage of the module docstring (steps 1-5). Returns None (with a
    SegmentationWarning) when the image has no maxima: all dark, constant, or noise only.

    image : (H, W, C) float. smooth_sigma / ksize : Gaussian smoothing of the intensity (pixels;
    sigma 0 disables it). h_rel : H-maxima height as a fraction of the dynamic range (max - b).
    noise_k : minimum height in units of the noise sigma_n. mask_fraction : spot mask level as a
    fraction of each spot's height above the background, 0..1. intensity : (H, W) float64
    ``slrecon.preprocess.channel_sum(image)`` when the caller has it (not recomputed; a copy is clipped).
    real_noise_k : also make h >= this many sigma of the smoothed intensity's own noise, for
    spatially correlated noise (a demosaiced image) that the neighbour differences miss: noise_k is
    raised to real_noise_k x sigma_real / sigma_clipped, sigma_real = 1.4826 MAD of the smoothed
    clipped intensity over the subsample, sigma_clipped the white-noise estimate of the clipped
    intensity (slrecon.decode's module docstring). None: off.
    """
    image = check_image(image)
    if not 0 <= mask_fraction < 1:
        raise ValueError(f"{where}: mask_fraction must be in [0, 1), got {mask_fraction}")
    if not h_rel > 0 or not noise_k >= 0:
        raise ValueError(f"{where}: need h_rel > 0 and noise_k >= 0, got {h_rel}, {noise_k}")
    img = np.ascontiguousarray(image, dtype=np.float32)
    height, width = img.shape[:2]
    if intensity is not None and intensity.shape != (height, width):
        raise ValueError(f"{where}: intensity has shape {intensity.shape}, the image {image.shape}")
    s_raw = channel_sum(img) if intensity is None else np.asarray(intensity, dtype=np.float64)
    if not np.isfinite(s_raw).all():  # a NaN/inf in any channel makes the sum non-finite: cheap test
        img = finite_image(img, where=where)
        s_raw = channel_sum(img)
    step = max(1, int(np.sqrt(s_raw.size / 65536)))  # a ~64k-pixel subsample is plenty for medians
    gain = _smoothing_gain(smooth_sigma, ksize)
    noise, noise_clipped = (x * gain for x in _noise_sigmas(s_raw, step))  # of s, and of s clipped at 0
    s_full = np.maximum(s_raw, 0.0)  # a new array: the caller's intensity is not modified
    s_sm = blur(s_full, smooth_sigma, ksize) if smooth_sigma > 0 else s_full.copy()
    sub = s_sm[::step, ::step].flatten()  # a copy: reordered by the median in place (order does not matter)
    background = float(row_medians(sub, overwrite=True))
    if real_noise_k is not None:
        real = 1.4826 * float(row_medians(np.abs(sub - background), overwrite=True))
        if noise_clipped > 0 and np.isfinite(real):
            noise_k = max(noise_k, real_noise_k * real / noise_clipped)
    top = float(s_sm.max())
    precision = 1e-6 * abs(top)  # ~16 float32 ulps: smoothing rounding is not a maximum
    h = max(h_rel * (top - background), noise_k * noise, precision)
    if not top - background > precision or not np.isfinite(h):
        _warn(f"{where}: no spots: the image is constant (all dark or saturated)")
        return None
    if background > BRIGHT_BACKGROUND_FRACTION * top:
        _warn(f"{where}: no spots: the image is flat and bright (median {background:.3g} > "
              f"{BRIGHT_BACKGROUND_FRACTION:g} x the brightest pixel, {top:.3g}): saturated or white-lit, "
              f"not structured light on a dark background")
        return None
    floor = background + 0.5 * h
    # Regions above the floor are independent (any path between two of them dips to the floor), and
    # one can hold an H-maximum only if it rises >= h above the floor: keep those, clamp the rest
    # (isolated noise blips) to the floor, and work in the box around the kept ones.
    above = regions_rising_to(s_sm, floor, floor + h)  # 8-connected (compiled flood fill)
    rows, cols = np.flatnonzero(above.any(axis=1)), np.flatnonzero(above.any(axis=0))
    if rows.size == 0:
        _warn(f"{where}: no spots: nothing rises h = {h:.3g} above the floor {floor:.3g}")
        return None
    # The box (+1 px so that its edge is floor-level background) starts on even rows/columns so
    # that ncut's 2 x 2 blocks align with the full image.
    r0, r1 = max(rows[0] - 1, 0) // 2 * 2, min(rows[-1] + 2, height)
    c0, c1 = max(cols[0] - 1, 0) // 2 * 2, min(cols[-1] + 2, width)
    s_c = np.where(above[r0:r1, c0:c1], s_sm[r0:r1, c0:c1], floor)
    peaks = _h_maxima(s_c, h, floor)
    markers, k = ndi.label(peaks, structure=_CONN8)
    if k == 0:
        _warn(f"{where}: no spots: no regional maximum rises h = {h:.3g} above its surroundings")
        return None
    markers = markers.astype(np.int32, copy=False)
    # Each marker: its plateau's centroid, and the plateau pixel nearest to it (a pixel in the marker).
    pix = np.flatnonzero(peaks)  # the labelled pixels (a bool scan: faster than of the int32 labels)
    lab = markers.ravel()[pix] - 1
    pr, pc = np.divmod(pix, markers.shape[1])
    count = np.bincount(lab, minlength=k)
    maxima_rc = np.stack([np.bincount(lab, pr, k) / count, np.bincount(lab, pc, k) / count], axis=1)
    order = np.lexsort(((pr - maxima_rc[lab, 0]) ** 2 + (pc - maxima_rc[lab, 1]) ** 2, lab))
    first = order[np.searchsorted(lab[order], np.arange(k))]
    marker_rc = np.stack([pr[first], pc[first]], axis=1).astype(np.int64)
    basins = watershed_4(s_c, markers, floor)  # of -s_c, within s_c > floor
    peak = s_c[marker_rc[:, 0], marker_rc[:, 1]]  # a plateau's pixels are equal (to rounding)
    level = np.concatenate([[np.inf], background + mask_fraction * (peak - background)])
    centroid_level = background + max(CENTROID_FRACTION, mask_fraction) * (peak - background)
    # pixels above their basin's level, in 8-connected pieces that hold a marker (compiled)
    mask = spot_mask(s_c, basins, np.ascontiguousarray(level[1:]), np.ascontiguousarray(marker_rc, dtype=np.int64))
    return Foreground(crop=(int(r0), int(r1), int(c0), int(c1)), image=img[r0:r1, c0:c1], s=s_full[r0:r1, c0:c1],
                      s_smooth=s_c, markers=markers, marker_rc=marker_rc, maxima_rc=maxima_rc, basins=basins,
                      mask=mask, level=level[1:], centroid_level=centroid_level, background=background, h=h,
                      floor=floor, noise_k=float(noise_k))


def _empty(image: np.ndarray, method: str, n_maxima: int = 0) -> Segmentation:
    n_ch = image.shape[2] if isinstance(image, np.ndarray) and image.ndim == 3 else 0
    return Segmentation(labels=np.zeros(image.shape[:2], dtype=np.int32), centroids_px=np.zeros((0, 2)),
                        area_px=np.zeros(0, dtype=np.int64), colour=np.zeros((0, n_ch)), n_maxima=n_maxima,
                        intensity=np.zeros(0), maxima_px=np.zeros((0, 2)), method=method,
                        channel_sums=np.zeros((0, n_ch)))


def _finalise(fg: Foreground, labels_crop: np.ndarray, full_shape: tuple[int, int], method: str) -> Segmentation:
    """Compact the labels (keeping marker order), measure each spot, paste into the full frame."""
    k = fg.n_maxima
    r0, r1, c0, c1 = fg.crop
    # Centroid weights: the un-smoothed intensity above the spot's half maximum (CENTROID_FRACTION).
    # They fall to 0 inside the mask, so neither the mask's pixel staircase nor where two methods cut
    # between touching spots moves the centroid, and neighbours' halos (subsurface light) and a
    # background pedestal do not pull it off the beam's centre. A cluster with no pixel above its
    # level (on another spot's flank) takes the plain mean. (Compiled: one pass over the crop.)
    count, intensity, weighted, plain, colour_sum = segment_measures(
        np.ascontiguousarray(labels_crop, dtype=np.int32), fg.s, np.ascontiguousarray(fg.centroid_level, np.float64),
        fg.image, k)
    present = count > 0  # marker order kept, empty clusters dropped
    n = int(present.sum())
    new_id = np.zeros(k + 1, dtype=np.int32)
    new_id[1:][present] = np.arange(1, n + 1, dtype=np.int32)
    count, intensity, weighted, plain, colour_sum = (x[present] for x in (count, intensity, weighted, plain,
                                                                           colour_sum))
    flat = weighted[:, 0] <= 0
    total = np.where(flat, count, weighted[:, 0])
    u = np.where(flat, plain[:, 0], weighted[:, 1]) / total + c0
    v = np.where(flat, plain[:, 1], weighted[:, 2]) / total + r0
    area = count.astype(np.int64)
    labels = np.zeros(full_shape, dtype=np.int32)
    labels[r0:r1, c0:c1] = labels_crop if n == k else np.take(new_id, labels_crop)  # (n == k: ids unchanged)
    maxima_px = fg.maxima_rc[:, ::-1] + np.array([c0, r0], dtype=np.float64)
    big = area > max(_MAX_SPOT_FRACTION * full_shape[0] * full_shape[1], _MAX_SPOT_PX)
    if big.any():
        _warn(f"{method}: {int(big.sum())} spot(s) larger than {100 * _MAX_SPOT_FRACTION:g} % of the image and "
              f"{_MAX_SPOT_PX} px (largest {int(area.max())} px): saturation or a bright background, not SL spots?")
    return Segmentation(labels=labels, centroids_px=np.stack([u, v], axis=1), area_px=area,
                        colour=colour_vectors(colour_sum), n_maxima=k, intensity=intensity, maxima_px=maxima_px,
                        method=method, noise_k=fg.noise_k, channel_sums=colour_sum, box=fg.crop)


# --- the normalized cut ---------------------------------------------------------------------------

def similarity_graph(colours: np.ndarray, mask: np.ndarray, *, r: float = 3.0, eps1: float = 0.2,
                     eps2: float = 5.0) -> tuple[sp.csr_matrix, np.ndarray]:
    """The similarity matrix W of eq. 2 over the pixels of ``mask``.

    colours : (h, w, C) colour vectors (any length; the angle is scale invariant). mask : (h, w) bool.
    w_ij = exp(-theta_ij^2 / eps1^2) exp(-|X_i - X_j|^2 / eps2^2) if |X_i - X_j| < r, else 0, with
    theta_ij the spectral angle (radians) and X the pixel coordinates (pixels of this grid). The
    diagonal is eq. 2 at i = j, i.e. 1. Returns (W (n, n) symmetric CSR float64, nodes (n,) the
    flat indices into the (h, w) grid of the n mask pixels, in raster order = W's row order).
    """
    h, w = mask.shape
    nodes = np.flatnonzero(mask)
    n = nodes.size
    index = np.full(h * w, -1, dtype=np.int64)
    index[nodes] = np.arange(n)
    rows, cols = np.divmod(nodes, w)
    vec = colour_vectors(colours.reshape(h * w, -1)[nodes].astype(np.float64))
    black = ~np.any(vec != 0, axis=1)
    reach = int(np.ceil(r)) - 1 if float(r).is_integer() else int(np.floor(r))
    ii, jj, vals = [np.arange(n)], [np.arange(n)], [np.ones(n)]
    for dy in range(reach + 1):
        for dx in range(-reach, reach + 1):
            d2 = dy * dy + dx * dx
            if not (dy > 0 or dx > 0) or d2 >= r * r:
                continue  # one half of the neighbourhood; the other half is the transpose
            rr, cc = rows + dy, cols + dx
            inside = (rr < h) & (cc >= 0) & (cc < w)
            src = np.flatnonzero(inside)
            dst = index[rr[inside] * w + cc[inside]]
            ok = dst >= 0
            src, dst = src[ok], dst[ok]
            a, b = vec[src], vec[dst]  # unit vectors: eq. 1 as preprocess.spectral_angle computes it
            theta = 2.0 * np.arctan2(np.linalg.norm(a - b, axis=1), np.linalg.norm(a + b, axis=1))
            theta[black[src] | black[dst]] = np.pi / 2
            weight = np.exp(-theta**2 / eps1**2) * np.exp(-d2 / eps2**2)
            ii += [src, dst]
            jj += [dst, src]
            vals += [weight, weight]
    W = sp.csr_matrix((np.concatenate(vals), (np.concatenate(ii), np.concatenate(jj))), shape=(n, n))
    return W, nodes


def _normalised_laplacian(W: sp.spmatrix) -> sp.csr_matrix:
    """L = D^-1/2 (D - W) D^-1/2 = I - D^-1/2 W D^-1/2 (eq. 3's matrix), D = diag(row sums of W)."""
    d = np.asarray(W.sum(axis=1)).ravel()
    inv = sp.diags(1.0 / np.sqrt(d))
    return (sp.identity(W.shape[0], format="csr") - inv @ W @ inv).tocsr()


def _factor(L: sp.csr_matrix, sigma: float):
    """SuperLU factors of L - sigma I (symmetric ordering, diagonal pivots: an LDL^T in LU form)."""
    shifted = (L - sigma * sp.identity(L.shape[0], format="csr")).tocsc()
    return splu(shifted, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


def _count_below(L: sp.csr_matrix, tau: float) -> int | None:
    """How many eigenvalues of the symmetric L lie below tau: by Sylvester's law of inertia, the
    negative pivots of L - tau I = P^T L' D L'^T P (SuperLU's U diagonal is D when no row was swapped).
    None when the factorisation fails (tau an eigenvalue to rounding) or swapped rows."""
    try:
        lu = _factor(L, tau)
    except RuntimeError:
        return None
    if not np.array_equal(lu.perm_r, lu.perm_c):
        return None
    return int(np.count_nonzero(lu.U.diagonal() < 0))


def _ritz_pairs(L: sp.csr_matrix, y: np.ndarray, scale: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Ritz pairs of L in span(y) (n, m): (values (m,) ascending, vectors (n, m) orthonormal).
    With ``scale`` (m,), y's columns times scale are nearly orthonormal and the pairs come from the
    generalised problem (Y^T L Y) c = theta (Y^T Y) c; without it (a random block, far from
    orthogonal), or when Y^T Y is not positive definite to rounding, y is orthonormalised by QR first."""
    if scale is not None:
        y = y * scale[None, :]
        try:
            vals, c = scipy.linalg.eigh(y.T @ (L @ y), y.T @ y)
            return vals, y @ c
        except np.linalg.LinAlgError:
            pass
    y, _ = np.linalg.qr(y)
    vals, c = np.linalg.eigh(y.T @ (L @ y))
    return vals, y @ c


def _subspace_eigh(L: sp.csr_matrix, k: int, start: np.ndarray, *, tol: float = 1e-8,
                   max_iter: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """k smallest eigenpairs of a large sparse PSD L: shift-invert block subspace iteration + Rayleigh-Ritz.

    Each step solves (L - sigma I) Y = Q for the block Q of m Ritz vectors (SuperLU, factorised once
    per shift), scales each column of Y by its Ritz value's distance to sigma (then Y ~ Q: nearly
    orthonormal) and takes the Ritz pairs of L in span Y (``_ritz_pairs``). It stops when every one
    of the k wanted Ritz pairs has |L x - theta x| < tol. ``start`` (n, m >= k): the initial block
    (m - k extra columns speed up convergence at the k-th eigenvalue).

    Shift. sigma starts at -1e-6 (L + 1e-6 I is positive definite); once theta_k has settled (changed
    by < ``_SHIFT_SETTLED`` in a step) it moves to theta_k / 2, the middle of the wanted range
    [0, lambda_k], where the slowest wanted vector converges at (lambda_k / 2) / (lambda_{m+1} - lambda_k / 2)
    per step instead of lambda_k / lambda_{m+1} (measured: 12 -> 9 steps on a 9311-node bowel block,
    30 -> 18 on a 4413-node heart block). A shift inside the spectrum converges to the m eigenvalues
    nearest it, which are the m smallest only if lambda_{m+1} > 2 sigma; so it moves only if
    Sylvester's law of inertia (``_count_below``) finds at most m eigenvalues below 3 sigma
    (= 1.5 theta_k: then the m nearest are the m smallest, and the rate is <= 1/2). One try.
    """
    n, m = start.shape
    sigma = -1e-6
    lu = _factor(L, sigma)
    vals, q = None, start
    residual, tried, previous = np.inf, False, np.inf
    for _ in range(max_iter):
        vals, q = _ritz_pairs(L, lu.solve(q), None if vals is None else vals - sigma)
        residual = float(np.linalg.norm(L @ q[:, :k] - q[:, :k] * vals[:k], axis=0).max())
        if residual < tol:
            break
        settled = abs(previous - vals[k - 1]) < _SHIFT_SETTLED * vals[k - 1]
        previous = vals[k - 1]
        if settled and not tried and 0.5 * vals[k - 1] > 1e-6:
            tried = True
            below = _count_below(L, 1.5 * vals[k - 1])
            if below is not None and below <= m:
                try:
                    lu, sigma = _factor(L, 0.5 * vals[k - 1]), 0.5 * vals[k - 1]
                except RuntimeError:  # the shift is an eigenvalue to rounding: stay where it was
                    pass
    else:
        warnings.warn(f"laplacian_eigenvectors: subspace iteration stopped at residual {residual:.2g} "
                      f"(> {tol:g}) for a block of {n} nodes", SegmentationWarning, stacklevel=4)
    return vals[:k], q[:, :k]


def _smallest_eigh(L: sp.csr_matrix, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k smallest eigenpairs (ascending) of one connected block L of the normalised Laplacian.

    Up to _EIGH_DENSE_MAX nodes, or k >= n / _EIGH_DENSE_K_RATIO: dense LAPACK. Larger: ``_subspace_eigh``
    from a random block of k + max(16, k / 2) columns (fixed seed: deterministic). (Measured: a 690-node
    block with k = 104 took the subspace iteration 140+ steps and minutes; dense eigh 0.25 s.)
    """
    n = L.shape[0]
    k = min(k, n)
    if n <= _EIGH_DENSE_MAX or _EIGH_DENSE_K_RATIO * k >= n:
        return scipy.linalg.eigh(L.toarray(), subset_by_index=[0, k - 1])
    start = np.random.default_rng(0).standard_normal((n, min(n, k + max(16, k // 2))))
    return _subspace_eigh(L, k, start)


def laplacian_eigenvectors(W: sp.spmatrix, k: int, *, seeds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The k eigenvectors of D^-1/2 (D - W) D^-1/2 (eq. 3) with the k SMALLEST eigenvalues.

    The paper asks for the K eigenvectors with the largest eigenvalues of the normalised
    *similarity* D^-1/2 W D^-1/2 (Ng, Jordan & Weiss); eq. 3 writes the normalised Laplacian
    I - D^-1/2 W D^-1/2, which has the same eigenvectors with eigenvalues 1 - mu, so in the form of
    eq. 3 the wanted ones are the smallest (0 for each connected component of the graph).

    Solver. The graph's connected components are found first (``scipy.sparse.csgraph``) and each
    block is solved alone; the k smallest eigenvalues over all blocks are kept. A block all of whose
    computed pairs are kept may have more below the k-th: Sylvester's law of inertia counts its
    eigenvalues below the k-th (``_count_below``, one factorisation) and the block is solved again
    for that many + 1 only when the count exceeds what it has (a quarter more when the count fails),
    until the selection is provably complete. This is the exact eigen-decomposition of the
    block-diagonal matrix. Blocks of up to 1500 nodes (one spot is ~100 at half size), or with
    k >= nodes / 16, use dense LAPACK; larger ones a shift-invert block subspace iteration with Rayleigh-Ritz
    (``_subspace_eigh``). Not ``scipy.sparse.linalg.eigsh``: eigenvalue 0 has multiplicity ~127
    (one per isolated spot) and touching spots of different colour give clusters of eigenvalues
    ~1e-12..1e-9 (eq. 2's colour term nearly disconnects them), which ARPACK resolves badly
    (measured on 127 touching spots, 2775 nodes, one core: no convergence for k = 2; 3.6 s for
    k = 128, against 0.6 s here). Any orthonormal basis of a (near-)degenerate eigenspace is as good as another for
    the k-means that follows (distances between rows are invariant under rotations of the basis).
    Ties at the k-th eigenvalue are broken by component order.

    W : (n, n) symmetric non-negative with positive row sums. seeds : optional node indices (the
    maxima); a block is first asked for (its seeds + 1) eigenpairs.
    Returns (eigenvalues (k,) ascending, eigenvectors (n, k) orthonormal columns, zero outside
    their component).
    """
    n = W.shape[0]
    k = min(int(k), n)
    if k < 1:
        return np.zeros(0), np.zeros((n, 0))
    d = np.asarray(W.sum(axis=1)).ravel()
    n_comp, comp = connected_components(W, directed=False)
    if k == n_comp:  # exactly the null space: D^1/2 1 on each component, in closed form
        vecs = np.zeros((n, k))
        vecs[np.arange(n), comp] = np.sqrt(d)
        return np.zeros(k), vecs / np.linalg.norm(vecs, axis=0)
    L = _normalised_laplacian(W)
    order = np.argsort(comp, kind="stable")
    members = np.split(order, np.cumsum(np.bincount(comp, minlength=n_comp))[:-1])
    blocks = [L[m][:, m] for m in members]
    per_block = np.bincount(comp[np.asarray(seeds, dtype=np.int64)], minlength=n_comp) if seeds is not None \
        else np.ones(n_comp, dtype=np.int64)
    solved = [_smallest_eigh(b, min(len(m), q + 1)) for b, m, q in zip(blocks, members, per_block, strict=True)]
    complete = np.zeros(n_comp, dtype=bool)  # blocks known to have no further eigenvalue below the k-th
    while True:
        vals = np.concatenate([v for v, _ in solved])
        owner = np.concatenate([np.full(len(v), c) for c, (v, _) in enumerate(solved)])
        chosen = np.argsort(vals, kind="stable")[:k]
        used = np.bincount(owner[chosen], minlength=n_comp)
        short = [c for c in range(n_comp) if used[c] == len(solved[c][0]) and len(solved[c][0]) < len(members[c])
                 and not complete[c]]
        if not short:
            break
        kth = float(vals[chosen].max())
        for c in short:  # this block's next eigenvalue might still beat the k-th: count, ask for more
            have = len(solved[c][0])
            below = _count_below(blocks[c], kth)
            if below is not None and below <= have:
                complete[c] = True  # (the k-th only falls as more pairs come in: it stays complete)
                continue
            # without a count: a quarter more, not double (a 4413-node heart block: 46 -> 93 pairs
            # took 3.7 s, 46 -> 57 1.0 s)
            want = have + max(4, have // 4) if below is None else below + 1
            solved[c] = _smallest_eigh(blocks[c], min(want, len(members[c])))
    out_vals = np.empty(k)
    out_vecs = np.zeros((n, k))
    position = np.concatenate([np.arange(len(v)) for v, _ in solved])
    for col, j in enumerate(chosen[np.argsort(vals[chosen], kind="stable")]):
        c, p = owner[j], position[j]
        out_vals[col] = solved[c][0][p]
        out_vecs[members[c], col] = solved[c][1][:, p]
    return out_vals, out_vecs


def kmeans_rows(A: np.ndarray, seeds: np.ndarray, *, max_iter: int = 100) -> np.ndarray:
    """Lloyd's k-means of the rows of A (n, d) from the initial centres ``seeds`` (K, d).

    Deterministic (no random initialisation: the decoder seeds one centre per regional maximum).
    Iterates until no assignment changes (or ``max_iter``); a centre that loses all its rows keeps
    its position. Returns (n,) int64 cluster index 0..K-1. Ties: first to the lower index; after
    that a row moves only to a centre closer by more than the rounding of the distances
    (1e-12 (1 + max |a|^2) in squared distance). Without that rule two coincident centres (two
    maxima with equal embedding rows) trade their tied rows back and forth on rounding and the
    iteration never ends (measured on a bowel frame: 100 iterations at a constant objective,
    against 15 to converge).

    Lloyd's iterations (with that rule) exactly, with Hamerly's bounds to skip rows: each row keeps an upper bound
    on the distance to its centre and a lower bound on the distance to any other; a row whose
    bounds (less a rounding margin) cannot change its assignment is not recomputed. Distances
    that are computed use Lloyd's formula |a|^2 - 2 a.c + |c|^2. The cut's embedding is block-sparse
    (each eigenvector lives on one graph component), so a mostly-zero A is multiplied as sparse.
    """
    centres = np.array(seeds, dtype=np.float64)
    n, k = A.shape[0], centres.shape[0]
    if n == 0 or k == 0:
        return np.zeros(n, dtype=np.int64)
    a2 = np.einsum("ij,ij->i", A, A)
    if A.size and np.count_nonzero(A) < 0.25 * A.size:
        A = sp.csr_matrix(A)

    def sq_distances(rows):
        sub = A[rows] if rows is not None else A
        c2 = np.einsum("ij,ij->i", centres, centres)
        d2 = np.asarray(sub @ centres.T)  # (rows, K), then in place: the embedding-sized temporaries
        d2 *= -2.0                        # are the k-means' largest allocations
        d2 += (a2[rows] if rows is not None else a2)[:, None]
        d2 += c2[None, :]
        return d2

    def update(assign):
        counts = np.bincount(assign, minlength=k)
        sums = sp.csr_matrix((np.ones(n), (assign, np.arange(n))), shape=(k, n)) @ A
        sums = sums.toarray() if sp.issparse(sums) else sums
        filled = counts > 0
        centres[filled] = sums[filled] / counts[filled, None]

    tie = 1e-12 * (1.0 + float(a2.max()))  # >> the rounding of the squared-distance formula

    def nearest_two(d2, current=None):
        """(assigned centre: the nearest, or ``current`` unless another is closer by more than
        ``tie``; distance to it; distance to the nearest other centre, inf with one centre)."""
        rows = np.arange(len(d2))
        near = np.argmin(d2, axis=1)
        if current is not None:
            near = np.where(d2[rows, near] > d2[rows, current] - tie, current, near)
        mine = d2[rows, near]
        if k > 1:
            part = np.partition(d2, 1, axis=1)
            other = np.where(mine <= part[:, 0], part[:, 1], part[:, 0])  # (a tied other centre: = part[:, 0])
        else:
            other = np.full(len(d2), np.inf)
        return near, np.sqrt(np.maximum(mine, 0.0)), np.sqrt(np.maximum(other, 0.0))

    assign, upper, lower = nearest_two(sq_distances(None))
    margin = 1e-7 * (1.0 + np.sqrt(a2.max()))  # >> the rounding of the distance formula
    for _ in range(max_iter - 1):
        old = centres.copy()
        update(assign)
        shift = np.linalg.norm(centres - old, axis=1)
        upper += shift[assign]
        lower -= shift.max()
        c2 = np.einsum("ij,ij->i", centres, centres)
        cc = np.sqrt(np.maximum(c2[:, None] - 2.0 * centres @ centres.T + c2[None, :], 0.0))
        np.fill_diagonal(cc, np.inf)
        half = 0.5 * cc.min(axis=1) if k > 1 else np.full(k, np.inf)
        bound = np.maximum(half[assign], lower) - margin
        check = np.flatnonzero(upper > bound)
        if check.size == 0:
            break
        new, upper[check], lower[check] = nearest_two(sq_distances(check), assign[check])
        changed = new != assign[check]
        if not changed.any():
            break
        assign[check] = new
    return assign


def _unit_rows(vecs: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length (zero rows stay zero): ``colour_vectors`` of a finite (n, k)
    embedding, the same values without its full-size masks (the embedding is large: n x K)."""
    norm = np.linalg.norm(vecs, axis=1, keepdims=True)
    norm[norm == 0] = 1.0
    return vecs / norm


def _small_grid(fg: Foreground, *, smooth_sigma: float, ksize: int) -> tuple[np.ndarray, np.ndarray]:
    """Step 1 of the paper: the smoothed colour image and the mask at scale 0.5 (2 x 2 blocks).

    Colours: the crop's channels smoothed (the paper's pre-processing), then averaged over 2 x 2
    blocks (= cv2.resize by 0.5 with INTER_AREA). Mask: a block is in when any of its 4 pixels is,
    so every full-resolution mask pixel has a block to take its label from.
    """
    img = blur(fg.image, smooth_sigma, ksize) if smooth_sigma > 0 else fg.image
    h, w = fg.mask.shape
    ph, pw = h + h % 2, w + w % 2
    pad = np.zeros((ph, pw, img.shape[2]))
    pad[:h, :w] = img
    # 2 x 2 block means by strided sums (equal to reshape-and-mean, bit for bit, 15x faster)
    small = (pad[0::2, 0::2] + pad[0::2, 1::2] + pad[1::2, 0::2] + pad[1::2, 1::2]) / 4.0
    mask = np.zeros((ph, pw), dtype=bool)
    mask[:h, :w] = fg.mask
    return colour_vectors(small), mask[0::2, 0::2] | mask[0::2, 1::2] | mask[1::2, 0::2] | mask[1::2, 1::2]


def _ncut_labels(fg: Foreground, *, per_component: bool, smooth_sigma: float, ksize: int, r: float, eps1: float,
                 eps2: float) -> np.ndarray | None:
    """Crop labels (h, w) from the normalized cut; None if the graph is too large (caller falls back)."""
    colours, mask_small = _small_grid(fg, smooth_sigma=smooth_sigma, ksize=ksize)
    W, nodes = similarity_graph(colours, mask_small, r=r, eps1=eps1, eps2=eps2)
    ws = mask_small.shape[1]
    node_of = np.full(mask_small.size, -1, dtype=np.int64)
    node_of[nodes] = np.arange(nodes.size)
    seed_node = node_of[(fg.marker_rc[:, 0] // 2) * ws + fg.marker_rc[:, 1] // 2]  # (K,), all >= 0
    k_all = fg.n_maxima
    cluster = np.full(nodes.size, -1, dtype=np.int64)  # marker index 0..K-1 of each node
    n_comp, comp = connected_components(W, directed=False)
    biggest = np.bincount(comp).max()
    if not per_component:
        if nodes.size * k_all * 8 > _MAX_EMBEDDING_BYTES or (k_all > n_comp and biggest > _MAX_BLOCK_NODES):
            return None
        _, vecs = laplacian_eigenvectors(W, k_all, seeds=seed_node)
        A = _unit_rows(vecs)  # step 4: rows normalised to unit length
        cluster = kmeans_rows(A, A[seed_node])
    else:
        seeds_of = [[] for _ in range(n_comp)]
        for m, node in enumerate(seed_node):
            seeds_of[comp[node]].append(m)
        for c in range(n_comp):
            members = np.flatnonzero(comp == c)
            mk = np.array(seeds_of[c], dtype=np.int64)
            if len(mk) == 1:
                cluster[members] = mk[0]
                continue
            if members.size * len(mk) * 8 > _MAX_EMBEDDING_BYTES or members.size > _MAX_BLOCK_NODES:
                return None
            pos = np.searchsorted(members, seed_node[mk])
            _, vecs = laplacian_eigenvectors(W[members][:, members], len(mk), seeds=pos)
            A = _unit_rows(vecs)  # rows in the order of ``members``
            cluster[members] = mk[kmeans_rows(A, A[pos])]
    # Labels back at full resolution: each mask pixel takes the label of its 2 x 2 block.
    h, w = fg.mask.shape
    label_small = np.zeros(mask_small.size, dtype=np.int32)
    label_small[nodes] = cluster + 1
    label_small = label_small.reshape(mask_small.shape)
    rr, cc = np.nonzero(fg.mask)
    labels = np.zeros((h, w), dtype=np.int32)
    labels[rr, cc] = label_small[rr // 2, cc // 2]
    return labels


_COMMON_DOC = """
    image : (H, W, C) float32 (or other float) linear image, channels in band order; NaN/inf are
        replaced by 0 with a warning. Pre-processing (specular removal) is the caller's choice
        (``slrecon.preprocess.remove_specular``); smoothing is done here.
    smooth_sigma, ksize : the paper's Gaussian pre-filter (sigma 1 px, 7 x 7), for the intensity
        and, in the normalized cut, the colour vectors. h_rel, noise_k, mask_fraction : the
        foreground stage (module docstring). intensity : (H, W) float64 channel sum of the image
        (``slrecon.preprocess.channel_sum``) when the caller has it: not recomputed. real_noise_k :
        h also >= that many sigma of correlated noise (``find_foreground``; None: off).
    Returns a Segmentation; an empty one (with a SegmentationWarning) when there are no maxima.
    Raises ValueError for a non-float or non-(H, W, C) image.
"""


def segment_watershed(image: np.ndarray, *, smooth_sigma: float = 1.0, ksize: int = 7, h_rel: float = 0.002,
                      noise_k: float = 5.0, mask_fraction: float = 0.2, intensity: np.ndarray | None = None,
                      real_noise_k: float | None = None) -> Segmentation:
    fg = find_foreground(image, smooth_sigma=smooth_sigma, ksize=ksize, h_rel=h_rel, noise_k=noise_k,
                         mask_fraction=mask_fraction, where="watershed", intensity=intensity,
                         real_noise_k=real_noise_k)
    if fg is None:
        return _empty(image, "watershed")
    return _finalise(fg, fg.basins, image.shape[:2], "watershed")


segment_watershed.__doc__ = """Fast mode: marker-controlled watershed of the smoothed intensity, limited to the mask.

    The markers are the regional maxima; each spot is its marker's watershed basin (of -s) within
    the mask (foreground steps 4-5). Touching spots are split along the intensity valley between
    them, without using colour.
""" + _COMMON_DOC


def _segment_ncut(image, *, per_component, method, smooth_sigma, ksize, h_rel, noise_k, mask_fraction, r, eps1,
                  eps2, intensity, real_noise_k) -> Segmentation:
    fg = find_foreground(image, smooth_sigma=smooth_sigma, ksize=ksize, h_rel=h_rel, noise_k=noise_k,
                         mask_fraction=mask_fraction, where=method, intensity=intensity, real_noise_k=real_noise_k)
    if fg is None:
        return _empty(image, method)
    if not (r > 0 and eps1 > 0 and eps2 > 0):
        raise ValueError(f"{method}: r, eps1 and eps2 must be > 0, got {r}, {eps1}, {eps2}")
    labels = _ncut_labels(fg, per_component=per_component, smooth_sigma=smooth_sigma, ksize=ksize, r=r, eps1=eps1,
                          eps2=eps2)
    if labels is None:
        _warn(f"{method}: the graph is too large for the normalized cut ({int(fg.mask.sum())} mask pixels, "
              f"{fg.n_maxima} maxima); returned the watershed segmentation instead")
        labels = fg.basins
    result = _finalise(fg, labels, image.shape[:2], method)
    if result.n_spots < fg.n_maxima:
        _warn(f"{method}: {fg.n_maxima - result.n_spots} of {fg.n_maxima} clusters came out empty "
              f"(spots merged)")
    return result


def segment_ncut(image: np.ndarray, *, smooth_sigma: float = 1.0, ksize: int = 7, h_rel: float = 0.002,
                 noise_k: float = 5.0, mask_fraction: float = 0.2, r: float = 3.0, eps1: float = 0.2,
                 eps2: float = 5.0, intensity: np.ndarray | None = None,
                 real_noise_k: float | None = None) -> Segmentation:
    return _segment_ncut(image, per_component=False, method="ncut", smooth_sigma=smooth_sigma, ksize=ksize,
                         h_rel=h_rel, noise_k=noise_k, mask_fraction=mask_fraction, r=r, eps1=eps1, eps2=eps2,
                         intensity=intensity, real_noise_k=real_noise_k)


segment_ncut.__doc__ = """The paper's normalized-cut spot segmentation (Section 2.4, steps 1-5).

    1. The smoothed image and the mask at scale 0.5 (2 x 2 block averages; a block is in the mask
       when any of its pixels is).
    2. W of eq. 2 over the mask blocks (``similarity_graph``): r = 3, eps1 = 0.2 (theta in radians),
       eps2 = 5, distances in pixels of the half-size grid.
    3. The K eigenvectors of D^-1/2 (D - W) D^-1/2 with the K smallest eigenvalues
       (``laplacian_eigenvectors``, which explains why smallest, not the paper's "largest"),
       K = the number of regional maxima.
    4. Stacked in columns, rows normalised to unit length.
    5. k-means of the rows (``kmeans_rows``) seeded with the rows of the K maxima (deterministic);
       cluster k becomes spot k. Each full-resolution mask pixel takes its block's label.
    Clusters that come out empty (two maxima in one cluster) drop out, with a warning. When the
    embedding would exceed 512 MiB, or a connected region of over 40000 half-size pixels (a
    sixth of a 1024 x 768 frame: a saturated or flooded image) needs an eigen-decomposition, the
    watershed result is returned, with a warning.
""" + _COMMON_DOC + """    r, eps1, eps2 : eq. 2's neighbourhood radius (pixels of the half-size grid), colour and
        distance scales.
"""


def segment_ncut_components(image: np.ndarray, *, smooth_sigma: float = 1.0, ksize: int = 7, h_rel: float = 0.002,
                            noise_k: float = 5.0, mask_fraction: float = 0.2, r: float = 3.0, eps1: float = 0.2,
                            eps2: float = 5.0, intensity: np.ndarray | None = None,
                            real_noise_k: float | None = None) -> Segmentation:
    return _segment_ncut(image, per_component=True, method="ncut_components", smooth_sigma=smooth_sigma,
                         ksize=ksize, h_rel=h_rel, noise_k=noise_k, mask_fraction=mask_fraction, r=r, eps1=eps1,
                         eps2=eps2, intensity=intensity, real_noise_k=real_noise_k)


segment_ncut_components.__doc__ = """The normalized cut of ``segment_ncut`` on each connected component separately.

    Components of the similarity graph (= the half-size mask's components, with eq. 2's radius r as
    adjacency) with one maximum are one spot directly; a component with K_c > 1 maxima is cut into
    K_c clusters by steps 3-5 on its own graph. The global cut chooses its K eigenvectors over the
    whole graph, which can give one component fewer clusters than it has maxima (and another
    more); here each component gets exactly K_c, and the cost is small blocks instead of one
    (n x K) embedding.
""" + _COMMON_DOC + """    r, eps1, eps2 : as segment_ncut.
"""


#: name -> segment function, all with the signature fn(image, *, smooth_sigma, ksize, h_rel, noise_k,
#: mask_fraction[, r, eps1, eps2]) -> Segmentation.
SEGMENT_METHODS: dict[str, Callable[..., Segmentation]] = {
    "ncut": segment_ncut,
    "ncut_components": segment_ncut_components,
    "watershed": segment_watershed,
}


def segment(image: np.ndarray, *, method: str = "ncut", **options) -> Segmentation:
    """``SEGMENT_METHODS[method](image, **options)``; a ValueError lists the methods if unknown."""
    try:
        fn = SEGMENT_METHODS[method]
    except KeyError:
        raise ValueError(f"segment: unknown method {method!r}: expected one of {', '.join(SEGMENT_METHODS)}") from None
    return fn(image, **options)
