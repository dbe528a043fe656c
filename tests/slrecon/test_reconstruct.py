"""slrecon.reconstruct: triangulation accuracy, ray-ray residual rejection, outputs and the CLI,
on synthetic geometry (slrecon.synthetic_pattern's probe-like calibration; no renderer)."""
from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh

from slrecon.cli import main
from slio.filters import load_filter_set
from slrecon.geometry import Calibration, save_calibration
from slrecon.inputs import read_frame
from slrecon.reconstruct import (ReconstructOptions, ply_text, reconstruct_frame, surface_error, surface_mesh,
                                 triangulate_spots, write_reconstruction)
from slrecon.synthetic import render_spots
from slrecon.synthetic_pattern import probe_calibration, spots_on_plane

DIST = (-0.15, 0.02, 0.0, 0.0, 0.0)  # the icx204_endoscope camera's barrel distortion


def _calib(size=(1024, 768)) -> Calibration:
    return Calibration.from_dict(probe_calibration(image_size_px=size, distortion=DIST))


def _plane(cal, z_mm=100.0):
    uv, X, inside = spots_on_plane(cal, (0.0, 0.0, z_mm), (0.0, 0.0, -1.0))
    return uv[inside], X[inside], cal.fibre_id[inside]


def test_plane_at_100_mm_from_exact_correspondences():
    cal = _calib()
    uv, X, fid = _plane(cal)
    rec = triangulate_spots(cal, uv, fid)
    assert rec.n_points == len(uv) == 127
    # exact correspondences and calibration: only float round-off (undistortPoints iterated to 1e-12)
    np.testing.assert_allclose(rec.points_mm, X, atol=1e-6)
    assert rec.residual_mm.max() < 1e-6
    # 0.1 px centroid noise: depth error ~ z^2 / (f b) x 0.1 px = 1e4 / (887 x ~45) x 0.1 ~ 0.025 mm;
    # the target for "manual decoding" is mean <= 0.1 mm
    noisy = uv + np.random.default_rng(0).normal(0.0, 0.1, uv.shape)
    rec = triangulate_spots(cal, noisy, fid)
    assert rec.n_points == 127
    assert np.mean(np.abs(rec.points_mm[:, 2] - 100.0)) <= 0.1
    assert np.median(rec.residual_mm) < 0.02  # the ray-ray gap sees only the noise across the epipolar line


def _across_epipolar(cal, uv, fid, i) -> int:
    """A wrong fibre for spot i whose plane position is displaced mostly in y (across the
    horizontal baseline, so across the epipolar lines) by >= 2 spot spacings."""
    d = uv - uv[i]
    ok = (np.abs(d[:, 1]) > 2 * np.abs(d[:, 0])) & (np.linalg.norm(d, axis=1) > 40)
    return int(fid[np.flatnonzero(ok)[np.argmin(np.linalg.norm(d[ok], axis=1))]])


def test_wrong_correspondences_are_rejected_by_the_ray_ray_residual():
    cal = _calib()
    uv, X, fid = _plane(cal)
    wrong = fid.copy()
    bad = [3, 40, 77]
    for i in bad:
        wrong[i] = _across_epipolar(cal, uv, fid, i)
    rec = triangulate_spots(cal, uv, wrong)
    assert rec.n_points == 127 - len(bad)
    assert sorted(rec.rejected_index.tolist()) == bad and set(rec.rejected_reason) == {"residual"}
    assert np.all(rec.rejected_residual_mm > 2.0)  # ~2 spot spacings at 100 mm: ~6 mm
    # a threshold above the gap keeps them
    rec = triangulate_spots(cal, uv, wrong, options=ReconstructOptions(max_residual_mm=100.0))
    assert rec.n_points == 127


def test_a_wrong_fibre_along_the_epipolar_line_is_not_seen_by_the_residual():
    # The ray-ray distance cannot see a fibre swapped with one in the same epipolar plane: that only
    # moves the point in depth. Documented behaviour: the residual test is step 5's epipolar check.
    cal = _calib()
    uv, X, fid = _plane(cal)
    rays = cal.ray_direction[cal.ray_index(fid)]
    e = np.cross(cal.projector_centre_mm, rays[0])  # normal of spot 0's epipolar plane (camera at 0)
    e /= np.linalg.norm(e)
    along = np.abs(rays @ e)
    along[0] = np.inf
    j = int(np.argmin(along))
    rec = triangulate_spots(cal, uv[[0]], fid[[j]])
    assert rec.n_points == 1 and rec.residual_mm[0] < 0.5 and abs(rec.points_mm[0, 2] - 100.0) > 1.0


