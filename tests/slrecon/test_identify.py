"""slrecon identification (paper Section 2.4 steps 1-5), reference pattern, geometry, metrics, frame I/O.

Most tests use exact synthetic geometry (slrecon.synthetic_pattern: a probe-like calibration and
ray-surface intersections, no renderer); one renders a clean 8-band plane frame with slsim.
"""
from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import CSV_PROVENANCE
from slrecon.decode import decode_frame
from slio.errors import InputError
from slio.filters import load_filter_set
from slrecon.geometry import Calibration, CalibrationError
from slrecon.identify import (Identification, Identifier, IdentifyOptions, delaunay_neighbours, fit_registration,
                              identify, neighbour_stacks, reject_epipolar, reject_inconsistent, stack_costs)
from slrecon.inputs import FrameFormatError, calibration_from_meta, read_frame
from slrecon.metrics import countable_fibres, decode_metrics, match_detections, metrics_from_counts
from slrecon.preprocess import colour_vectors
from slrecon.reference import ReferencePattern
from slrecon.synthetic_pattern import probe_calibration, spots_on_plane, spots_on_sphere

ROOT = Path(__file__).resolve().parents[2]


def _setup(filters="ms8", *, seed=0, **calib_kw):
    cal = Calibration.from_dict(probe_calibration(seed=seed, **calib_kw))
    F = load_filter_set(filters)
    return cal, F, ReferencePattern.from_calibration(cal, F)


def _spots(cal, F, surface, *, noise=0.01, jitter=0.2, drop=0.0, seed=0):
    """Detected-spot list from exact geometry: (uv (N, 2), colours (N, C), true fibre (N,))."""
    rng = np.random.default_rng(seed)
    uv, _, ok = surface(cal)
    fib = np.flatnonzero(ok)
    fib = fib[rng.random(fib.size) >= drop]
    u = uv[fib] + rng.normal(0, jitter, (fib.size, 2))
    col = colour_vectors(F.response(cal.centre_wavelength_nm[fib])) + rng.normal(0, noise, (fib.size, F.n_channels))
    return u, col, fib


def _plane(cal):
    return spots_on_plane(cal, [0.0, 0.0, 100.0], [0.3, 0.1, -1.0])


def _score(ident, truth):
    a = ident.fibre >= 0
    c = a & (ident.fibre == truth)
    return c.sum() / max(a.sum(), 1), c.sum() / max((truth >= 0).sum(), 1)


# --- step 1-2: Delaunay neighbours, clockwise stacks ----------------------------------------------------

def test_delaunay_neighbours_are_clockwise_in_image_coordinates():
    """Convention: u right, v DOWN; clockwise as displayed = increasing atan2(dv, du), i.e. west,
    north (-v), east, south; consecutive neighbours a, b have cross(a - s, b - s) > 0 in (u, v)."""
    centre = np.array([100.0, 100.0])
    ang = np.radians([0, 60, 120, 180, 240, 300])
    ring = centre + 20 * np.column_stack([np.cos(ang), np.sin(ang)])
    pts = np.vstack([centre, ring])
    nb = delaunay_neighbours(pts)
    order = nb[0]
    assert sorted(order.tolist()) == [1, 2, 3, 4, 5, 6]
    d = pts[order] - centre
    # starts just clockwise of west: the first is the upper-left one (v < centre), then up-right ...
    assert d[0, 0] < 0 and d[0, 1] < 0            # north-west (v up = negative)
    assert d[1, 0] > 0 and d[1, 1] < 0            # north-east
    assert d[2, 0] > 0 and abs(d[2, 1]) < 1e-9    # east
    assert d[3, 1] > 0 and d[3, 0] > 0            # south-east
    for a, b in zip(d, np.roll(d, -1, axis=0)):
        assert a[0] * b[1] - a[1] * b[0] > 0      # clockwise on screen (v down)
    # and the stack holds the neighbours' colours in that order
    colours = np.eye(7)
    np.testing.assert_array_equal(neighbour_stacks(colours, nb)[0], colours[order])


