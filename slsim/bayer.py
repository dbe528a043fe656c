"""The RGB camera's colour filter array: mosaic a 3-channel image into one raw plane, demosaic it back.

CFA layout (documented and tested), rows = v, columns = u, origin top-left::

    (0,0) R   (0,1) G
    (1,0) G   (1,1) B        repeated: an "RGGB" sensor

Channels follow slsim's band order, (blue, green, red). OpenCV names Bayer codes by the second row's
second and third pixels, so this layout is ``COLOR_BayerBG2BGR`` in OpenCV, and its BGR output is
exactly our (blue, green, red) order.
"""
from __future__ import annotations

import cv2
import numpy as np

CFA_PATTERN = "RGGB"
#: method name -> OpenCV demosaicing code (all for the RGGB layout above)
DEMOSAIC_METHODS = {"bilinear": cv2.COLOR_BayerBG2BGR, "ea": cv2.COLOR_BayerBG2BGR_EA,
                    "vng": cv2.COLOR_BayerBG2BGR_VNG}


def cfa_channel(height: int, width: int) -> np.ndarray:
    """(H, W) int8: the channel (0 blue, 1 green, 2 red) each photosite samples."""
    v, u = np.mgrid[0:height, 0:width]
    return np.where((v % 2 == 0) & (u % 2 == 0), 2, np.where((v % 2 == 1) & (u % 2 == 1), 0, 1)).astype(np.int8)


def mosaic(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) image in (blue, green, red) order -> (H, W) raw plane of the RGGB sensor, same dtype."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"mosaic: expected an (H, W, 3) image in (blue, green, red) order, got shape {image.shape}")
    channel = cfa_channel(*image.shape[:2])
    return np.take_along_axis(image, channel[..., None].astype(np.intp), axis=2)[..., 0]


def demosaic(raw: np.ndarray, *, method: str = "ea") -> np.ndarray:
    """(H, W) uint8/uint16 raw RGGB plane -> (H, W, 3) (blue, green, red), same dtype.

    ``method``: "bilinear", "ea" (edge-aware, default) or "vng" (8-bit only in OpenCV).
    """
    if method not in DEMOSAIC_METHODS:
        raise ValueError(f"demosaic: method: expected one of {', '.join(DEMOSAIC_METHODS)}, got {method!r}")
    raw = np.asarray(raw)
    if raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"demosaic: expected an (H, W) uint8 or uint16 raw plane, got {raw.dtype} {raw.shape}")
    if method == "vng" and raw.dtype != np.uint8:
        raise ValueError("demosaic: method 'vng' needs an 8-bit raw plane in OpenCV; use 'ea' or 'bilinear'")
    return cv2.cvtColor(raw, DEMOSAIC_METHODS[method])
