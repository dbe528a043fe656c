"""Decoding metrics against the simulator's truth, with the paper's definitions (Section 3.1).

Detection: Sen_d = T_dc / T_dm, Pre_d = T_dc / T_da. Identification: Sen_i = T_ic / T_im,
Pre_i = T_ic / T_ia. T_da = detected spots, T_dm = "manually detected" spots (the truth set
below), T_dc = correctly detected spots; T_ia = spots assigned a fibre, T_im = spots a manual
decoding identifies (= T_dm: every true spot can be identified with the reference), T_ic = spots
correctly detected AND assigned their true fibre.

Matching rule (``match_detections``): detected spot d claims fibre f when its centroid, rounded to
the nearest pixel, lies in f's label region (``label == f``: the pixels f lights directly), or,
failing that, when it lies within ``radius_px`` (2 px) of the truth position (u, v) of a visible
fibre f (the nearest). The matching is one-to-one: when several detections claim one fibre, the
one nearest the fibre's truth position (its label region's centroid when the truth position is
not visible) keeps it; the others are false detections (e.g. the two pieces of a beam split by an
occluding edge count once).

Truth set (``countable_fibres``): a fibre counts in T_dm when it is lit in the image, i.e. its
status is "visible" or its label region has >= ``min_area_px`` pixels (a spot cut by the image
border or an occluding edge is still a spot a person would mark), AND its noise-free peak signal
is high enough: with a sensor (the frame's ``image`` in photo-electrons), peak >= ``snr_min`` (5)
x sqrt(read_noise^2 + peak), the temporal noise at the peak; without one, peak >=
``min_peak_fraction`` (1e-3) x the brightest fibre's peak. The peak is the maximum over the
fibre's label pixels and the channels (the truth position's pixel when the region is empty).
Fibres correctly detected are added to the truth set whatever their signal (a spot the decoder
found is detectable), so Sen_d <= 1.

``score_against_truth`` applies all of this to a decoded frame (``slrecon.decode.decode_frame``
calls it): the frame's truth spot table, label image and noise-free image, and its sensor's read
noise when the image is in photo-electrons.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from slrecon.inputs import FrameData

__all__ = ["DetectionMatch", "DecodeMetrics", "match_detections", "countable_fibres", "decode_metrics",
           "metrics_from_counts", "score_against_truth"]


@dataclass(frozen=True)
class DecodeMetrics:
    T_da: int
    T_dm: int
    T_dc: int
    T_ia: int
    T_im: int
    T_ic: int
    sen_d: float
    pre_d: float
    sen_i: float
    pre_i: float

    def to_dict(self) -> dict:
        return asdict(self)


def _ratio(a: int, b: int) -> float:
    return float(a) / b if b > 0 else float("nan")


def metrics_from_counts(T_da, T_dm, T_dc, T_ia, T_im, T_ic) -> DecodeMetrics:
    """The paper's four ratios from the six counts (NaN when a denominator is 0)."""
    return DecodeMetrics(T_da=int(T_da), T_dm=int(T_dm), T_dc=int(T_dc), T_ia=int(T_ia), T_im=int(T_im),
                         T_ic=int(T_ic), sen_d=_ratio(T_dc, T_dm), pre_d=_ratio(T_dc, T_da),
                         sen_i=_ratio(T_ic, T_im), pre_i=_ratio(T_ic, T_ia))


@dataclass(frozen=True, eq=False)
class DetectionMatch:
    """truth_fibre : (N,) the fibre each detection is matched to (-1: a false detection);
    claimed : (N,) the fibre it claimed before the one-to-one step (-1: none)."""

    truth_fibre: np.ndarray
    claimed: np.ndarray