def test_delaunay_drops_edges_to_an_isolated_outlier_but_keeps_a_hole():
    _, _, ref = _setup()
    pts = ref.uv_px.copy()
    hole = 60                              # a missing spot: its neighbours get connected across it
    kept = np.delete(np.arange(len(pts)), hole)
    pts2 = np.vstack([pts[kept], [[pts[:, 0].min() - 400, pts[:, 1].mean()]]])  # far outlier
    nb = delaunay_neighbours(pts2)
    assert len(nb[-1]) == 0                # the outlier is connected to nothing
    spacing = np.median([np.linalg.norm(pts2[j] - pts2[i]) for i, n in enumerate(nb) for j in n])
    longest = max(np.linalg.norm(pts2[j] - pts2[i]) for i, n in enumerate(nb) for j in n)
    assert longest < 2.5 * spacing
    assert all(len(n) >= 2 for n in nb[:-1])


def test_stack_costs_find_the_cyclic_shift_and_allow_a_missing_neighbour():
    cost = np.where(np.eye(6) > 0, 0.0, 20.0)    # pairing cost: 0 iff same item (20: capped at 9)
    a = np.array([[2, 3, 4, 5, 0, 1]])            # the fibre's stack rotated by two
    b = np.array([[0, 1, 2, 3, 4, 5]])
    c, s = stack_costs(a, b, cost, cap=9.0)
    assert c[0] == 0.0 and s[0] == 6
    a_missing = np.array([[2, 3, 5, 0, 1, -1]])   # neighbour 4 not detected
    c, s = stack_costs(a_missing, b, cost, cap=9.0)
    assert c[0] == pytest.approx(4.5) and s[0] == 5  # one gap at cap / 2
    a_wrong = np.array([[5, 4, 3, 2, 1, 0]])      # reversed (anticlockwise) order matches badly
    c_wrong, _ = stack_costs(a_wrong, b, cost, cap=9.0)
    assert c_wrong[0] > 9.0


# --- identification on exact geometry ---------------------------------------------------------------------

def test_local_registration_is_the_least_squares_map():
    """fit_registration's closed forms against a general least-squares solver: the affine map of
    >= 3 spread points (lstsq of [src 1] -> dst), the similarity (lstsq for c, s, tx, ty) of 2
    points or of collinear ones (too thin a spread to fix an affine's second axis), none for one
    point. Tolerance 1e-9 of the coefficients' size: rounding of the 2 x 2 normal equations
    (measured <= 1.1e-14 relative on 2000 random sets)."""
    rng = np.random.default_rng(5)
    for k in range(1, 9):
        for spread in ((30.0, 25.0), (30.0, 0.0)):  # 2-D spread, and collinear (on the u axis)
            src = rng.normal(size=(k, 2)) * spread + 300.0
            dst = src @ np.array([[1.1, 0.2], [-0.15, 0.9]]) + [12.0, -7.0] + rng.normal(size=(k, 2))
            T, kind = fit_registration(src, dst)
            if k == 1:
                assert T is None and kind == 2
                continue
            sv = np.linalg.svd(src - src.mean(axis=0), compute_uv=False)
            if k >= 3 and sv[1] >= 0.35 * sv[0] and sv[1] > 1e-9:  # the rule, stated with numpy's SVD
                ref, *_ = np.linalg.lstsq(np.column_stack([src, np.ones(k)]), dst, rcond=None)
                assert kind == 0
                np.testing.assert_allclose(T, ref.T, rtol=0, atol=1e-9 * np.abs(ref).max())
            else:
                X = np.zeros((2 * k, 4))  # (u', v') = (c u - s v + tx, s u + c v + ty)
                X[0::2] = np.column_stack([src[:, 0], -src[:, 1], np.ones(k), np.zeros(k)])
                X[1::2] = np.column_stack([src[:, 1], src[:, 0], np.zeros(k), np.ones(k)])
                (c, s_, tx, ty), *_ = np.linalg.lstsq(X, dst.ravel(), rcond=None)
                assert kind == 1
                np.testing.assert_allclose(T, [[c, -s_, tx], [s_, c, ty]], rtol=0, atol=1e-9 * max(abs(tx), abs(ty)))


