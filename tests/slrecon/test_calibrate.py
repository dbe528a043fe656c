"""slrecon.calibrate and the calibration file, on synthetic board poses (no renderer).

The board images are drawn exactly: the checkerboard's squares (edges subdivided, so lens
distortion bends them) projected with cv2.projectPoints, filled at 8x resolution and box-filtered
down to 320 x 240 (area coverage anti-aliasing), plus Gaussian noise. The SL spots are the known
rays of a probe-like calibration (slrecon.synthetic_pattern) intersected with each board plane
and projected, plus centroid noise.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from slrecon.calibrate import (BoardPose, CalibrationInputError, CalibrationWarning, CameraCalibration,
                               Checkerboard, PoseSpots, ProjectorCalibrationOptions, back_project_to_plane,
                               calibrate_camera, calibrate_projector, calibration_from_results, fit_line_tls,
                               truth_calibration)
from slrecon.cli import main
from slio.filters import load_filter_set
from slrecon.geometry import Calibration, CalibrationError, load_calibration, save_calibration
from slrecon.synthetic import render_spots
from slrecon.synthetic_pattern import probe_calibration, spots_on_plane

W, H = 320, 240
F_PX = 0.5 * W / np.tan(np.radians(30.0))  # 60 deg horizontal field of view, as the project's camera
K_TRUE = np.array([[F_PX, 0.0, W / 2 - 0.5], [0.0, F_PX, H / 2 - 0.5], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.15, 0.02, 0.0, 0.0, 0.0])  # the icx204_endoscope camera's barrel distortion
BOARD = Checkerboard(inner_corners=(9, 6), square_mm=6.0)
# (rotation about x, y, z in deg, board origin in mm): 75-130 mm from the camera, tilted up to 25 deg
POSES = [((5, -20, 0), (-18, -10, 100)), ((-20, 10, 5), (-20, -14, 80)), ((15, 15, -5), (-25, -20, 120)),
         ((-10, -25, 10), (-15, -12, 90)), ((25, 5, 0), (-25, -8, 110)), ((0, 20, -10), (-20, -16, 130)),
         ((-25, 0, 3), (-22, -20, 75))]
NOISE_DN = 2.0        # image noise on a 20-230 DN board: ~0.08 px RMS corner noise after cornerSubPix
SPOT_NOISE_PX = 0.1   # SL centroid noise, px (a decoded spot centroid is good to ~0.1 px)


def _pose(k: int) -> tuple[np.ndarray, np.ndarray]:
    angles, t = POSES[k]
    return cv2.Rodrigues(np.radians(np.asarray(angles, dtype=np.float64)))[0], np.asarray(t, dtype=np.float64)


def board_image(R, t, *, noise_dn=NOISE_DN, rng=None, board=BOARD, K=K_TRUE, dist=DIST_TRUE, ss=8) -> np.ndarray:
    """(H, W) float32 white-light image of the board (one square of white margin) on a grey background;
    a hollow board's dark squares are frames around a white hole (``board.hollow_fraction``)."""
    cols, rows = board.inner_corners
    s = board.square_mm
    rv = cv2.Rodrigues(R)[0]

    def poly(x0, y0, x1, y1, n=8):
        e = np.linspace(0.0, 1.0, n, endpoint=False)
        xs = np.concatenate([x0 + (x1 - x0) * e, np.full(n, x1), x1 - (x1 - x0) * e, np.full(n, x0)])
        ys = np.concatenate([np.full(n, y0), y0 + (y1 - y0) * e, np.full(n, y1), y1 - (y1 - y0) * e])
        uv, _ = cv2.projectPoints(np.column_stack([xs, ys, np.zeros_like(xs)]), rv, t, K, dist)
        # pixel centre u of the 320 x 240 image is ss u + (ss - 1) / 2 at 8x; 4 fractional bits
        return np.round((uv.reshape(-1, 2) * ss + (ss - 1) / 2) * 16).astype(np.int32)

    hi = np.full((H * ss, W * ss), 60, np.uint8)
    cv2.fillPoly(hi, [poly(-2 * s, -2 * s, (cols + 1) * s, (rows + 1) * s)], 230, cv2.LINE_8, 4)
    black = [poly(i * s, j * s, (i + 1) * s, (j + 1) * s) for j in range(-1, rows) for i in range(-1, cols)
             if (i + j) % 2 == 0]
    cv2.fillPoly(hi, black, 20, cv2.LINE_8, 4)
    if board.hollow_fraction > 0:
        a = (1.0 - board.hollow_fraction) / 2 * s  # width of the dark frame
        holes = [poly(i * s + a, j * s + a, (i + 1) * s - a, (j + 1) * s - a) for j in range(-1, rows)
                 for i in range(-1, cols) if (i + j) % 2 == 0]
        cv2.fillPoly(hi, holes, 230, cv2.LINE_8, 4)
    img = cv2.resize(hi.astype(np.float32), (W, H), interpolation=cv2.INTER_AREA)
    rng = np.random.default_rng(0) if rng is None else rng
    return np.clip(img + rng.normal(0.0, noise_dn, img.shape), 0, 255).astype(np.float32)


