"""Pre-processing of SL images and the colour representation (paper Sections 2.2 and 2.4).

Paper, Section 2.4: "The specular highlights are removed by taking the following steps in
sequence: high intensity area detection to find the highlights; morphological transformation and
interpolation to replace the intensities of pixels in the highlighted areas with those in the
surrounding areas; Gaussian filtering (sigma = 1, kernel size 7x7) to smooth the images. Finally
the colour vectors of all the pixels are calculated using the pre-processed images."

Conventions (the whole of ``slrecon``):

* An image is a numpy array of shape (H, W, C), floating point (float32 or float64), linear in
  radiance (any unit: only ratios and relative heights matter), channels in band order.
* Pixel (row j, column i) has its centre at (u, v) = (i, j) (OpenCV convention).
* Functions never modify their inputs; they return new arrays.
"""
from __future__ import annotations

import warnings

import cv2
import numpy as np
from scipy import ndimage as ndi

__all__ = ["check_image", "remove_specular", "smooth", "colour_vectors", "spectral_angle",
           "DEFAULT_WHITE_ANGLE_RAD", "DEFAULT_HIGHLIGHT_PERCENTILE"]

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


def _finite(image: np.ndarray, *, where: str) -> np.ndarray:
    """``image`` with NaN/inf replaced by 0 (a copy, with a warning) or ``image`` itself."""
    bad = ~np.isfinite(image)
    if bad.any():
        warnings.warn(f"{where}: {int(bad.sum())} non-finite values (NaN/inf) replaced by 0",
                      RuntimeWarning, stacklevel=3)
        image = np.where(bad, 0.0, image).astype(image.dtype, copy=False)
    return image


def _blur(image: np.ndarray, sigma: float, ksize: int) -> np.ndarray:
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
    image = _finite(check_image(image), where="smooth")
    if not sigma >= 0:
        raise ValueError(f"smooth: sigma must be >= 0 pixels, got {sigma}")
    if ksize < 1 or ksize % 2 != 1:
        raise ValueError(f"smooth: ksize must be a positive odd integer, got {ksize}")
    if sigma == 0:
        return image.copy()
    work = image if image.dtype in (np.float32, np.float64) else image.astype(np.float32)
    return _blur(work, float(sigma), int(ksize)).astype(image.dtype, copy=False)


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
                    white_angle_rad: float = DEFAULT_WHITE_ANGLE_RAD) -> tuple[np.ndarray, np.ndarray]:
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
    robust default above). Returns (cleaned image (H, W, C) same dtype, mask (H, W) bool of the
    replaced pixels). Pixels outside the mask are returned bit for bit unchanged. Limitation: an
    image whose brightest 0.1 % is genuinely white (a white-light image of a white target) loses
    that 0.1 % to interpolation; pass an explicit ``threshold`` (e.g. the sensor's clip level).
    """
    image = check_image(image)
    if dilation_px < 0:
        raise ValueError(f"remove_specular: dilation_px must be >= 0, got {dilation_px}")
    finite = _finite(image, where="remove_specular")
    s = finite.sum(axis=2, dtype=np.float64)
    if threshold is None:
        threshold = float(np.percentile(s, DEFAULT_HIGHLIGHT_PERCENTILE))
    seeds = (s >= threshold) & (s > 0)
    rr, cc = np.nonzero(seeds)  # few pixels: test their colour only
    seeds[rr, cc] = spectral_angle(finite[rr, cc], np.ones(image.shape[2])) <= white_angle_rad
    if dilation_px > 0 and seeds.any():
        yy, xx = np.mgrid[-dilation_px:dilation_px + 1, -dilation_px:dilation_px + 1]
        disc = xx**2 + yy**2 <= dilation_px**2
        mask = ndi.binary_dilation(seeds, structure=disc)
    else:
        mask = seeds
    if not mask.any():
        return finite.copy(), mask
    if mask.all():
        warnings.warn("remove_specular: the whole image is a highlight; nothing to interpolate from, "
                      "returned unchanged", RuntimeWarning, stacklevel=2)
        return finite.copy(), np.zeros_like(mask)
    return _fill_from_surroundings(finite, mask), mask