@pytest.mark.parametrize("filters", ["ms8", "rgb"])
def test_identify_tilted_plane_with_missing_spots(filters):
    cal, F, ref = _setup(filters)
    uv, col, truth = _spots(cal, F, _plane, noise=0.02, drop=0.1, seed=3)
    ident = identify(uv, col, ref, colour_sigma=np.full(len(uv), 0.02 * np.sqrt(F.n_channels)))
    pre, sen = _score(ident, truth)
    assert pre == 1.0 and sen >= 0.95
    assert np.all((ident.confidence >= 0) & (ident.confidence <= 1))
    assert np.all(ident.confidence[ident.fibre >= 0] >= 0.9) and np.all(ident.confidence[ident.fibre < 0] == 0)
    np.testing.assert_array_equal(ident.fibre_id[ident.fibre >= 0], ref.fibre_id[ident.fibre[ident.fibre >= 0]])


def test_identify_sphere_and_false_spots():
    cal, F, ref = _setup("ms8", seed=1)
    uv, col, truth = _spots(cal, F, lambda c: spots_on_sphere(c, [28.0, 0.0, 135.0], 35.0), noise=0.02, seed=1)
    rng = np.random.default_rng(5)
    fake_uv = uv[rng.integers(0, len(uv), 12)] + rng.normal(0, 40, (12, 2))
    fake_col = rng.random((12, F.n_channels))     # clutter with random colours
    ident = identify(np.vstack([uv, fake_uv]), np.vstack([col, fake_col]), ref,
                     colour_sigma=np.full(len(uv) + 12, 0.05))
    pre, sen = _score(ident, np.concatenate([truth, -np.ones(12, int)]))
    assert pre == 1.0 and sen >= 0.95
    assert np.all(ident.fibre[len(uv):] == -1)


def test_propagation_identifies_what_seeds_leave():
    """From 3 seeds only (one round), propagation by local registration identifies (almost) every
    spot, all correctly, with either registration model."""
    cal, F, ref = _setup("rgb", seed=2)
    uv, col, truth = _spots(cal, F, _plane, noise=0.02, seed=2)
    opts = IdentifyOptions(max_seeds=3, max_rounds=1)
    for reg in ("image", "depth"):
        ident = identify(uv, col, ref, colour_sigma=np.full(len(uv), 0.035), options=opts, registration=reg)
        pre, sen = _score(ident, truth)
        assert np.sum(ident.stage == 1) == 3
        assert pre == 1.0 and sen >= 0.95


def test_split_spots_go_to_the_brighter_piece():
    """A beam cut by an occluding edge: a second, dimmer piece of the same colour on the same
    epipolar line (along u, half a spacing away). The full identification keeps the fibre on the
    spot at the beam's position; and when the dim piece holds the fibre (as propagation can leave
    it on a torn neighbourhood), step 4b hands it to the brighter piece."""
    cal, F, ref = _setup("ms8")
    uv, col, truth = _spots(cal, F, _plane, noise=0.005)
    pieces = np.arange(10, 110, 10)
    n = len(uv)
    U = np.vstack([uv, uv[pieces] + np.array([16.0, 0.0])])
    Cc = np.vstack([col, col[pieces]])
    inten = np.concatenate([np.ones(n), np.full(len(pieces), 0.4)])
    ident = identify(U, Cc, ref, intensity=inten)
    np.testing.assert_array_equal(ident.fibre[:n], truth)
    assert np.all(ident.fibre[n:] == -1)
    identifier = Identifier(U, Cc, ref)  # colour sigma: the options' floor, 0.01 rad
    for s in range(n):
        identifier.assign(s if s not in pieces else n + int(np.flatnonzero(pieces == s)[0]), truth[s], 1.0, 2)
    assert identifier.resolve_splits(inten) == len(pieces)
    split = identifier.identification()
    np.testing.assert_array_equal(split.fibre[:n], truth)
    assert np.all(split.fibre[n:] == -1)