def probe() -> Calibration:
    """The probe whose rays are to be found: centre 25 mm beside the camera, 12.5 deg toe-in."""
    return Calibration.from_dict(probe_calibration(image_size_px=(W, H), centre_mm=(25.0, 0.0, 0.0),
                                                   distortion=tuple(DIST_TRUE)))


def pose_spots(truth: Calibration, name: str, R, t, rng, *, board=BOARD) -> PoseSpots:
    """The visible spots that fall on the board (inside its white margin), with centroid noise."""
    uv, X, inside = spots_on_plane(truth, t, R[:, 2])
    b = (np.nan_to_num(X) - t) @ R
    cols, rows = board.inner_corners
    s = board.square_mm
    on = inside & (b[:, 0] > -2 * s) & (b[:, 0] < (cols + 1) * s) & (b[:, 1] > -2 * s) & (b[:, 1] < (rows + 1) * s)
    return PoseSpots(name=name, uv_px=uv[on] + rng.normal(0.0, SPOT_NOISE_PX, (on.sum(), 2)),
                     fibre_id=truth.fibre_id[on])


@pytest.fixture(scope="module")
def images() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    return {f"pose{k}": board_image(*_pose(k), rng=rng) for k in range(len(POSES))}


@pytest.fixture(scope="module")
def camera(images) -> CameraCalibration:
    return calibrate_camera(images, BOARD)


@pytest.fixture(scope="module")
def spots() -> list[PoseSpots]:
    truth, rng = probe(), np.random.default_rng(5)
    return [pose_spots(truth, f"pose{k}", *_pose(k), rng) for k in range(len(POSES))]


def _angle_deg(a, b) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


# --- camera ----------------------------------------------------------------------------------------------

def test_camera_calibration_recovers_intrinsics_and_board_planes(camera):
    # 7 poses, ~0.08 px corner noise: measured focal error 0.1 %, principal point 0.3-0.4 px (a
    # principal-point error trades against the board tilts). Asserted: the acceptance
    # figures (focal 0.5 %, principal point 2 px), and 0.5 deg / 0.5 mm on the board planes.
    assert camera.skipped == () and len(camera.poses) == len(POSES)
    assert camera.rms_px < 0.15
    assert all(p.rms_px < 0.2 for p in camera.poses)
    np.testing.assert_allclose(np.diag(camera.K)[:2], [F_PX, F_PX], rtol=0.005)
    np.testing.assert_allclose(camera.K[:2, 2], K_TRUE[:2, 2], atol=2.0)
    assert abs(camera.distortion[0] - DIST_TRUE[0]) < 0.03
    for p in camera.poses:
        R, t = _pose(int(p.name[4:]))
        # the board's corner order may come out rotated by 180 deg: compare the planes, not the frames
        assert np.degrees(np.arccos(min(1.0, abs(float(p.normal @ R[:, 2]))))) < 0.5
        assert abs(abs(p.distance_mm) - abs(float(R[:, 2] @ t))) < 0.5


