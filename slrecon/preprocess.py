"""Pre-processing of SL images and the colour representation (paper Sections 2.2 and 2.4).

Paper, Section 2.4: "The specular highlights are removed by taking the following steps in
sequence: high intensity area detection to find the highlights; morphological transformation and
interpolation to replace the intensities of pixels in the highlighted areas with those in the
surrounding areas; Gaussian filtering (sigma = 1, kernel size 7x7) to smooth the images. Finally
the colour vectors of all the pixels are calculated using the pre-processed images."

Beyond the paper, ``spot_halos`` (after segmentation) separates each spot's own light from its
neighbours' halos: on tissue, subsurface scattering spreads every spot's light over its
neighbours' segments, and the decoder takes colours from the spots' own light (slrecon.decode).
A first model of the whole spot profile (cores and tails, fitted jointly to all pixels around the
spots) was dropped: the cores' shapes vary with depth and incidence, their misfit went into the
tails at the lattice distances, and it "corrected" clean frames (8-band plane: 90th-percentile
colour error 0.5 -> 6.3 deg); the kernel fitted to the gaps alone leaves them at 0.5 deg.

Conventions (the whole of ``slrecon``):

* An image is a numpy array of shape (H, W, C), floating point (float32 or float64), linear in
  radiance (any unit: only ratios and relative heights matter), channels in band order.
* Pixel (row j, column i) has its centre at (u, v) = (i, j) (OpenCV convention).
* Functions never modify their inputs; they return new arrays.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from slrecon._preprocess_kernels import (gap_design, gap_pairs, halo_pair_sums, intensity_and_block_means,
                                         segment_channel_sums)

__all__ = ["check_image", "remove_specular", "smooth", "colour_vectors", "spectral_angle", "spot_halos", "SpotHalos",
           "segment_sums", "fit_halos",
           "DEFAULT_WHITE_ANGLE_RAD", "DEFAULT_HIGHLIGHT_PERCENTILE", "HALO_INNER_SPACINGS", "HALO_REACH_SPACINGS"]

#: Highlights must be brighter (channel sum) than this percentile of the image (see remove_specular).
DEFAULT_HIGHLIGHT_PERCENTILE = 99.9
#: ... and at most this spectral angle away from white (the all-ones vector), radians (~14 deg).
DEFAULT_WHITE_ANGLE_RAD = 0.25
_CV2_MAX_CHANNELS = 512  # OpenCV's CV_CN_MAX: filters accept at most this many channels at once


def check_image(image, *, name: str = "image") -> np.ndarray:
    """Validate an (H, W, C) floating-point image and return it as an ndarray (not a copy).

    Raises ValueError naming what was expected: a numpy array with ndim 3, H, W, C >= 1, and a
    real floating dtype (float16/32/64). Integer images are refused rather than guessed at (their
    scale, 8/12/16-bit, is unknown): convert with ``image.astype(np.float32)`` first.
    """
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array of shape (H, W, C), got {type(image).__name__}")
    if image.ndim != 3:
        hint = " (for a single-channel image use image[..., None])" if image.ndim == 2 else ""
        raise ValueError(f"{name}: expected shape (H, W, C) with ndim 3, got shape {image.shape}{hint}")
    if min(image.shape) < 1:
        raise ValueError(f"{name}: expected H, W, C >= 1, got shape {image.shape}")
    if not np.issubdtype(image.dtype, np.floating):
        raise ValueError(f"{name}: expected a floating-point dtype (float32 or float64), got {image.dtype}")
    return image


def channel_sum(image: np.ndarray) -> np.ndarray:
    """(H, W) float64 sum over the channels of an (H, W, C) float image, in the image's precision.

    float32: added in channel order (compiled: slrecon._preprocess_kernels.intensity_and_block_means,
    ~1.2x faster than a BLAS matrix-vector product, itself ~7x faster than ``image.sum(axis=2)``,
    and the same sum on every machine); other dtypes: one BLAS matrix-vector product."""
    if image.dtype == np.float32:
        return intensity_and_block_means(np.ascontiguousarray(image), 0, False, True)[0]
    h, w, c = image.shape
    return (image.reshape(-1, c) @ np.ones(c, dtype=image.dtype)).reshape(h, w).astype(np.float64)


def finite_image(image: np.ndarray, *, where: str, intensity: np.ndarray | None = None) -> np.ndarray:
    """``image`` with NaN/inf replaced by 0 (a copy, with a warning) or ``image`` itself.
    intensity : the image's ``channel_sum`` when the caller has it (tested instead of recomputed)."""
    if image.ndim == 3:  # a NaN/inf makes its pixel's sum one
        if intensity is None:
            intensity = channel_sum(image)
        if np.isfinite(intensity).all():
            return image
    bad = ~np.isfinite(image)
    if bad.any():
        warnings.warn(f"{where}: {int(bad.sum())} non-finite values (NaN/inf) replaced by 0",
                      RuntimeWarning, stacklevel=3)
        image = np.where(bad, 0.0, image).astype(image.dtype, copy=False)
    return image