def test_identification_needs_the_epipolar_constraint_not_only_colour():
    """Every spot given its fibre's exact colour but shifted onto another fibre's epipolar line
    (by a whole row) cannot be identified as its own fibre."""
    cal, F, ref = _setup("ms8")
    uv, col, truth = _spots(cal, F, _plane, noise=0.0, jitter=0.0)
    shifted = uv + np.array([0.0, 30.0])           # ~one hexagon row down (rows are ~26 px apart)
    ident = identify(shifted, col, ref)
    assert not np.any((ident.fibre == truth) & (ident.fibre >= 0))


def test_epipolar_rejection_removes_a_wrong_assignment():
    cal, F, ref = _setup("ms8")
    uv, col, truth = _spots(cal, F, _plane, noise=0.005)
    ident = identify(uv, col, ref)
    assert np.all(ident.fibre == truth)
    d = cal.epipolar_distance(uv)
    s = 40
    wrong = int(np.argmax(d[s]))                   # the fibre whose epipolar curve is farthest from spot s
    assert d[s, wrong] > 20
    fibre = ident.fibre.copy()
    fibre[s] = wrong
    bad = Identification(fibre=fibre, fibre_id=fibre.copy(), confidence=ident.confidence.copy(),
                         stage=ident.stage.copy())
    out = reject_epipolar(bad, uv, ref, tol_px=4.0)
    assert out.fibre[s] == -1 and out.confidence[s] == 0
    keep = np.arange(len(uv)) != s
    np.testing.assert_array_equal(out.fibre[keep], ident.fibre[keep])


def test_registration_rejection_removes_a_same_line_swap():
    """A wrong fibre on the spot's own epipolar line passes the epipolar test; the local registration
    of its identified neighbourhood (step 5, leave-one-out) removes it."""
    cal, F, ref = _setup("ms8")
    uv, col, truth = _spots(cal, F, _plane, noise=0.005)
    ident = identify(uv, col, ref)
    d = cal.epipolar_distance(uv)
    s = 40
    same_line = [f for f in np.flatnonzero(d[s] < 2.0) if f != truth[s] and f not in truth[ident.neighbours[s]]]
    fibre = ident.fibre.copy()
    fibre[s] = same_line[0]
    bad = Identification(fibre=fibre, fibre_id=fibre.copy(), confidence=ident.confidence.copy(),
                         stage=ident.stage.copy(), neighbours=ident.neighbours)
    out = reject_inconsistent(bad, uv, ref)
    assert out.fibre[s] == -1
    assert np.sum(out.fibre >= 0) >= len(uv) - 2   # the correct ones stay (at most one collateral)


def test_identify_edge_cases():
    cal, F, ref = _setup("ms8")
    empty = identify(np.zeros((0, 2)), np.zeros((0, 8)), ref)
    assert empty.fibre.shape == (0,) and empty.n_identified == 0
    uv, col, truth = _spots(cal, F, _plane, noise=0.0, jitter=0.0)
    two = identify(uv[:2], col[:2], ref)            # too few spots for neighbourhoods: nothing asserted
    assert two.fibre.shape == (2,)
    with pytest.raises(ValueError, match="channels"):
        identify(uv, col[:, :3], ref)


# --- reference and geometry ---------------------------------------------------------------------------------

def test_reference_positions_and_colours():
    calib = probe_calibration(distortion=(-0.15, 0.02, 0.0, 0.0, 0.0))
    cal = Calibration.from_dict(calib)
    F = load_filter_set("ms8")
    ref = ReferencePattern.from_calibration(calib, F, plane_z_mm=120.0)
    import cv2

    c, d = np.array(calib["projector_centre_mm"]), np.array(calib["ray_direction"])
    pts = c + ((120.0 - c[2]) / d[:, 2])[:, None] * d
    uv, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.array(calib["K"]),
                              np.array(calib["distortion"]))
    np.testing.assert_allclose(ref.uv_px, uv.reshape(-1, 2), atol=1e-9)
    # colour = normalised filter response at the centre wavelength (gaussian bands of spectra/ms8_filters.toml)
    lam = cal.centre_wavelength_nm
    T = np.stack([0.9 * np.exp(-np.log(2) * (2 * (lam - c0) / 50.0) ** 2) for c0 in range(440, 721, 40)], axis=1)
    np.testing.assert_allclose(ref.colour, T / np.linalg.norm(T, axis=1, keepdims=True), atol=2e-3)
    # from a labelled image: each fibre's measured colour
    h, w = 60, 80
    label = -np.ones((h, w), dtype=np.int16)
    image = np.zeros((h, w, 8), dtype=np.float32)
    label[10:14, 10:14] = 5
    image[10:14, 10:14] = np.arange(1, 9)
    lab = ReferencePattern.from_labelled_image(cal, image, label, channel_scale=np.full(8, 2.0))
    np.testing.assert_allclose(lab.colour[5], np.arange(1, 9) / np.linalg.norm(np.arange(1, 9)))
    assert not np.any(lab.colour[6])             # absent from the image: no colour (never matched)
    assert lab.valid[5] and not lab.valid[6]