def test_hollow_checkerboard_calibrates_as_well():
    # The paper's "hollow" board (dark squares are frames around a white hole of half the square's
    # side). The refinement window is bounded by the frame width: measured RMS 0.105 px, focal
    # error 0.1 %, principal point 0.2 px (a window reaching the holes' edges gives ~0.15 px
    # and a 0.6-1.2 px principal-point error). Asserted: focal 0.5 %, principal point 1 px.
    hollow = Checkerboard(inner_corners=(9, 6), square_mm=6.0, hollow_fraction=0.5)
    rng = np.random.default_rng(1)
    cam = calibrate_camera({f"pose{k}": board_image(*_pose(k), rng=rng, board=hollow) for k in range(len(POSES))},
                           hollow)
    assert cam.skipped == () and cam.rms_px < 0.15
    np.testing.assert_allclose(np.diag(cam.K)[:2], [F_PX, F_PX], rtol=0.005)
    np.testing.assert_allclose(cam.K[:2, 2], K_TRUE[:2, 2], atol=1.0)


def test_board_not_found_is_warned_by_name_and_skipped(images):
    blank = np.full((H, W), 128.0, np.float32) + np.random.default_rng(2).normal(0, 2, (H, W)).astype(np.float32)
    with pytest.warns(CalibrationWarning, match=r"blank_pose: checkerboard \(9x6 inner corners\) not found"):
        cam = calibrate_camera({**images, "blank_pose": blank}, BOARD)
    assert cam.skipped == ("blank_pose",) and cam.pose("blank_pose") is None and len(cam.poses) == len(POSES)


def test_too_few_poses_is_an_error_naming_the_poses(images):
    blank = np.full((H, W), 128.0, np.float32)
    few = {"pose0": images["pose0"], "pose1": images["pose1"], "empty": blank}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CalibrationWarning)
        with pytest.raises(CalibrationInputError, match=r"2 usable pose\(s\) \(pose0, pose1\), need >= 3; "
                                                        r"board not found in: empty"):
            calibrate_camera(few, BOARD)


def test_board_definition_is_validated():
    with pytest.raises(CalibrationInputError, match="inner_corners"):
        Checkerboard(inner_corners=(6, 6), square_mm=5.0)  # square: orientation ambiguous
    with pytest.raises(CalibrationInputError, match="square_mm"):
        Checkerboard(inner_corners=(9, 6), square_mm=0.0)
    with pytest.raises(CalibrationInputError, match="hollow_fraction"):
        Checkerboard(inner_corners=(9, 6), square_mm=5.0, hollow_fraction=1.0)


# --- projector -------------------------------------------------------------------------------------------

def test_line_fit_and_back_projection_are_exact_without_noise():
    d = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    p = np.array([3.0, 4.0, 5.0]) + np.outer([10.0, 50.0, 90.0], d)
    m, dd, rms = fit_line_tls(p)
    assert rms < 1e-12 and abs(dd @ d) == pytest.approx(1.0, abs=1e-12) and dd[2] > 0
    R, t = _pose(0)
    X = t + R @ np.array([12.0, 7.0, 0.0])
    uv, _ = cv2.projectPoints(X[None], np.zeros(3), np.zeros(3), K_TRUE, DIST_TRUE)
    pose = BoardPose("p", R, t, np.zeros((0, 2)), 0.0)
    np.testing.assert_allclose(back_project_to_plane(uv.reshape(1, 2), K_TRUE, DIST_TRUE, pose)[0], X, atol=1e-6)