def match_detections(centroids_px, truth_uv_px, visible, label=None, *, radius_px: float = 2.0) -> DetectionMatch:
    """The matching rule of the module docstring.

    centroids_px : (N, 2) detected (u, v). truth_uv_px : (F, 2) truth (u, v) per fibre (index =
    fibre). visible : (F,) bool. label : (H, W) int fibre per pixel (-1 none) or None.
    """
    c = np.asarray(centroids_px, dtype=np.float64).reshape(-1, 2)
    t = np.asarray(truth_uv_px, dtype=np.float64).reshape(-1, 2)
    vis = np.asarray(visible, dtype=bool) & np.all(np.isfinite(t), axis=1)
    n, F = len(c), len(t)
    claimed = np.full(n, -1, dtype=np.int64)
    if n == 0:
        return DetectionMatch(truth_fibre=claimed.copy(), claimed=claimed)
    anchor = t.copy()
    if label is not None:
        label = np.asarray(label)
        h, w = label.shape
        ij = np.rint(c).astype(np.int64)
        inside = np.all(np.isfinite(c), axis=1) & (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        lab = np.full(n, -1, dtype=np.int64)
        lab[inside] = label[ij[inside, 1], ij[inside, 0]]
        lab[(lab < 0) | (lab >= F)] = -1
        claimed[:] = lab
        # label-region centroids stand in for truth positions that are not visible
        need = ~vis
        if need.any():
            flat = label.ravel()
            keep = (flat >= 0) & (flat < F)
            rr, cc = np.divmod(np.flatnonzero(keep), w)
            fl = flat[keep]
            cnt = np.bincount(fl, minlength=F)
            su = np.bincount(fl, cc, minlength=F)
            sv = np.bincount(fl, rr, minlength=F)
            with np.errstate(invalid="ignore", divide="ignore"):
                cen = np.column_stack([su / cnt, sv / cnt])
            anchor[need] = cen[need]
    if vis.any():
        d = np.linalg.norm(c[:, None, :] - t[None, vis, :], axis=2)
        j = np.argmin(d, axis=1)
        near = d[np.arange(n), j] <= radius_px
        fill = (claimed < 0) & near
        claimed[fill] = np.flatnonzero(vis)[j[fill]]
    truth = np.full(n, -1, dtype=np.int64)
    dist = np.where(claimed >= 0, np.linalg.norm(c - anchor[np.maximum(claimed, 0)], axis=1), np.inf)
    dist = np.nan_to_num(dist, nan=1e300)
    for i in np.argsort(dist, kind="stable"):
        f = claimed[i]
        if f >= 0 and not np.any(truth == f):
            truth[i] = f
    return DetectionMatch(truth_fibre=truth, claimed=claimed)


def countable_fibres(visible, label, truth_image, *, truth_uv_px=None, read_noise_e: float | None = None,
                     snr_min: float = 5.0, min_peak_fraction: float = 1e-3, min_area_px: int = 5) -> np.ndarray:
    """(F,) bool: the truth set of the module docstring (before detected fibres are added).

    visible : (F,) bool. label : (H, W). truth_image : (H, W, C) noise-free image (electrons when
    ``read_noise_e`` is given, any linear unit otherwise). truth_uv_px : (F, 2) for fibres with an
    empty label region.
    """
    vis = np.asarray(visible, dtype=bool)
    F = len(vis)
    label = np.asarray(label)
    img = np.asarray(truth_image)
    if img.ndim == 2:
        img = img[..., None]
    # the channel maximum in the image's own dtype, then float64: the same values (the conversion is exact
    # and monotonic) without a float64 copy of the whole (H, W, C) image
    peak_px = img.max(axis=2).astype(np.float64).ravel()
    flat = label.ravel()
    keep = (flat >= 0) & (flat < F)
    area = np.bincount(flat[keep], minlength=F)
    peak = np.zeros(F)
    np.maximum.at(peak, flat[keep], peak_px[keep])
    if truth_uv_px is not None:
        t = np.asarray(truth_uv_px, dtype=np.float64)
        h, w = label.shape
        for f in np.flatnonzero((area == 0) & vis):
            if np.all(np.isfinite(t[f])):
                i, j = int(np.clip(np.rint(t[f, 0]), 0, w - 1)), int(np.clip(np.rint(t[f, 1]), 0, h - 1))
                peak[f] = float(img[j, i].max())
    lit = vis | (area >= min_area_px)
    if read_noise_e is not None:
        strong = peak >= snr_min * np.sqrt(float(read_noise_e) ** 2 + np.maximum(peak, 0.0))
    else:
        top = peak[lit].max() if lit.any() else 0.0
        strong = peak >= min_peak_fraction * top
    return lit & strong & (peak > 0)


def decode_metrics(centroids_px, assigned_fibre, truth_uv_px, visible, label, countable, *,
                   radius_px: float = 2.0) -> tuple[DecodeMetrics, DetectionMatch]:
    """The paper's metrics of one decoded frame.

    centroids_px : (N, 2) detections; assigned_fibre : (N,) fibre assigned by identification (-1
    none); truth_uv_px, visible, label : the truth (see match_detections); countable : (F,) bool
    truth set (``countable_fibres``). Returns (DecodeMetrics, the DetectionMatch).
    """
    m = match_detections(centroids_px, truth_uv_px, visible, label, radius_px=radius_px)
    assigned = np.asarray(assigned_fibre, dtype=np.int64).reshape(-1)
    correct_det = m.truth_fibre >= 0
    truth_set = np.asarray(countable, dtype=bool).copy()
    truth_set[m.truth_fibre[correct_det]] = True
    T_da = len(assigned)
    T_dc = int(correct_det.sum())
    T_dm = int(truth_set.sum())
    T_ia = int((assigned >= 0).sum())
    T_ic = int(np.sum(correct_det & (assigned == m.truth_fibre)))
    return metrics_from_counts(T_da, T_dm, T_dc, T_ia, T_dm, T_ic), m


def score_against_truth(frame: FrameData, centroids_px, fibre_id) -> tuple[DecodeMetrics | None,
                                                                        DetectionMatch | None]:
    """The paper's metrics of a frame's decoding against its truth: centroids_px (N, 2) detections,
    fibre_id (N,) the fibre id identification gave each (-1 none). (None, None) when the frame has no
    truth spot positions (a real image, or a frame written without truth)."""
    if frame.truth is None or "u_px" not in frame.truth["spots"]:
        return None, None
    sp = frame.truth["spots"]
    truth_uv = np.stack([sp["u_px"], sp["v_px"]], axis=1).astype(np.float64)
    visible = np.asarray(sp["status"]) == "visible"
    sensor = frame.record.get("sensor") or {}
    read_noise = sensor.get("read_noise_e") if frame.meta.get("image_units", "").startswith("mean photo-electrons") \
        else None
    truth_img = frame.truth["image"] if frame.truth["image"] is not None else frame.image
    countable = countable_fibres(visible, frame.truth["label"], truth_img, truth_uv_px=truth_uv,
                                 read_noise_e=read_noise)
    # truth rows are fibre ids (slsim's spot table is one row per fibre, in id order); compare the
    # reference's ids, not its row indices (a calibration may lack fibres)
    return decode_metrics(centroids_px, fibre_id, truth_uv, visible, frame.truth["label"], countable)