def test_epipolar_distance_with_distortion_is_zero_on_the_ray():
    cal = Calibration.from_dict(probe_calibration(distortion=(-0.15, 0.02, 0.001, -0.001, 0.0)))
    pts = cal.ray_points_at_depth([37.0, 83.0, 151.0, 390.0], [3, 70])  # (2, 4, 3)
    uv = cal.project(pts.reshape(-1, 3))
    d, z = cal.epipolar_distance(uv, fibres=None, return_depth=True)
    idx = np.repeat([3, 70], 4)
    assert np.all(d[np.arange(8), idx] < 0.05)
    np.testing.assert_allclose(z[np.arange(8), idx], np.tile([37.0, 83.0, 151.0, 390.0], 2), rtol=0.02)
    # triangulation gives the points back
    p, gap = cal.triangulate(uv, idx)
    np.testing.assert_allclose(p, pts.reshape(-1, 3), atol=1e-6 * 400)
    assert np.all(gap < 1e-6)


def test_windowed_epipolar_search_equals_the_whole_polyline(monkeypatch):
    """The windowed search (segments around the spot's projection on the chord) gives the whole
    polyline's distance and depth: exactly where the distance is within the window (here every pair,
    as the curves are near-straight), never less anywhere."""
    import slrecon.geometry as geometry

    cal = Calibration.from_dict(probe_calibration(distortion=(-0.15, 0.02, 0.001, -0.001, 0.0)))
    rng = np.random.default_rng(1)
    on_rays = cal.project(cal.ray_points_at_depth([60.0, 140.0]).reshape(-1, 3))
    uv = np.vstack([np.column_stack([rng.uniform(0, 1024, 60), rng.uniform(0, 768, 60)]),
                    on_rays + rng.normal(0.0, 2.0, on_rays.shape)])
    d, z = cal.epipolar_distance(uv, return_depth=True)
    monkeypatch.setattr(geometry, "EPIPOLAR_WINDOW", 10**6)  # every segment of every curve
    d_all, z_all = cal.epipolar_distance(uv, return_depth=True)
    near = d_all <= 30.0  # < 3 segments of >= 21 px: inside the window, must be exact
    assert near.sum() > 500
    np.testing.assert_allclose(d[near], d_all[near], rtol=0, atol=1e-9)
    np.testing.assert_allclose(z[near], z_all[near], rtol=1e-12)
    assert np.all(d >= d_all - 1e-9)


def test_calibration_errors_name_the_field():
    good = probe_calibration()
    for key, value, match in [("K", [[1, 0], [0, 1]], "K: expected shape"),
                              ("ray_direction", [[0, 0, 1]] * 3 + [[0, 0, 0]], "zero-length"),
                              ("projector_centre_mm", "x", "projector_centre_mm")]:
        bad = dict(good, **{key: value})
        with pytest.raises(CalibrationError, match=match):
            Calibration.from_dict(bad)
    with pytest.raises(CalibrationError, match="K: missing"):
        Calibration.from_dict({k: v for k, v in good.items() if k != "K"})


# --- filters ------------------------------------------------------------------------------------------------