def test_projector_calibration_recovers_centre_and_rays(camera, spots):
    truth = probe()
    pc = calibrate_projector(camera, spots, fibre_ids=truth.fibre_id)
    assert pc.uncalibrated_fibres == {} and len(pc.fibre_id) == 127 and pc.n_rejected_points == 0
    err_deg = _angle_deg(pc.ray_direction, truth.ray_direction[truth.ray_index(pc.fibre_id)])
    # Measured: centre 0.04 mm, median ray error 0.09 deg. The ray directions are in the camera
    # frame, so they inherit the camera's error (0.3 px principal point / 277 px = 0.06 deg at
    # 320 x 240; 3x smaller at 1024 x 768). Asserted with ~2x margin.
    assert np.linalg.norm(pc.centre_mm - truth.projector_centre_mm) < 0.2
    assert np.median(err_deg) < 0.15 and err_deg.max() < 0.3
    # 0.1 px centroid noise on the board points is ~0.04 mm at 100 mm
    assert pc.centre_fit_rms_mm < 0.1 and np.all(pc.ray_n_poses >= 6)


def test_projector_calibration_with_the_true_camera_is_limited_by_centroid_noise(spots):
    truth = probe()
    poses = []
    for k in range(len(POSES)):
        R, t = _pose(k)
        poses.append(BoardPose(f"pose{k}", R, t, np.zeros((0, 2)), 0.0))
    cam = CameraCalibration(K=K_TRUE, distortion=DIST_TRUE, image_size_px=(W, H), rms_px=0.0, poses=tuple(poses))
    pc = calibrate_projector(cam, spots)
    err_deg = _angle_deg(pc.ray_direction, truth.ray_direction[truth.ray_index(pc.fibre_id)])
    # measured: centre 0.011 mm, median 0.011 deg (0.1 px noise, 7 poses over 75-130 mm)
    assert np.linalg.norm(pc.centre_mm - truth.projector_centre_mm) < 0.05
    assert np.median(err_deg) < 0.03


def test_fibres_seen_on_too_few_poses_are_reported_not_invented(camera, spots):
    # fibre 5 only on pose0, fibre 7 never; the others on all 7 poses
    cut = [PoseSpots(s.name, s.uv_px[keep], s.fibre_id[keep]) for s in spots
           for keep in [~np.isin(s.fibre_id, [7] if s.name == "pose0" else [5, 7])]]
    with pytest.warns(CalibrationWarning, match=r"2 fibre\(s\) get no ray: 2 seen on fewer than 2 poses: "
                                                r"5 \(1 poses\), 7 \(0 poses\)"):
        pc = calibrate_projector(camera, cut, fibre_ids=np.arange(127))
    assert pc.uncalibrated_fibres == {5: 1, 7: 0}
    assert 5 not in pc.fibre_id and 7 not in pc.fibre_id and len(pc.fibre_id) == 125
    cal = calibration_from_results(camera, pc)
    assert list(cal.ray_index([5, 7, 0])[:2]) == [-1, -1]
    assert cal.quality["uncalibrated_fibres"] == [{"fibre_id": 5, "n_poses": 1}, {"fibre_id": 7, "n_poses": 0}]
    with pytest.raises(CalibrationInputError, match="min_poses: a ray needs >= 2 poses"):
        ProjectorCalibrationOptions(min_poses=1)


def test_a_fibre_seen_only_at_one_distance_gets_no_ray(camera, spots):
    # fibre 9 only on pose0 and pose4 (board 100 and 110 mm away, ~12 mm apart along the ray); the
    # others spread over 75-130 mm
    cut = [PoseSpots(s.name, s.uv_px[keep], s.fibre_id[keep]) for s in spots
           for keep in [s.fibre_id != 9 if s.name not in ("pose0", "pose4") else np.ones(len(s.fibre_id), bool)]]
    with pytest.warns(CalibrationWarning, match=r"1 whose board points spread over < 20 mm along the ray: 9 \("):
        pc = calibrate_projector(camera, cut, options=ProjectorCalibrationOptions(min_span_mm=20.0))
    assert pc.uncalibrated_fibres == {9: 2} and len(pc.fibre_id) == 126
    with pytest.raises(CalibrationInputError, match=r"0 fibre\(s\) seen on >= 2 poses spread over >= 1000 mm"):
        calibrate_projector(camera, spots, options=ProjectorCalibrationOptions(min_span_mm=1000.0))


