"""The decoder's figure of one frame (``decode.png``, paper Fig. 4): the SL image in false colour
with the segments, the neighbour graph and the fibre labels beside the reference pattern, each
identified spot joined to its fibre.

Drawn with OpenCV (already imported by the decoder) on a 1650 x 770 px canvas: no plotting library
is imported, so the figure costs its drawing and PNG encoding only (issue 20: matplotlib's import
and text layout were ~1.7 s of a 2.7 s decode). Only the part of the image the panel shows is
coloured. Wavelengths are shown in OpenCV's Turbo colormap over 400-780 nm (violet-blue to red).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from slrecon.decode import DecodeResult
from slrecon.reference import ReferencePattern

__all__ = ["plot_decode", "inner_boundaries", "wavelength_rgb", "Panel"]

CANVAS_PX = (1650, 770)          # (width, height) of decode.png
_TITLE_PX = 62                   # height of the title band
_MARGIN_PX = 10
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_WHITE, _RED = (255, 255, 255), (230, 40, 40)          # RGB
_CORRECT, _WRONG = (0, 255, 0), (255, 165, 0)          # connector colours: lime, orange


def wavelength_rgb(wl_nm) -> np.ndarray:
    """(N,) nm -> (N, 3) display colours in [0, 1] (Turbo over 400-780 nm; NaN: the middle colour)."""
    x = np.clip((np.asarray(wl_nm, dtype=np.float64) - 400.0) / 380.0, 0.05, 0.95)
    index = np.round(255 * np.nan_to_num(x, nan=0.5)).astype(np.uint8)
    bgr = cv2.applyColorMap(index.reshape(-1, 1), cv2.COLORMAP_TURBO).reshape(-1, 3)
    return bgr[:, ::-1].astype(np.float64) / 255.0


def _false_colour(display: np.ndarray, reference: ReferencePattern) -> np.ndarray:
    """(H, W, C) channels -> (H, W, 3) display RGB in [0, 1]: each channel painted with the colour
    of the wavelength it sees best (from the reference's fibre colours)."""
    C = display.shape[2]
    wl = reference.wavelength_nm
    ok = np.isfinite(wl) & np.any(reference.colour != 0, axis=1)
    if ok.any():
        w4 = reference.colour[ok] ** 4
        peak = (wl[ok] @ w4) / np.maximum(w4.sum(axis=0), 1e-12)
    else:
        peak = np.linspace(450, 700, C)
    H, W = display.shape[:2]
    rgb = (np.clip(display, 0, None).reshape(-1, C) @ wavelength_rgb(peak).astype(np.float32)).reshape(H, W, 3)
    top = np.percentile(rgb.max(axis=2), 99.9)
    return np.clip(rgb / max(top, 1e-30), 0, 1) ** 0.6


def inner_boundaries(labels: np.ndarray) -> np.ndarray:
    """(H, W) bool: segment pixels (label > 0) with a 4-neighbour of another label (skimage's
    ``find_boundaries(mode="inner")``)."""
    edge = np.zeros(labels.shape, dtype=bool)
    differs_v = labels[1:] != labels[:-1]
    differs_h = labels[:, 1:] != labels[:, :-1]
    edge[1:] |= differs_v
    edge[:-1] |= differs_v
    edge[:, 1:] |= differs_h
    edge[:, :-1] |= differs_h
    return edge & (labels > 0)


class Panel:
    """Data coordinates (pixels of the SL image or of the reference pattern) -> canvas pixels: the
    box ``lo``..``hi`` fitted into the panel rectangle with equal scales on both axes, centred."""

    def __init__(self, rect: tuple[int, int, int, int], lo: np.ndarray, hi: np.ndarray):
        x, y, w, h = rect
        span = np.maximum(np.asarray(hi, float) - np.asarray(lo, float), 1e-9)
        self.rect, self.lo = rect, np.asarray(lo, float)
        self.scale = float(min(w / span[0], h / span[1]))
        self.origin = np.array([x + 0.5 * (w - self.scale * span[0]), y + 0.5 * (h - self.scale * span[1])])

    def to_canvas(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) data points -> (N, 2) float canvas pixels."""
        return self.origin + (np.asarray(points, float) - self.lo) * self.scale


def _fixed(points: np.ndarray) -> np.ndarray:
    """Canvas points -> int32 coordinates with 4 fractional bits (cv2's ``shift=4``: sub-pixel lines)."""
    return np.round(np.asarray(points, float) * 16).astype(np.int32)


def _draw_edges(canvas: np.ndarray, a: np.ndarray, b: np.ndarray, colour, thickness: int = 1) -> None:
    """Anti-aliased segments a[k] -> b[k] ((K, 2) canvas points) onto the canvas, in place."""
    if len(a):
        lines = np.stack([_fixed(a), _fixed(b)], axis=1).reshape(-1, 2, 1, 2)
        cv2.polylines(canvas, list(lines), False, colour, thickness, cv2.LINE_AA, shift=4)


def _blend(canvas: np.ndarray, draw, alpha: float) -> None:
    """Whatever ``draw(layer)`` draws on a copy of the canvas, mixed back with opacity ``alpha``."""
    layer = canvas.copy()
    draw(layer)
    cv2.addWeighted(layer, alpha, canvas, 1.0 - alpha, 0.0, dst=canvas)


def _put_labels(canvas: np.ndarray, at: np.ndarray, texts, offset_px=(3, -3)) -> None:
    for (x, y), text in zip(at, texts, strict=True):
        cv2.putText(canvas, text, (int(round(x + offset_px[0])), int(round(y + offset_px[1]))), _FONT, 0.3,
                    _WHITE, 1, cv2.LINE_AA)


def _put_centred(canvas: np.ndarray, text: str, centre_x: int, baseline_y: int, scale: float) -> None:
    (w, _), _ = cv2.getTextSize(text, _FONT, scale, 1)
    cv2.putText(canvas, text, (int(centre_x - w / 2), baseline_y), _FONT, scale, _WHITE, 1, cv2.LINE_AA)


def _neighbour_pairs(neighbours) -> tuple[np.ndarray, np.ndarray]:
    """Each undirected neighbour edge once: (i (K,), j (K,)) with j > i."""
    pairs = [(i, j) for i, n in enumerate(neighbours) for j in n if j > i]
    return (np.array([p[0] for p in pairs], dtype=np.int64), np.array([p[1] for p in pairs], dtype=np.int64))


def _draw_image(canvas: np.ndarray, panel: Panel, disp: np.ndarray, labels: np.ndarray, window,
                reference: ReferencePattern) -> None:
    """The SL image's window (rows r0:r1, columns c0:c1) in false colour, segment edges white,
    resampled into the panel (area-averaged; an edge pixel stays visible when the window shrinks)."""
    r0, r1, c0, c1 = window
    if r1 <= r0 or c1 <= c0:
        return
    rgb = _false_colour(np.asarray(disp[r0:r1, c0:c1], dtype=np.float32), reference)
    edge = inner_boundaries(labels[r0:r1, c0:c1])
    # the window's outer corners (pixel edges at -0.5) on the canvas, clipped to the panel rectangle
    x, y, w, h = panel.rect
    (u0, v0), (u1, v1) = panel.to_canvas(np.array([[c0 - 0.5, r0 - 0.5], [c1 - 0.5, r1 - 0.5]]))
    size = (max(1, int(round(u1 - u0))), max(1, int(round(v1 - v0))))
    shrink = size[0] < rgb.shape[1]
    interpolation = cv2.INTER_AREA if shrink else cv2.INTER_NEAREST
    picture = cv2.resize(rgb.astype(np.float32), size, interpolation=interpolation)
    edge_on = cv2.resize(edge.astype(np.float32), size, interpolation=interpolation) > 0.2
    picture[edge_on] = 1.0
    left, top = int(round(u0)), int(round(v0))
    cx0, cy0 = max(left, x), max(top, y)
    cx1, cy1 = min(left + size[0], x + w), min(top + size[1], y + h)
    if cx1 > cx0 and cy1 > cy0:
        part = picture[cy0 - top:cy1 - top, cx0 - left:cx1 - left]
        canvas[cy0:cy1, cx0:cx1] = np.round(255 * part).astype(np.uint8)


def plot_decode(res: DecodeResult, path, *, image: np.ndarray | None = None) -> None:
    """Write a figure like the paper's Fig. 4 to ``path`` (PNG): left the SL image with segment
    boundaries (white), the Delaunay neighbour graph (red) and fibre labels; right the reference
    pattern with its graph and labels; lines join each identified spot to its fibre in the
    reference (green: correct or no truth, orange: wrong against the truth)."""
    ident, ref = res.identification, res.reference
    disp = image if image is not None else res.display
    width, height = CANVAS_PX
    canvas = np.zeros((height, width, 3), dtype=np.uint8)  # RGB
    half = (width - 3 * _MARGIN_PX) // 2
    left_rect = (_MARGIN_PX, _TITLE_PX, half, height - _TITLE_PX - _MARGIN_PX)
    right_rect = (2 * _MARGIN_PX + half, _TITLE_PX, half, height - _TITLE_PX - _MARGIN_PX)

    # left: the SL image, the spots' bounding box + 40 px
    uv = res.centroids_px
    H, W = res.labels.shape
    if len(uv):
        lo, hi = uv.min(axis=0) - 40, uv.max(axis=0) + 40
        c0, r0 = (int(np.clip(np.floor(v + 0.5), 0, n)) for v, n in zip(lo, (W, H)))
        c1, r1 = (int(np.clip(np.ceil(v + 0.5), 0, n)) for v, n in zip(hi, (W, H)))
    else:
        lo, hi = np.array([-0.5, -0.5]), np.array([W - 0.5, H - 0.5])
        r0, r1, c0, c1 = 0, H, 0, W
    image_panel = Panel(left_rect, lo, hi)
    if disp is not None:
        _draw_image(canvas, image_panel, disp, res.labels, (r0, r1, c0, c1), ref)
    spot_xy = image_panel.to_canvas(uv) if len(uv) else np.zeros((0, 2))
    i, j = _neighbour_pairs(ident.neighbours)
    _blend(canvas, lambda layer: _draw_edges(layer, spot_xy[i], spot_xy[j], _RED), 0.8)
    named = np.flatnonzero(ident.fibre >= 0)
    _put_labels(canvas, spot_xy[named], [str(int(f)) for f in ident.fibre_id[named]])
    _put_centred(canvas, f"SL image: {res.n_spots} spots, {ident.n_identified} identified ({res.method})",
                 left_rect[0] + half // 2, _TITLE_PX - 8, 0.5)

    # right: the reference pattern, its fibres' bounding box + 20 px
    ruv = ref.uv_px
    okr = np.all(np.isfinite(ruv), axis=1)
    if okr.any():
        ref_panel = Panel(right_rect, ruv[okr].min(axis=0) - 20, ruv[okr].max(axis=0) + 20)
    else:
        ref_panel = Panel(right_rect, np.zeros(2), np.ones(2))
    ref_xy = np.where(okr[:, None], ref_panel.to_canvas(np.nan_to_num(ruv)), np.nan)
    i, j = _neighbour_pairs(ident.reference_neighbours)
    both = okr[i] & okr[j] if len(i) else np.zeros(0, dtype=bool)
    _blend(canvas, lambda layer: _draw_edges(layer, ref_xy[i[both]], ref_xy[j[both]], _RED), 0.8)
    colours = np.round(255 * wavelength_rgb(ref.wavelength_nm)).astype(int)
    for f in np.flatnonzero(okr):
        centre = tuple(int(v) for v in _fixed(ref_xy[f]))
        cv2.circle(canvas, centre, 4 * 16, tuple(int(c) for c in colours[f]), -1, cv2.LINE_AA, shift=4)
        cv2.circle(canvas, centre, 4 * 16, _WHITE, 1, cv2.LINE_AA, shift=4)
    _put_labels(canvas, ref_xy[okr], [str(int(f)) for f in ref.fibre_id[okr]], offset_px=(2, -2))
    _put_centred(canvas, f"reference pattern (plane z = {ref.plane_z_mm:g} mm)", right_rect[0] + half // 2,
                 _TITLE_PX - 8, 0.5)

    # the title and the connectors from each identified spot to its fibre
    if res.metrics is not None:
        m = res.metrics
        _put_centred(canvas, f"detection Sen {100 * m.sen_d:.1f} % Pre {100 * m.pre_d:.1f} %   "
                             f"identification Sen {100 * m.sen_i:.1f} % Pre {100 * m.pre_i:.1f} %",
                     width // 2, 24, 0.6)
    fibre = ident.fibre[named]
    joined = okr[fibre] if len(named) else np.zeros(0, dtype=bool)
    named, fibre = named[joined], fibre[joined]
    wrong = (res.match.truth_fibre[named] != fibre) if res.match is not None else np.zeros(len(named), dtype=bool)
    _blend(canvas, lambda layer: _draw_edges(layer, spot_xy[named[~wrong]], ref_xy[fibre[~wrong]], _CORRECT), 0.35)
    _blend(canvas, lambda layer: _draw_edges(layer, spot_xy[named[wrong]], ref_xy[fibre[wrong]], _WRONG, 2), 0.9)
    # zlib level 1: a fifth of the default's encoding time, the file ~1.5x larger
    if not cv2.imwrite(str(path), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"{Path(path)}: could not write PNG")