def fast_percentile(a: np.ndarray, q: float) -> float:
    """``np.percentile(a, q)`` (linear interpolation) of a finite array by one partition at the lower
    rank, the next value being the minimum above it: 5x faster for a frame than np.percentile (whose
    two-rank partition costs as much as five). The interpolation is numpy's own."""
    flat = np.ravel(a)
    n = flat.size
    index = q / 100.0 * (n - 1)
    lo = min(int(np.floor(index)), n - 1)
    part = np.partition(flat, lo)
    above = float(part[lo + 1:].min()) if lo + 1 < n else float(part[lo])
    return _lerp(float(part[lo]), above, index - lo)


def _lerp(below: float, above: float, t: float) -> float:
    """numpy's percentile interpolation: from the nearer end (exact at t = 0 and t = 1)."""
    return below + (above - below) * t if t < 0.5 else above - (above - below) * (1.0 - t)


def top_percentile(a: np.ndarray, q: float) -> tuple[float, np.ndarray]:
    """(``np.percentile(a, q)``, flat indices of the values >= it) for a high q: only the values
    above a bound from a 1-in-64 subsample are partitioned (the bound leaves >= 4x the needed
    share above it; when it does not, the whole array is). Exact."""
    flat = np.ravel(a)
    n = flat.size
    index = q / 100.0 * (n - 1)
    lo = min(int(np.floor(index)), n - 1)
    need = n - lo  # values at ranks >= lo
    sub = flat[::64]
    r = max(sub.size - 1 - 4 * (need // 64 + 1) - 8, 0)
    cand = np.flatnonzero(flat >= np.partition(sub, r)[r]) if sub.size else np.zeros(0, np.int64)
    if cand.size < need:  # the bound was too high: everything below it is ranked as well
        threshold = fast_percentile(flat, q)
        return threshold, np.flatnonzero(flat >= threshold)
    values = flat[cand]
    rank = lo - (n - cand.size)  # every value outside ``cand`` ranks below every value in it
    part = np.partition(values, rank)
    above = float(part[rank + 1:].min()) if rank + 1 < cand.size else float(part[rank])
    threshold = _lerp(float(part[rank]), above, index - lo)
    return threshold, cand[values >= threshold]


def blur(image: np.ndarray, sigma: float, ksize: int) -> np.ndarray:
    """Gaussian blur of an (H, W, C) or (H, W) array with OpenCV, same shape and dtype."""
    if image.ndim == 2:
        return cv2.GaussianBlur(image, (ksize, ksize), sigma, borderType=cv2.BORDER_REFLECT_101)
    out = np.empty_like(image)
    for c0 in range(0, image.shape[2], _CV2_MAX_CHANNELS):
        chunk = np.ascontiguousarray(image[:, :, c0:c0 + _CV2_MAX_CHANNELS])
        blurred = cv2.GaussianBlur(chunk, (ksize, ksize), sigma, borderType=cv2.BORDER_REFLECT_101)
        out[:, :, c0:c0 + _CV2_MAX_CHANNELS] = blurred.reshape(chunk.shape)  # cv2 drops a C=1 axis
    return out


def smooth(image: np.ndarray, *, sigma: float = 1.0, ksize: int = 7) -> np.ndarray:
    """Gaussian filter of each channel, the paper's 7 x 7 kernel with sigma = 1 pixel.

    image : (H, W, C) float. sigma : standard deviation, pixels (0 returns a copy). ksize : odd
    kernel width, pixels. Borders: reflected without repeating the edge pixel (OpenCV
    BORDER_REFLECT_101). Returns (H, W, C), same dtype. NaN/inf are replaced by 0 (with a warning).
    """
    image = finite_image(check_image(image), where="smooth")
    if not sigma >= 0:
        raise ValueError(f"smooth: sigma must be >= 0 pixels, got {sigma}")
    if ksize < 1 or ksize % 2 != 1:
        raise ValueError(f"smooth: ksize must be a positive odd integer, got {ksize}")
    if sigma == 0:
        return image.copy()
    work = image if image.dtype in (np.float32, np.float64) else image.astype(np.float32)
    return blur(work, float(sigma), int(ksize)).astype(image.dtype, copy=False)


def colour_vectors(image: np.ndarray) -> np.ndarray:
    """Per-pixel colour vectors: each pixel's channel vector divided by its Euclidean norm.

    image : (..., C) float (an (H, W, C) image or any stack of channel vectors). Returns the same
    shape and dtype: unit vectors, exactly zero where the pixel is black (norm 0) or not finite.
    Values are not clipped: a pixel with negative components (noise after dark subtraction) keeps
    them, so its angles to others may exceed pi/2.
    """
    a = np.asarray(image)
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"colour_vectors: expected a floating-point array (..., C), got {a.dtype}")
    norm = np.linalg.norm(a, axis=-1, keepdims=True)
    ok = np.isfinite(norm) & (norm > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(ok, a / np.where(ok, norm, 1.0), 0.0)
    return out.astype(a.dtype, copy=False)


def spectral_angle(a, b) -> np.ndarray:
    """Spectral angle between colour vectors (paper eq. 1): arccos(a.b / (|a| |b|)), radians.

    a, b : (..., C) arrays, broadcast against each other; need not be unit vectors (the angle is
    scale invariant). Returns (...) float64 in [0, pi] ([0, pi/2] for non-negative inputs).
    Computed as 2 atan2(|a^ - b^|, |a^ + b^|) with a^ = a / |a|, which equals eq. 1 but stays
    accurate for nearly parallel vectors (arccos loses half the digits there). Where either
    vector is zero (a black pixel) the angle is defined as pi/2: no colour, maximally dissimilar.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim == 0 or b.ndim == 0:
        raise ValueError("spectral_angle: expected arrays of shape (..., C), got a scalar")
    if a.shape[-1] != b.shape[-1]:
        raise ValueError(f"spectral_angle: channel counts differ: {a.shape[-1]} vs {b.shape[-1]}")
    ua, ub = colour_vectors(a), colour_vectors(b)
    angle = 2.0 * np.arctan2(np.linalg.norm(ua - ub, axis=-1), np.linalg.norm(ua + ub, axis=-1))
    zero = ~(np.any(ua != 0, axis=-1) & np.any(ub != 0, axis=-1))
    return np.where(zero, np.pi / 2, angle)


def _fill_from_surroundings(image: np.ndarray, mask: np.ndarray, *, sigma0_px: float = 2.0,
                            min_support: float = 0.2) -> np.ndarray:
    """Replace the ``mask`` pixels of an (H, W, C) image by normalized convolution of the others.

    At scale sigma the fill is G_sigma * (I m) / G_sigma * m, m = 1 on known pixels, 0 in the hole
    (a Gaussian-weighted mean of the surrounding known values). Pixels are filled at the smallest
    scale sigma0, 2 sigma0, 4 sigma0, ... at which known pixels carry >= ``min_support`` of the
    kernel's weight, so the rim of a hole takes its nearest neighbours and its centre a wider ring.
    """
    out = image.copy()
    known = (~mask).astype(np.float32)
    todo = mask.copy()
    h, w = mask.shape
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    sigma = sigma0_px
    while todo.any():
        reach = int(np.ceil(3.0 * sigma))
        r0, r1 = max(rows[0] - reach, 0), min(rows[-1] + reach + 1, h)
        c0, c1 = max(cols[0] - reach, 0), min(cols[-1] + reach + 1, w)
        k = 2 * reach + 1
        m = known[r0:r1, c0:c1]
        den = cv2.GaussianBlur(m, (k, k), sigma, borderType=cv2.BORDER_CONSTANT)
        num = _blur_constant(np.ascontiguousarray(image[r0:r1, c0:c1] * m[..., None], dtype=np.float32), sigma, k)
        sub = todo[r0:r1, c0:c1]
        ok = sub & (den >= min_support)
        out[r0:r1, c0:c1][ok] = (num[ok] / den[ok, None]).astype(out.dtype)
        sub &= ~ok  # a view into ``todo``
        if sigma > 2 * max(h, w):  # no known pixel anywhere near (cannot happen unless all masked)
            out[todo] = 0.0
            break
        sigma *= 2.0
    return out


def _blur_constant(image: np.ndarray, sigma: float, ksize: int) -> np.ndarray:
    """Gaussian blur of (H, W, C) with zeros outside (normalized convolution needs that border)."""
    out = np.empty_like(image)
    for c0 in range(0, image.shape[2], _CV2_MAX_CHANNELS):
        chunk = np.ascontiguousarray(image[:, :, c0:c0 + _CV2_MAX_CHANNELS])
        blurred = cv2.GaussianBlur(chunk, (ksize, ksize), sigma, borderType=cv2.BORDER_CONSTANT)
        out[:, :, c0:c0 + _CV2_MAX_CHANNELS] = blurred.reshape(chunk.shape)
    return out


def remove_specular(image: np.ndarray, *, threshold: float | None = None, dilation_px: int = 3,
                    white_angle_rad: float = DEFAULT_WHITE_ANGLE_RAD, intensity: np.ndarray | None = None,
                    copy: bool = True, check_finite: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Detect specular highlights and replace them from their surroundings (paper Section 2.4).

    Steps: (1) high-intensity detection: a pixel is a highlight seed when its channel sum
    s = sum_c I_c >= ``threshold`` AND its colour is near white, i.e. its spectral angle to the
    all-ones vector is <= ``white_angle_rad`` (a specular reflection of a broadband source keeps the
    source's colour; the narrowband SL spots are far from white, >= 35 deg for RGB and >= 50 deg
    for 8 bands, so bright spots are never taken for highlights). Default ``threshold``: the
    99.9th percentile of s over the image, so at most ~0.1 % of the pixels, plus every pixel tied
    with them (a saturated blob of any size is tied at the clip level, so it is found whole).
    (2) morphological dilation of the seeds by a disc of radius ``dilation_px`` pixels, to cover the
    highlight's blurred rim. (3) interpolation by normalized convolution, all channels at once:
    each replaced pixel becomes a Gaussian-weighted mean of the unmasked pixels around it, at the
    smallest scale (2, 4, 8, ... px) at which they carry >= 20 % of the kernel's weight. (OpenCV's
    Telea inpainting was not used: its 32-bit float path returns wrong values for inputs below ~1,
    e.g. 1.31 for a hole in a constant 0.15 image, OpenCV 5.1.)

    image : (H, W, C) float. threshold : channel-sum level, same units as the image (None: the
    robust default above). intensity : (H, W) float64 ``channel_sum(image)`` when the caller has
    it (not recomputed). copy : False returns the (finite) input itself when there is nothing to
    replace (for a caller that will not modify it). check_finite : False when the caller has already
    replaced NaN/inf (as decode_image has: the test is not made twice). Returns (cleaned image
    (H, W, C) same dtype, mask (H, W) bool of the replaced pixels). Pixels outside the mask are
    returned bit for bit unchanged. Limitation: an image whose brightest 0.1 % is genuinely white (a
    white-light image of a white target) loses that 0.1 % to interpolation; pass an explicit
    ``threshold`` (e.g. the sensor's clip level).
    """
    image = check_image(image)
    if dilation_px < 0:
        raise ValueError(f"remove_specular: dilation_px must be >= 0, got {dilation_px}")
    finite = finite_image(image, where="remove_specular", intensity=intensity) if check_finite else image
    s = intensity if intensity is not None and finite is image else channel_sum(finite)
    if threshold is None:
        threshold, bright = top_percentile(s, DEFAULT_HIGHLIGHT_PERCENTILE)
    else:
        bright = np.flatnonzero(s >= threshold)
    bright = bright[s.ravel()[bright] > 0]
    rr, cc = np.divmod(bright, s.shape[1])  # few pixels: test their colour only
    seeds = np.zeros(s.shape, dtype=bool)
    seeds[rr, cc] = spectral_angle(finite[rr, cc], np.ones(image.shape[2])) <= white_angle_rad
    if dilation_px > 0 and seeds.any():
        yy, xx = np.mgrid[-dilation_px:dilation_px + 1, -dilation_px:dilation_px + 1]
        disc = (xx**2 + yy**2 <= dilation_px**2).astype(np.uint8)
        mask = cv2.dilate(seeds.view(np.uint8), disc, borderType=cv2.BORDER_CONSTANT, borderValue=0).view(bool)
    else:
        mask = seeds
    if not mask.any():
        return (finite.copy() if copy and finite is image else finite), mask
    if mask.all():
        warnings.warn("remove_specular: the whole image is a highlight; nothing to interpolate from, "
                      "returned unchanged", RuntimeWarning, stacklevel=2)
        return finite.copy(), np.zeros_like(mask)
    return _fill_from_surroundings(finite, mask), mask


# --- neighbours' halos (subsurface scattering) -------------------------------------------------------

#: Halo model defaults, in units of the median spot spacing s (the distance to the nearest spot):
#: the crosstalk kernel is fitted on [HALO_INNER_SPACINGS s, HALO_REACH_SPACINGS s].
HALO_INNER_SPACINGS = 0.45
HALO_REACH_SPACINGS = 2.0
#: the halo model's block size, px (``spot_halos``)
HALO_BLOCK_PX = 4


@dataclass(frozen=True, eq=False)
class SpotHalos:
    """Each spot's own light and its neighbours' halo light over its segment (``spot_halos``).

    own : (N, C) the spot's summed light over its segment pixels, background and the neighbours'
        halos removed (image units x px). halo : (N, C) the neighbours' modelled light over the same
        pixels. segment_sum : (N, C) the segment's summed light minus the background (own + halo).
    background : (C,) per-channel background level (image units).
    radii_px : (B + 1,) knots of the crosstalk kernel, px. kernel : (C, B + 1) tau_c at the knots,
        1 / px^2 (the fraction of a spot's own light that one pixel at that distance receives);
        0 at the last knot and beyond. spacing_px : the median nearest-neighbour distance of the
        centres. n_gap_px : the gap samples (blocks) the kernel was fitted to (0: no model, halo 0).
    """

    own: np.ndarray
    halo: np.ndarray
    segment_sum: np.ndarray
    background: np.ndarray
    radii_px: np.ndarray
    kernel: np.ndarray
    spacing_px: float
    n_gap_px: int

    def scaled(self, channel_scale) -> SpotHalos:
        """The model of the image with each channel multiplied by ``channel_scale`` (C,) > 0: the
        fit is linear in each channel (the kernel and the blocks rejected do not change), so its
        light sums scale with their channel (to rounding)."""
        k = np.asarray(channel_scale, dtype=np.float64)
        return SpotHalos(own=self.own * k, halo=self.halo * k, segment_sum=self.segment_sum * k,
                         background=self.background * k, radii_px=self.radii_px, kernel=self.kernel,
                         spacing_px=self.spacing_px, n_gap_px=self.n_gap_px)

    @property
    def halo_fraction(self) -> np.ndarray:
        """(N,) |halo| / |own|: the neighbours' light relative to the spot's own (inf: no own light)."""
        own = np.linalg.norm(self.own, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(own > 0, np.linalg.norm(self.halo, axis=1) / own, np.inf)


def row_medians(a: np.ndarray, *, overwrite: bool = False) -> np.ndarray:
    """``np.median(a, axis=-1)`` of a finite (..., n) array, n >= 1, by one partition at the lower
    middle (np.median's two-rank partition costs ~5x as much); the mean of the two middle values
    for even n, as numpy computes it. Row by row: np.partition along an axis of a few long rows
    takes ~1.8x the time of partitioning each (8 x 34k: 1.7 vs 1.0 ms). overwrite : partition a
    C-contiguous ``a`` in place (its values are kept, their order not), as np.median's
    overwrite_input."""
    n = a.shape[-1]
    lo = (n - 1) // 2
    in_place = overwrite and a.flags.c_contiguous and a.flags.writeable
    rows = a.reshape(-1, n)
    out = np.empty(len(rows))
    for i, row in enumerate(rows):
        if in_place:
            row.partition(lo)
        part = row if in_place else np.partition(row, lo)
        out[i] = part[lo] if n % 2 else (part[lo] + part[lo + 1:].min()) / 2.0
    return out.reshape(a.shape[:-1])


def _robust_lstsq(D: np.ndarray, y: np.ndarray, passes: int = 2) -> np.ndarray:
    """Least squares D_c x_c = y_c for each c, refitted without the rows whose residual exceeds
    3 x 1.4826 MAD. D : (C, G, B), y : (C, G). Returns x : (C, B).

    The normal equations of all rows are formed once; a refit subtracts the rejected rows' part
    (a few per cent of the rows) instead of re-forming them."""
    C, G, B = D.shape
    Dt = D.transpose(0, 2, 1)
    A_all = np.matmul(Dt, D)                 # (C, B, B)
    r_all = np.matmul(Dt, y[:, :, None])     # (C, B, 1)
    A, r = A_all, r_all
    eye = np.eye(B)
    x = np.zeros((C, B))
    for k in range(passes):
        A_reg = A + eye * np.maximum(1e-12 * np.trace(A, axis1=1, axis2=2) / B, 1e-300)[:, None, None]
        x = np.linalg.solve(A_reg, r)[:, :, 0]
        if k == passes - 1:
            break
        res = np.abs(y - np.matmul(D, x[:, :, None])[:, :, 0])
        out = res > 3.0 * 1.4826 * row_medians(res)[:, None] + 1e-300  # (C, G) rejected rows
        A, r = A_all.copy(), r_all.copy()
        for c in range(C):
            Dc = D[c][out[c]]
            A[c] -= Dc.T @ Dc
            r[c, :, 0] -= Dc.T @ y[c][out[c]]
    return x


def spot_halos(image: np.ndarray, labels: np.ndarray, centres_px, **model) -> SpotHalos:
    """Separate each spot's own light from its neighbours' halos (subsurface scattering).

    image : (H, W, C) float (channel-scaled: the units colours are taken in). labels : (H, W) int
    segment labels 1..N (0 background). centres_px : (N, 2) (u, v) spot centroids. model : the
    model's options, as ``fit_halos`` takes them (inner_spacings, reach_spacings, n_knots, n_rounds,
    block_px, checkerboard), with its defaults.

    Model: spot k's light in channel c at a distance r >= r0 from its centre is P_kc tau_c(r), with
    P_kc its own light summed over its segment and tau_c a radial crosstalk kernel, one per channel
    and the same for all spots: piecewise linear on ``n_knots`` equal intervals of [r0, R],
    r0 = ``inner_spacings`` s, R = ``reach_spacings`` s (s the median spot spacing), 0 beyond R.
    The image is cut into block_px x block_px blocks (their means): the background of each channel
    is the median of the far blocks (nearest spot centre >= R; 0 when there are fewer than
    4 x n_knots of them: the pattern fills the image, black level assumed removed). The kernel is
    fitted by least squares to the gap blocks (nearest spot centre between r0 and R: they receive
    the spots' tails only, so the fit is blind to the cores' shapes, which vary with depth and
    incidence), each fit repeated once without the blocks whose residual exceeds 3 MADs
    (undetected spots, highlight remains). ``checkerboard`` (default): half of everything is
    sampled, on a checkerboard: the far and the gap blocks are one colour of a checkerboard of
    blocks, every distance still sampled (5-7k gap blocks over-determine each channel's ``n_knots``
    parameters, and tens of thousands of far blocks the background medians), and each halo sum
    below runs over the segment's pixels with row + column even, scaled by its area over theirs (a
    quadrature of the smooth kernel). On the heart and bowel suite frames (38, 8-band and RGB) this
    gives the same identifications but for 2 more correct spots in 2458 on the bowel, and colour
    angles to the true fibre colours within 0.1 deg at the 90th percentile (5.39 vs 5.51 deg heart
    8-band, 2.63 vs 2.56 deg heart RGB, 36.6 vs 36.8 deg bowel 8-band), for half the time.
    Rounds alternate: tau from the gaps given P, then P = segment sum - halo, starting from
    P = segment sum; ``n_rounds`` = 2: the iteration has settled by then (the colours' angle to the
    true fibre colours on the heart and bowel suite frames with 2 / 3 / 4 rounds: 90th percentile
    5.51 / 5.48 / 5.53 deg heart 8-band, 36.8 / 37.1 / 37.0 deg bowel 8-band, medians within
    0.07 deg; identification the same but for 1 spot in 1269 on the bowel); the halo of spot j is
    the sum over its pixels x and the other spots k of P_k tau(max(|x - x_k|, r0)). On a frame
    without subsurface scattering the gaps are dark, tau ~ 0 and ``own`` = the segment sums. Fewer
    than 2 spots, or fewer gap blocks than 4 x n_knots: no model (halo 0, background 0).
    """
    image = finite_image(check_image(image), where="spot_halos")
    labels = np.asarray(labels)
    uv = np.asarray(centres_px, dtype=np.float64).reshape(-1, 2)
    sums, area = segment_sums(image, labels, len(uv))
    return fit_halos(image, labels, uv, sums, area, **model)


def segment_sums(image: np.ndarray, labels: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Each segment's summed channel values (n, C) float64 and its area (n,) px (float64).
    image : (H, W, C); labels : (H, W) int, 0 background, 1..n. (Compiled: one pass.)"""
    return segment_channel_sums(np.ascontiguousarray(labels, dtype=np.int32),
                                np.ascontiguousarray(image, dtype=np.float32), int(n))


def channel_sum_and_block_means(image: np.ndarray, block_px: int = HALO_BLOCK_PX,
                                checkerboard: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``channel_sum(image)`` and the halo model's block means (C, G) of ``fit_halos`` (``block_px``,
    ``checkerboard``) of an (H, W, C) float32 image in one pass over it (a frame is read from memory
    once, not twice: ~1.5x faster than the two apart)."""
    return intensity_and_block_means(np.ascontiguousarray(image, dtype=np.float32), int(block_px), bool(checkerboard),
                                     True)


def update_block_means(means: np.ndarray, image: np.ndarray, changed: np.ndarray, block_px: int = HALO_BLOCK_PX,
                       checkerboard: bool = True) -> np.ndarray:
    """``means`` (C, G) (``channel_sum_and_block_means``) with the blocks that hold a ``changed``
    (H, W) bool pixel of ``image`` measured again (e.g. after ``remove_specular``), in place.
    Returns ``means``."""
    rows, cols = np.flatnonzero(changed.any(axis=1)), np.flatnonzero(changed.any(axis=0))
    nv, nu = image.shape[0] // block_px, image.shape[1] // block_px
    if rows.size == 0 or rows[0] >= nv * block_px or cols[0] >= nu * block_px:
        return means
    j0, j1 = rows[0] // block_px, min(rows[-1] // block_px + 1, nv)
    i0, i1 = cols[0] // block_px, min(cols[-1] // block_px + 1, nu)
    if checkerboard and (j0 + i0) % 2:  # start on a measured block: the patch's checkerboard is the image's
        i0, j0 = (i0 - 1, j0) if i0 > 0 else (i0, j0 - 1)
    new = _block_means(image[j0 * block_px:j1 * block_px, i0 * block_px:i1 * block_px], block_px, checkerboard)
    means.reshape(-1, nv, nu)[:, j0:j1, i0:i1] = new.reshape(-1, j1 - j0, i1 - i0)
    return means


def _block_means(image: np.ndarray, block_px: int, checkerboard: bool) -> np.ndarray:
    """The halo model's block means (C, G) of an (H, W, C) image (``channel_sum_and_block_means``
    without the channel sum)."""
    return intensity_and_block_means(np.ascontiguousarray(image, dtype=np.float32), int(block_px), bool(checkerboard),
                                     False)[1]


def fit_halos(image: np.ndarray, labels: np.ndarray, uv: np.ndarray, sums: np.ndarray, area: np.ndarray, *,
              inner_spacings: float = HALO_INNER_SPACINGS, reach_spacings: float = HALO_REACH_SPACINGS,
              n_knots: int = 8, n_rounds: int = 2, block_px: int = HALO_BLOCK_PX, checkerboard: bool = True,
              box: tuple[int, int, int, int] | None = None, block_means: np.ndarray | None = None) -> SpotHalos:
    """``spot_halos`` given the segments' sums and areas (``segment_sums``), for a finite image.
    box : (row0, row1, col0, col1) holding every labelled pixel (``Segmentation.box``; None: the
    whole image): only that part of ``labels`` is scanned. block_means : the image's block means
    with these ``block_px`` and ``checkerboard`` when the caller has them
    (``channel_sum_and_block_means``; None: computed here)."""
    C = image.shape[2]
    N = len(uv)
    B = n_knots
    raw = sums
    spacing = _median_spacing(uv)
    knots = np.linspace(inner_spacings * spacing, reach_spacings * spacing, B + 1) if spacing > 0 \
        else np.linspace(0.0, 1.0, B + 1)
    empty = SpotHalos(own=raw, halo=np.zeros_like(raw), segment_sum=raw, background=np.zeros(C), radii_px=knots,
                      kernel=np.zeros((C, B + 1)), spacing_px=spacing, n_gap_px=0)
    if N < 2 or not spacing > 0:
        return empty
    nv, nu = image.shape[0] // block_px, image.shape[1] // block_px
    means = _block_means(image, block_px, checkerboard) if block_means is None else block_means
    if means.shape != (C, nv * nu):
        raise ValueError(f"fit_halos: block_means: expected shape {(C, nv * nu)} ({block_px} px blocks of the "
                         f"{image.shape[0]} x {image.shape[1]} image), got {means.shape}")
    # the gap blocks and their (gap, spot) pairs with the hat weights of their distance (compiled)
    nearest, gaps, gap_rows, gap_spot, b, t = gap_pairs(np.ascontiguousarray(uv, np.float64), knots, int(block_px),
                                                        nv, nu, bool(checkerboard))
    far = np.flatnonzero(nearest >= knots[-1])  # (a block left out has nearest NaN: neither far nor a gap)
    background = row_medians(np.take(means, far, axis=1), overwrite=True) if far.size >= 4 * B else np.zeros(C)
    n_gap = gaps.size
    if n_gap < 4 * B:
        return empty
    S = raw - area[:, None] * background
    y_c = np.take(means, gaps, axis=1) - background[:, None]  # (C, gaps)
    # gap design D[c, g, b] = sum_k P_kc phi_b(d_gk) (compiled: slrecon._preprocess_kernels.gap_design)
    pj, pk, Q = _segment_kernel_sums(labels, uv, knots, box, checkerboard)
    P = S.copy()
    tau = np.zeros((C, B))
    halo = np.zeros_like(S)
    for _ in range(n_rounds):
        D = gap_design(gap_rows, gap_spot, b, t, np.ascontiguousarray(P), n_gap, B)  # (C, gaps, B)
        tau = _robust_lstsq(D, y_c)
        contrib = (Q @ tau.T) * P[pk]  # (pairs, C)
        halo = np.stack([np.bincount(pj, contrib[:, c], minlength=N) for c in range(C)], axis=1)
        P = S - halo
    return SpotHalos(own=P, halo=halo, segment_sum=S, background=background, radii_px=knots,
                     kernel=np.concatenate([tau, np.zeros((C, 1))], axis=1), spacing_px=spacing, n_gap_px=n_gap)


def _median_spacing(uv: np.ndarray) -> float:
    """Median distance of each centre to its nearest other centre, px (0 with fewer than 2)."""
    if len(uv) < 2:
        return 0.0
    d, _ = cKDTree(uv).query(uv, 2)
    return float(np.median(d[:, 1]))


def _segment_kernel_sums(labels, uv, knots, box=None, checkerboard=False):
    """For every pair (segment j, other spot k) within reach: the sums over j's pixels x of the hat
    functions at max(|x - x_k|, r0). Returns (j (P,), k (P,), sums (P, B)). labels : 1..N, all
    inside ``box`` (row0, row1, col0, col1; None: anywhere). checkerboard : the sums over the pixels
    with row + column even, scaled by the segment's area over theirs (a quadrature of the smooth
    hat functions). (Compiled: slrecon._preprocess_kernels.halo_pair_sums.)"""
    return halo_pair_sums(np.ascontiguousarray(labels, dtype=np.int32), np.ascontiguousarray(uv, dtype=np.float64),
                          np.ascontiguousarray(knots, dtype=np.float64), box, bool(checkerboard))