def test_misidentified_spots_are_rejected(camera, spots):
    truth = probe()
    bad = list(spots)
    s = bad[2]
    fid = s.fibre_id.copy()
    # two spots far apart swap their fibres (a decoder error): each lands ~10+ mm from its ray
    i, j = 0, int(np.argmax(np.linalg.norm(s.uv_px - s.uv_px[0], axis=1)))
    fid[i], fid[j] = fid[j], fid[i]
    bad[2] = PoseSpots(s.name, s.uv_px, fid)
    pc = calibrate_projector(camera, bad)
    assert pc.n_rejected_points == 2 and pc.uncalibrated_fibres == {}
    assert np.linalg.norm(pc.centre_mm - truth.projector_centre_mm) < 0.2


def test_spots_of_a_pose_without_board_are_left_out_with_a_warning(camera, spots):
    extra = PoseSpots("pose_without_board", spots[0].uv_px, spots[0].fibre_id)
    with pytest.warns(CalibrationWarning, match="pose_without_board: no board pose"):
        pc = calibrate_projector(camera, [*spots, extra])
    assert "pose_without_board" not in pc.poses


def test_estimated_calibration_reconstructs_a_plane_at_100_mm(camera, spots):
    # The figure beside the 0.1 mm (exact calibration: tests/test_slrecon_reconstruct.py):
    # the calibration estimated at 320 x 240 measures 0.11 mm mean (0.26 mm max) error on the plane
    # at 100 mm (exact correspondences), from the camera's focal/principal-point error; asserted < 0.3 mm.
    from slrecon.reconstruct import triangulate_spots

    truth = probe()
    est = calibration_from_results(camera, calibrate_projector(camera, spots))
    uv, X, inside = spots_on_plane(truth, (0.0, 0.0, 100.0), (0.0, 0.0, -1.0))
    rec = triangulate_spots(est, uv[inside], truth.fibre_id[inside])
    assert rec.n_points == inside.sum()
    assert np.mean(np.abs(rec.points_mm[:, 2] - 100.0)) < 0.3


# --- calibration file ------------------------------------------------------------------------------------

def test_calibration_file_round_trip(camera, spots, tmp_path):
    truth = probe()
    pc = calibrate_projector(camera, spots)
    wl = dict(zip(truth.fibre_id.tolist(), truth.centre_wavelength_nm.tolist(), strict=True))
    cal = calibration_from_results(camera, pc, centre_wavelength_nm=wl)
    path = save_calibration(cal, tmp_path / "calib.json", created_by="test")
    data = json.loads(path.read_text())
    assert data["format"] == "slrecon-calibration" and data["version"] == 1 and data["created_by"] == "test"
    q = data["quality"]
    assert q["camera_rms_px"] == pytest.approx(camera.rms_px) and len(q["ray_fit_rms_mm"]) == 127
    assert [p["name"] for p in q["poses"]] == [f"pose{k}" for k in range(7)] and q["ray_n_poses"][0] == 7
    back = load_calibration(path)
    np.testing.assert_allclose(back.K, cal.K)
    np.testing.assert_allclose(back.ray_direction, cal.ray_direction, atol=1e-15)
    np.testing.assert_array_equal(back.fibre_id, cal.fibre_id)
    np.testing.assert_allclose(back.centre_wavelength_nm, truth.centre_wavelength_nm[truth.ray_index(cal.fibre_id)])
    assert back.image_size_px == (W, H)
    assert [p.name for p in tmp_path.iterdir()] == ["calib.json"]  # written atomically: no temporary left
    with pytest.raises(FileExistsError, match="already exists"):
        save_calibration(cal, path)