def test_rejection_reasons():
    cal = _calib()
    uv, X, fid = _plane(cal)
    f = fid[:4].copy()
    f[1] = -1            # unidentified
    f[2] = 999           # a fibre the calibration has no ray for
    u = uv[:4].copy()
    u[3] = np.nan
    rec = triangulate_spots(cal, u, f)
    assert rec.spot_index.tolist() == [0]
    reasons = dict(zip(rec.rejected_index.tolist(), rec.rejected_reason.tolist(), strict=True))
    assert reasons == {1: "no_fibre", 2: "unknown_fibre", 3: "no_fibre"}
    far = triangulate_spots(cal, uv, fid, options=ReconstructOptions(min_range_mm=150.0))
    assert far.n_points == 0 and set(far.rejected_reason) == {"behind"}
    assert far.counts() == {"n_spots": 127, "n_points": 0, "rejected_no_fibre": 0, "rejected_unknown_fibre": 0,
                            "rejected_residual": 0, "rejected_behind": 127}
    with pytest.raises(ValueError, match="max_residual_mm: expected > 0"):
        ReconstructOptions(max_residual_mm=0.0)


def test_surface_mesh_drops_triangles_across_a_depth_step():
    cal = _calib()
    uv, X, fid = _plane(cal)
    step = X.copy()
    high = X[:, 0] > np.median(X[:, 0])
    step[high, 2] -= 20.0  # two planes 20 mm apart (the image positions are kept)
    faces = surface_mesh(step, uv)
    assert len(faces) > 100
    assert np.all(high[faces].all(axis=1) | (~high[faces]).all(axis=1))  # no triangle spans the step
    all_faces = surface_mesh(step, uv, max_edge_factor=None)
    assert len(all_faces) > len(faces)
    assert surface_mesh(X[:2], uv[:2]).shape == (0, 3)


def test_outputs_ply_csv_mesh_and_surface_error(tmp_path):
    cal = _calib()
    uv, X, fid = _plane(cal)
    rec = triangulate_spots(cal, uv + np.random.default_rng(1).normal(0, 0.1, uv.shape), fid)
    faces = surface_mesh(rec.points_mm, rec.uv_px)
    out = write_reconstruction(rec, tmp_path / "rec", faces=faces)
    assert sorted(p.name for p in out.iterdir()) == ["mesh.ply", "points.csv", "points.ply", "reconstruct.json"]
    pc = trimesh.load(out / "points.ply")
    np.testing.assert_allclose(np.asarray(pc.vertices), rec.points_mm, atol=1e-6)
    header = (out / "points.ply").read_text().split("end_header")[0]
    assert "property int fibre_id" in header and "property float residual_mm" in header
    row = (out / "points.ply").read_text().split("end_header\n")[1].splitlines()[5].split()
    assert int(row[3]) == rec.fibre_id[5] and float(row[4]) == pytest.approx(rec.residual_mm[5], rel=1e-5)
    mesh = trimesh.load(out / "mesh.ply", process=False)
    assert len(mesh.faces) == len(faces) > 150
    lines = (out / "points.csv").read_text().splitlines()
    assert lines[0] == "spot,fibre_id,u_px,v_px,x_mm,y_mm,z_mm,residual_mm" and len(lines) == 128
    plane = trimesh.Trimesh([[-300, -300, 100], [300, -300, 100], [300, 300, 100], [-300, 300, 100]],
                            [[0, 1, 2], [0, 2, 3]])
    err = surface_error(rec.points_mm, plane)
    assert err.n == 127 and err.mean_mm == pytest.approx(np.mean(np.abs(rec.points_mm[:, 2] - 100)), abs=1e-9)
    assert err.max_mm >= err.mean_mm and err.rms_mm >= err.mean_mm
    with pytest.raises(FileExistsError):
        write_reconstruction(rec, out)
    assert ply_text(np.zeros((0, 3)), [], []).count("element vertex 0") == 1


# --- frames and the command line -------------------------------------------------------------------------

W, H = 320, 240


def _frame(d: Path) -> tuple[Path, Calibration]:
    """A synthetic 8-band SL frame of the plane at 100 mm (spots rendered at their true positions)
    with spot truth, the calibration in frame.json and the plane as scene.ply."""
    cd = probe_calibration(image_size_px=(W, H), distortion=DIST)
    cal = Calibration.from_dict(cd)
    uv, X, inside = spots_on_plane(cal, (0.0, 0.0, 100.0), (0.0, 0.0, -1.0))
    ms8 = load_filter_set("ms8")
    col = ms8.response(cal.centre_wavelength_nm)
    img = render_spots((H, W), uv[inside], col[inside] / col.max(), radius_px=3.0, amplitude=1000.0,
                       background=5.0, noise_sigma=2.0, rng=np.random.default_rng(0))
    d.mkdir(parents=True)
    np.savez_compressed(d / "arrays.npz", image=img, label=np.full((H, W), -1, np.int16),
                        spot_fibre_id=cal.fibre_id, spot_u_px=uv[:, 0], spot_v_px=uv[:, 1],
                        spot_status=np.where(inside, "visible", "missed"))
    meta = {"format": "slsim-frame", "format_version": 1, "channels": list(ms8.names), "calibration": cd,
            "record": {"filter_set": {"spec": "ms8"}}, "spot_columns": ["fibre_id", "u_px", "v_px", "status"]}
    (d / "frame.json").write_text(json.dumps(meta))
    trimesh.Trimesh([[-300, -300, 100], [300, -300, 100], [300, 300, 100], [-300, 300, 100]],
                    [[0, 1, 2], [0, 2, 3]]).export(d / "scene.ply")
    return d, cal


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    return _frame(tmp_path_factory.mktemp("rec") / "plane")