def test_filter_sets_resolve_without_slsim(tmp_path):
    rgb = load_filter_set("rgb")
    assert rgb.names == ("blue", "green", "red")
    assert rgb.wavelength_nm[np.argmax(rgb.transmission[0])] < rgb.wavelength_nm[np.argmax(rgb.transmission[2])]
    ms8 = load_filter_set("ms8")
    assert ms8.n_channels == 8
    i = np.argmin(np.abs(ms8.wavelength_nm - 465.0))  # 440 nm band at its half width (440 + 25)
    assert ms8.transmission[0, i] == pytest.approx(0.45, rel=1e-6)
    csv = tmp_path / "f.csv"
    csv.write_text(CSV_PROVENANCE + "wavelength_nm,a,b\n400,1,0\n500,0.5,0.5\n600,0,1\n")
    c = load_filter_set(str(csv))
    assert c.names == ("a", "b")
    np.testing.assert_allclose(c.response([450.0]), [[0.75, 0.25]])
    (tmp_path / "bad.csv").write_text(CSV_PROVENANCE + "wavelength_nm,a\n400,1\n500,x\n")
    with pytest.raises(InputError, match=r"bad.csv: line 7, column a"):
        load_filter_set(str(tmp_path / "bad.csv"))


# --- metrics on hand-made cases -----------------------------------------------------------------------------

def _hand_case():
    """4 fibres. Label image: fibre 0 around (10, 10), fibre 1 around (30, 10), fibre 2 around
    (50, 10); fibre 3 visible at (70, 30) but not in the label image (e.g. tiny)."""
    label = -np.ones((40, 80), dtype=np.int16)
    label[7:14, 7:14] = 0
    label[7:14, 27:34] = 1
    label[7:14, 47:54] = 2
    truth_uv = np.array([[10.0, 10.0], [30.0, 10.0], [50.0, 10.0], [70.0, 30.0]])
    visible = np.array([True, True, True, True])
    return label, truth_uv, visible


def test_metrics_hand_computed():
    label, truth_uv, visible = _hand_case()
    det = np.array([[10.4, 9.8],     # in fibre 0's region                -> correct detection of 0
                    [12.6, 12.9],    # also in fibre 0's region (farther)  -> duplicate: false detection
                    [30.2, 10.1],    # fibre 1
                    [71.5, 30.5],    # within 2 px of fibre 3's truth (no label) -> correct
                    [60.0, 30.0]])   # nothing there                       -> false
    assigned = np.array([0, 0, 2, 3, 1])   # spot 0 right, 1 a dup, 2 wrong id (1 is true), 3 right, 4 on a false det
    countable = np.array([True, True, True, True])   # fibre 2 is countable but not detected
    m, match = decode_metrics(det, assigned, truth_uv, visible, label, countable)
    np.testing.assert_array_equal(match.truth_fibre, [0, -1, 1, 3, -1])
    np.testing.assert_array_equal(match.claimed, [0, 0, 1, 3, -1])
    # T_da = 5, T_dm = 4, T_dc = 3; T_ia = 5, T_im = 4, T_ic = 2 (spots 0 and 3)
    assert (m.T_da, m.T_dm, m.T_dc, m.T_ia, m.T_im, m.T_ic) == (5, 4, 3, 5, 4, 2)
    assert m.sen_d == pytest.approx(3 / 4) and m.pre_d == pytest.approx(3 / 5)
    assert m.sen_i == pytest.approx(2 / 4) and m.pre_i == pytest.approx(2 / 5)
    # an unassigned spot is not in T_ia
    m2, _ = decode_metrics(det, np.array([0, -1, 1, 3, -1]), truth_uv, visible, label, countable)
    assert (m2.T_ia, m2.T_ic) == (3, 3) and m2.pre_i == 1.0 and m2.sen_i == pytest.approx(3 / 4)
    # a correctly detected fibre outside the countable set joins the truth set (Sen <= 1)
    m3, _ = decode_metrics(det, assigned, truth_uv, visible, label, np.array([False, True, True, False]))
    assert m3.T_dm == 4
    # far from everything: 2.5 px from fibre 3's truth and no label -> false detection
    m4, match4 = decode_metrics(np.array([[72.5, 30.0]]), np.array([3]), truth_uv, visible, label, countable)
    assert match4.truth_fibre[0] == -1 and (m4.T_dc, m4.T_ic) == (0, 0)
    assert np.isnan(metrics_from_counts(0, 0, 0, 0, 0, 0).sen_d)