def test_bad_calibration_files_give_errors_naming_the_field_or_fibre(tmp_path):
    good = probe().to_file_dict(created_by="test")

    def load(d):
        p = tmp_path / "c.json"
        p.write_text(json.dumps(d))
        return load_calibration(p)

    with pytest.raises(CalibrationError, match=r"c.json: version: this software reads slrecon-calibration version 1, "
                                               r"the file is version 2"):
        load({**good, "version": 2})
    with pytest.raises(CalibrationError, match=r"c.json: format: expected 'slrecon-calibration', got 'other'"):
        load({**good, "format": "other"})
    with pytest.raises(CalibrationError, match="c.json: K: missing"):
        load({k: v for k, v in good.items() if k != "K"})
    with pytest.raises(CalibrationError, match="c.json: ray_direction: missing"):
        load({k: v for k, v in good.items() if k != "ray_direction"})
    rays = [list(r) for r in good["ray_direction"]]
    rays[17] = None
    ids = list(good["fibre_id"])
    ids[17] = 42
    ids[42] = 17
    with pytest.raises(CalibrationError, match="ray_direction: fibre 42: missing, non-finite or zero-length ray"):
        load({**good, "ray_direction": rays, "fibre_id": ids})
    with pytest.raises(CalibrationError, match="fibre_id: fibre 3 listed more than once"):
        load({**good, "fibre_id": [3] + good["fibre_id"][1:3] + [3] + good["fibre_id"][4:]})
    nan_rays = probe().ray_direction.copy()
    nan_rays[9] = np.nan
    bad = Calibration(**{**probe().__dict__, "ray_direction": nan_rays})
    with pytest.raises(CalibrationError, match="ray_direction: fibre 9: missing"):
        save_calibration(bad, tmp_path / "nan.json")
    assert not (tmp_path / "nan.json").exists()


def test_truth_calibration_is_written_as_a_calibration_file(tmp_path):
    frame = tmp_path / "frame"
    frame.mkdir()
    cd = probe_calibration(image_size_px=(W, H))
    (frame / "frame.json").write_text(json.dumps({"format": "slsim-frame", "format_version": 1, "calibration": cd}))
    cal = truth_calibration(frame)
    assert cal.quality["source"] == "slsim truth"
    back = load_calibration(save_calibration(cal, tmp_path / "truth.json"))
    np.testing.assert_allclose(back.ray_direction, np.asarray(cd["ray_direction"]), atol=1e-12)
    np.testing.assert_allclose(back.projector_centre_mm, cd["projector_centre_mm"])
    assert main(["truth-calib", str(frame), "--out", str(tmp_path / "cli.json")]) == 0
    assert json.loads((tmp_path / "cli.json").read_text())["created_by"].startswith("slsim truth")


# --- command line on frame directories -------------------------------------------------------------------

def _write_pose(d: Path, name: str, white: np.ndarray | None, truth: Calibration, R, t, rng, *, target=True) -> Path:
    """A pose frame directory: white-light image (white_image), SL image (image, ms8 spots), spot truth."""
    ms8 = load_filter_set("ms8")
    ps = pose_spots(truth, name, R, t, rng)
    col = ms8.response(truth.centre_wavelength_nm[ps.fibre_id])
    sl = render_spots((H, W), ps.uv_px, col / col.max(), radius_px=3.0, amplitude=1000.0, background=5.0,
                      noise_sigma=2.0, rng=rng)
    status = np.full(truth.n_fibres, "outside_image")
    status[ps.fibre_id] = "visible"
    uv = np.full((truth.n_fibres, 2), np.nan)
    uv[ps.fibre_id] = ps.uv_px
    arrays = {"image": sl, "label": np.full((H, W), -1, np.int16), "spot_fibre_id": truth.fibre_id,
              "spot_u_px": uv[:, 0], "spot_v_px": uv[:, 1], "spot_status": status,
              "spot_centre_wavelength_nm": truth.centre_wavelength_nm}
    if white is not None:
        arrays["white_image"] = np.repeat(white[..., None], 8, axis=2)  # a grey board seen by the 8 bands
    f = d / name
    f.mkdir(parents=True)
    np.savez_compressed(f / "arrays.npz", **arrays)
    meta = {"format": "slsim-frame", "format_version": 1, "channels": list(ms8.names),
            "spot_columns": ["fibre_id", "u_px", "v_px", "status", "centre_wavelength_nm"],
            "calibration": probe_calibration(image_size_px=(W, H), centre_mm=(25.0, 0.0, 0.0),
                                             distortion=tuple(DIST_TRUE)),
            "record": {"filter_set": {"spec": "ms8"}}}
    if target:
        meta["target"] = {"type": "checkerboard", "inner_corners": list(BOARD.inner_corners),
                          "square_mm": BOARD.square_mm}
    (f / "frame.json").write_text(json.dumps(meta))
    return f