def test_reconstruct_frame_with_the_decoder(frame):
    path, cal = frame
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec, faces, summary = reconstruct_frame(path, cal, method="fast")
    # the decoder identifies ~94 % of the 127 spots with precision 1 (not the spectrum's ends); the
    # points are good to the centroid error of 3 px spots at 320 x 240 (~0.1 px: ~0.01-0.03 mm)
    assert summary["decode"]["metrics"]["pre_i"] == 1.0 and rec.n_points >= 110
    assert summary["n_points"] == rec.n_points and summary["rejected_residual"] == 0
    assert summary["surface_error_mm"]["mean_mm"] < 0.05 and summary["surface_error_mm"]["max_mm"] < 0.2
    assert summary["n_mesh_triangles"] == len(faces) > 150


def _run(argv, capsys):
    code = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_cli_reconstruct_with_truth_correspondences(frame, tmp_path, capsys):
    path, cal = frame
    calib = save_calibration(cal, tmp_path / "calib.json")
    out = tmp_path / "rec"
    code, stdout, err = _run(["reconstruct", path, "--calib", calib, "--out", out, "--truth-correspondences"], capsys)
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["mesh.ply", "points.csv", "points.ply", "reconstruct.json"]
    s = json.loads((out / "reconstruct.json").read_text())
    # exact correspondences with the exact calibration: only round-off
    assert s["n_points"] == 127 and s["spots"] == "truth" and s["surface_error_mm"]["max_mm"] < 1e-4
    assert "127 points of 127 spots" in stdout and "surface error mean" in stdout
    code, stdout, err = _run(["reconstruct", path, "--calib", calib, "--out", out, "--method", "fast", "--no-mesh",
                              "--force"], capsys)
    assert code == 0, err
    assert not (out / "mesh.ply").exists()


def test_cli_reconstruct_bad_calibration_files(frame, tmp_path, capsys):
    path, cal = frame
    d = cal.to_file_dict()
    (tmp_path / "v2.json").write_text(json.dumps({**d, "version": 2}))
    rays = [list(r) for r in d["ray_direction"]]
    rays[11] = None
    (tmp_path / "holes.json").write_text(json.dumps({**d, "ray_direction": rays}))
    for name, msg in (("v2.json", "version: this software reads slrecon-calibration version 1, the file is version 2"),
                      ("holes.json", "ray_direction: fibre 11: missing"),
                      ("absent.json", "absent.json: not found")):
        code, _, err = _run(["reconstruct", path, "--calib", tmp_path / name, "--out", tmp_path / "o"], capsys)
        assert code == 2 and err.startswith("slrecon: error: ") and msg in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


# --- reusing a decode (issue 20) ----------------------------------------------------------------------------

def _points(out: Path) -> dict[str, np.ndarray]:
    table = np.genfromtxt(out / "points.csv", delimiter=",", names=True)
    return {name: table[name] for name in table.dtype.names}