def test_countable_fibres_signal_criterion():
    label, truth_uv, visible = _hand_case()
    img = np.zeros((40, 80, 2))
    img[label == 0, 0] = 1000.0    # strong: 1000 >= 5 sqrt(12^2 + 1000)
    img[label == 1, 1] = 30.0      # weak: 30 < 5 sqrt(144 + 30) = 66
    img[label == 2, 0] = 70.0      # just below: 70 < 5 sqrt(144 + 70) = 73.1
    img[30, 70, 1] = 500.0         # fibre 3: no label region, read at its truth position
    c = countable_fibres(visible, label, img, truth_uv_px=truth_uv, read_noise_e=12.0)
    np.testing.assert_array_equal(c, [True, False, False, True])
    c2 = countable_fibres(visible, label, img, truth_uv_px=truth_uv, read_noise_e=None)  # noise-free: 1e-3 of the top
    np.testing.assert_array_equal(c2, [True, True, True, True])
    vis = np.array([True, True, True, False])  # not visible and no label region: not lit
    assert not countable_fibres(vis, label, img, truth_uv_px=truth_uv)[3]


def test_match_is_one_to_one_by_distance():
    label, truth_uv, visible = _hand_case()
    det = np.array([[31.5, 11.0], [30.1, 10.0], [29.0, 12.5]])  # three in fibre 1's region
    m = match_detections(det, truth_uv, visible, label)
    np.testing.assert_array_equal(m.truth_fibre, [-1, 1, -1])


# --- frames: I/O and the acceptance on a rendered clean 8-band plane -------------------------------------------

@pytest.fixture(scope="session")
def clean_ms8_frame(tmp_path_factory) -> Path:
    """The plane scene, 8 bands, noise-free (no sensor), 1024 x 768 at 4 spp (~5 s)."""
    out = tmp_path_factory.mktemp("identify") / "plane_ms8"
    subprocess.run([sys.executable, "-m", "slsim.cli", "render", str(ROOT / "scenes" / "plane.toml"), "--camera", "ms8",
                    "--spp", "4", "--out", str(out)], check=True, cwd=ROOT, capture_output=True)
    return out


def test_clean_ms8_plane_frame_identification(clean_ms8_frame):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = decode_frame(clean_ms8_frame, method="ncut")
    m = res.metrics
    assert m is not None and m.T_dm >= 120
    assert m.pre_i >= 0.99 and m.sen_i >= 0.90
    assert m.sen_d >= 0.95 and m.pre_d >= 0.98
    # the estimated wavelengths of the identified spots agree with their fibres' within a few nm
    ok = res.identification.fibre >= 0
    lam = res.reference.wavelength_nm[res.identification.fibre[ok]]
    assert np.median(np.abs(res.wavelength_nm[ok] - lam)) < 2.0


def test_read_frame_and_calibration(clean_ms8_frame, tmp_path):
    fd = read_frame(clean_ms8_frame)
    assert fd.source == "image" and fd.image.shape == (768, 1024, 8) and fd.image.dtype == np.float32
    np.testing.assert_array_equal(fd.channel_scale, np.ones(8))
    assert fd.truth is not None and fd.truth["label"].shape == (768, 1024)
    cal = calibration_from_meta(fd.meta)
    assert cal.n_fibres == 127 and cal.centre_wavelength_nm.shape == (127,)
    with pytest.raises(CalibrationError, match="calibration: missing"):
        calibration_from_meta({"record": {}})
    with pytest.raises(FrameFormatError, match="not a directory"):
        read_frame(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FrameFormatError, match=r"frame.json: not found"):
        read_frame(tmp_path / "empty")
    (tmp_path / "empty" / "frame.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(FrameFormatError, match=r"frame.json: format"):
        read_frame(tmp_path / "empty")