@pytest.fixture(scope="module")
def pose_dirs(images, tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("poses")
    truth, rng = probe(), np.random.default_rng(7)
    return [_write_pose(d, f"pose{k}", images[f"pose{k}"], truth, *_pose(k), rng) for k in range(len(POSES))]


def _run(argv, capsys):
    code = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.mark.parametrize("mode", ["truth", "decoder"])
def test_cli_calibrate(pose_dirs, tmp_path, capsys, mode):
    # a pose without a board: warned by name, skipped
    blank = _write_pose(tmp_path, "no_board", np.full((H, W), 128.0, np.float32), probe(), *_pose(0),
                        np.random.default_rng(3))
    out = tmp_path / "calib.json"
    args = ["calibrate", *pose_dirs[:6], blank, "--out", out]
    args += ["--truth-correspondences"] if mode == "truth" else ["--method", "fast"]
    code, stdout, err = _run(args, capsys)
    assert code == 0, err
    assert f"slrecon: warning: {blank}: checkerboard (9x6 inner corners) not found; pose skipped" in err
    assert "camera RMS" in stdout and "(1 skipped)" in stdout
    cal, truth = load_calibration(out), probe()
    # truth correspondences: as test_projector_calibration_recovers_centre_and_rays (6 poses). The
    # decoder ("fast": the watershed; identification against the frame's reference) identifies ~93 %
    # of the spots with precision 1: not the spectrum's ends (fibres 0-2 and 119-126: the 8 bands
    # cannot tell their colours apart), which are reported as uncalibrated instead of being given a ray.
    assert np.linalg.norm(cal.projector_centre_mm - truth.projector_centre_mm) < 0.25
    assert cal.centre_wavelength_nm is not None
    q = json.loads(out.read_text())["quality"]
    missing = [u["fibre_id"] for u in q["uncalibrated_fibres"]]
    assert cal.n_fibres + len(missing) == 127 and set(missing).isdisjoint(cal.fibre_id.tolist())
    assert cal.n_fibres == 127 if mode == "truth" else cal.n_fibres >= 110
    if missing:
        assert "slrecon: warning: projector calibration: " in err and f" {missing[-1]} (" in err
    err_deg = _angle_deg(cal.ray_direction, truth.ray_direction[truth.ray_index(cal.fibre_id)])
    assert np.median(err_deg) < 0.15
    assert q["skipped_poses"] == [str(blank)] and q["spots"] == ("truth" if mode == "truth" else "decoder (fast)")
    code, _, err = _run(args, capsys)
    assert code == 2 and err == f"slrecon: error: {out}: already exists (use --force to replace it)\n"


def test_cli_calibrate_bad_input(pose_dirs, tmp_path, capsys):
    out = tmp_path / "c.json"
    code, _, err = _run(["calibrate", *pose_dirs[:2], "--out", out, "--truth-correspondences"], capsys)
    assert code == 2 and err.startswith("slrecon: error: camera calibration: 2 usable pose(s) (") and \
        f"{pose_dirs[1]}), need >= 3" in err and err.count("\n") == 1
    code, _, err = _run(["calibrate", *pose_dirs[:3], "--out", out, "--board", "9by6", "--square-mm", "6"], capsys)
    assert code == 2 and "--board: expected COLSxROWS" in err
    no_target = _write_pose(tmp_path, "no_target", None, probe(), *_pose(0), np.random.default_rng(3), target=False)
    code, _, err = _run(["calibrate", no_target, "--out", out, "--board", "9x6", "--square-mm", "6"], capsys)
    assert code == 2 and "white_image: missing" in err and str(no_target) in err
    assert not out.exists()