def test_reconstruct_from_a_decode_equals_the_one_that_decodes(frame, tmp_path, capsys):
    """``reconstruct --decoded`` triangulates the decode's spots instead of decoding again: the same
    spots, fibres and points. The decode here used the frame's own calibration, the reconstruction a
    calibration file written from it (rays normalised once more, 1e-16 apart): the same calibration.
    spots.csv holds centroids to 4 decimals (0.00005 px): at 100 mm with f = 277 px and the probe 50 mm
    beside the camera a point moves by <= 0.00005 px x 0.72 mm/px (z^2 / (f b)) = 0.00004 mm, hence 2e-4 mm."""
    path, cal = frame
    calib = save_calibration(cal, tmp_path / "calib.json")
    code, _, err = _run(["decode", path, "--method", "fast", "--no-figure", "--out", tmp_path / "dec"], capsys)
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "dec").iterdir()) == ["calibration.json", "decode.json", "spots.csv"]
    code, _, err = _run(["reconstruct", path, "--calib", calib, "--method", "fast", "--out", tmp_path / "again"],
                        capsys)
    assert code == 0, err
    code, stdout, err = _run(["reconstruct", path, "--calib", calib, "--decoded", tmp_path / "dec", "--out",
                              tmp_path / "reused"], capsys)
    assert code == 0, err
    again, reused = _points(tmp_path / "again"), _points(tmp_path / "reused")
    assert len(again["spot"]) >= 110
    for column in ("spot", "fibre_id", "u_px", "v_px"):  # (u, v: points.csv's 4 decimals too)
        np.testing.assert_array_equal(reused[column], again[column])
    for column in ("x_mm", "y_mm", "z_mm", "residual_mm"):
        np.testing.assert_allclose(reused[column], again[column], rtol=0, atol=2e-4)
    a, b = (json.loads((tmp_path / d / "reconstruct.json").read_text()) for d in ("again", "reused"))
    assert b.pop("decoded") == str(tmp_path / "dec") and "decoded" not in a
    assert b["decode"] == a["decode"] and b["spots"] == a["spots"] == "decoder (fast)"
    assert {k: v for k, v in b.items() if k not in ("residual_mm", "surface_error_mm")} == \
        {k: v for k, v in a.items() if k not in ("residual_mm", "surface_error_mm")}


def test_a_decode_of_another_frame_or_calibration_is_refused(frame, tmp_path, capsys):
    path, cal = frame
    calib = save_calibration(cal, tmp_path / "calib.json")
    assert main(["decode", str(path), "--method", "fast", "--no-figure", "--out", str(tmp_path / "dec")]) == 0
    other = tmp_path / "other"  # the same frame, one pixel changed (rendered again with another seed, say)
    shutil.copytree(path, other)
    with np.load(other / "arrays.npz") as arrays:
        members = dict(arrays)
    members["image"][0, 0, 0] += 1.0
    np.savez_compressed(other / "arrays.npz", **members)
    moved = tmp_path / "moved"  # the same frame elsewhere: its image is the one decoded
    shutil.copytree(path, moved)
    shifted = save_calibration(Calibration(**{**cal.__dict__, "projector_centre_mm": cal.projector_centre_mm + 1.0}),
                               tmp_path / "shifted.json")
    (tmp_path / "old").mkdir()  # a decode written before decodes recorded their image
    for name in ("spots.csv", "calibration.json"):
        shutil.copy(tmp_path / "dec" / name, tmp_path / "old" / name)
    summary = json.loads((tmp_path / "dec" / "decode.json").read_text())
    (tmp_path / "old" / "decode.json").write_text(json.dumps({k: v for k, v in summary.items() if k != "image_sha256"}))
    out = tmp_path / "out"
    for frame_dir, calibration, decoded, extra, message in (
            (other, calib, "dec", [], f"dec/decode.json: image_sha256: a decode of another image ({path}, its image) "
                                      f"than {other / 'arrays.npz'}: image"),
            (path, shifted, "dec", [], f"dec/calibration.json: projector_centre_mm: the spots were identified with "
                                       f"another calibration ({path / 'frame.json'}: calibration) than {shifted}"),
            (path, calib, "old", [], "old/decode.json: image_sha256: missing (a decode written before"),
            (path, calib, "dec", ["--method", "fast"], "--method: not with --decoded"),
            (path, calib, "dec", ["--truth-correspondences"], "--truth-correspondences: not with --decoded")):
        code, _, err = _run(["reconstruct", frame_dir, "--calib", calibration, "--decoded", tmp_path / decoded, *extra,
                             "--out", out], capsys)
        assert code == 2 and err.count("\n") == 1 and message in err, err
        assert not out.exists()
    code, _, err = _run(["reconstruct", moved, "--calib", calib, "--decoded", tmp_path / "dec", "--out", out], capsys)
    assert code == 0, err


def test_truth_correspondences_leave_out_broken_fibres(frame):
    """A manual decoding finds the spots it can see: a fibre that carries no light (power 0: broken)
    has no spot, though its beam axis lands in view ("visible"). Exact: the selection is boolean."""
    path, _ = frame
    fd = read_frame(path)
    spots = fd.truth["spots"]
    visible = np.flatnonzero(spots["status"] == "visible")
    broken = visible[:3]
    spots["power_w"] = np.where(np.isin(spots["fibre_id"], spots["fibre_id"][broken]), 0.0, 1e-3)  # W
    uv, fibre_id = fd.truth_correspondences()
    assert set(fibre_id.tolist()) == set(spots["fibre_id"][visible].tolist()) - set(spots["fibre_id"][broken].tolist())
    np.testing.assert_array_equal(uv[:, 0], spots["u_px"][visible[3:]])
