"""slbench's scorer, suites and regression gate on hand-made cases whose answers are known."""
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from slbench.cli import main
from slbench.compare import compare_results, parse_tolerance, regressed
from slbench.score import decode_scores, rigid_icp, surface_scores
from slbench.suite import apply_overrides, load_suite
from slio.validate import ConfigError

SCENES = Path(__file__).resolve().parents[2] / "scenes"
TRUTH = np.array([[10.0, 10.0], [30.0, 10.0], [50.0, 10.0]])
VISIBLE = np.ones(3, dtype=bool)


def _scores(centroids, assigned):
    return decode_scores(np.asarray(centroids, float), assigned, TRUTH, VISIBLE, None, VISIBLE)


def test_wrong_fibre_is_detected_but_not_identified():
    s = _scores(TRUTH + 0.3, [0, 2, 2])  # spot of fibre 1 assigned fibre 2
    assert (s["T_dc"], s["T_ic"], s["T_ia"]) == (3, 2, 3)
    assert s["sen_d"] == 1.0 and s["pre_d"] == 1.0
    assert s["sen_i"] == pytest.approx(2 / 3) and s["pre_i"] == pytest.approx(2 / 3)


def test_duplicate_detection_lowers_precision():
    s = _scores(np.vstack([TRUTH, TRUTH[:1] + 0.8]), [0, 1, 2, 0])
    assert (s["T_da"], s["T_dc"], s["T_dm"]) == (4, 3, 3)
    assert s["sen_d"] == 1.0 and s["pre_d"] == pytest.approx(0.75)
    assert s["sen_i"] == 1.0 and s["pre_i"] == pytest.approx(0.75)


def test_missed_and_unassigned_spots_lower_sensitivity_only():
    s = _scores(TRUTH[:2], [0, -1])
    assert s["sen_d"] == pytest.approx(2 / 3) and s["pre_d"] == 1.0
    assert s["sen_i"] == pytest.approx(1 / 3) and s["pre_i"] == 1.0


def _ellipsoid():
    mesh = trimesh.creation.icosphere(subdivisions=4)
    mesh.apply_scale((30.0, 20.0, 12.0))
    mesh.apply_translation((0.0, 0.0, 100.0))
    return mesh


def test_icp_recovers_a_known_rigid_offset():
    mesh = _ellipsoid()
    points, _ = trimesh.sample.sample_surface(mesh, 400, seed=1)
    angle = np.radians(2.0)
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    t = np.array([0.6, -0.4, 0.5])
    centre = mesh.centroid
    moved = (points - centre) @ R.T + centre + t
    matrix, back = rigid_icp(moved, mesh)
    assert np.abs(back - points).max() < 0.02
    assert np.allclose(matrix[:3, :3], R.T, atol=1e-3)
    s = surface_scores(moved, mesh)
    assert s["true_pose"]["mean_mm"] > 0.3
    assert s["icp"]["mean_mm"] < 0.005 and s["icp"]["max_mm"] < 0.02 and s["icp"]["n"] == 400
    assert s["icp_rotation_deg"] == pytest.approx(2.0, abs=0.05)


def test_surface_scores_without_points_are_nan():
    s = surface_scores(np.zeros((2, 3)), _ellipsoid())
    assert s["icp"]["n"] == 2 and np.isnan(s["icp"]["mean_mm"])


def test_overrides_by_dotted_path():
    table = {"rig": {}, "shape": [{"type": "heart", "material": {"preset": "a"}}]}
    out = apply_overrides(table, [("shape[0].material.preset", "liver"), ("rig.projector_roll_deg", 5.0)],
                          source="s.toml", field="scene[0].set")
    assert out["shape"][0]["material"]["preset"] == "liver" and out["rig"]["projector_roll_deg"] == 5.0
    assert table["shape"][0]["material"]["preset"] == "a"
    with pytest.raises(ConfigError, match=r"s\.toml: scene\[0\]\.set\.'shape\[3\]\.albedo': shape\[3\]: no such"):
        apply_overrides(table, [("shape[3].albedo", 0.5)], source="s.toml", field="scene[0].set")


def test_suite_errors_name_file_and_field(tmp_path):
    good = f'name = "t"\ncameras = ["rgb"]\nsensor = "none"\n[[scene]]\nfile = "{SCENES / "plane.toml"}"\n'
    (tmp_path / "ok.toml").write_text(good + '[[scene.pose]]\nrotate_deg = [0.0, 10.0, 0.0]\n')
    suite = load_suite(tmp_path / "ok.toml")
    assert suite.n_frames == 1 and suite.scenes[0].poses[0].name == "0_10_0" and suite.sensor is None
    for extra, match in (('spp = -1\n', r"bad\.toml: spp: expected an integer >= 1"),
                         ('methods = ["slow"]\n', r"bad\.toml: methods: expected one of ncut, fast"),
                         ('sedes = [0]\n', r"bad\.toml: sedes: unknown field \(did you mean 'seeds'\?\)"),
                         ('identify = { colour_flor_rad = 1.0 }\n', r"bad\.toml: identify\.colour_flor_rad"),
                         ('[[scene.pose]]\nrotate_deg = [1.0]\n', r"bad\.toml: scene\[0\]\.pose\[0\]\.rotate_deg"),
                         ('[[scene.pose]]\nset = { "shape[0].albedo" = 2.0 }\n', r"shape\[0\]\.albedo")):
        (tmp_path / "bad.toml").write_text(good.replace('[[scene]]', extra + '[[scene]]')
                                           if not extra.startswith("[[") else good + extra)
        with pytest.raises(ConfigError, match=match):
            load_suite(tmp_path / "bad.toml")


def _results(sen_i=0.9, surface=0.5, groups=("plane/rgb/fast",)):
    def stat(v):
        return {"median": v, "mean": v, "max": v, "std": 0.0, "n": 1}
    return {"format": "slbench-results/1", "suite": {"tolerance": {}},
            "aggregate": {g: {"sen_i": stat(sen_i), "surface_mean_mm": stat(surface), "decode_s": stat(1.0),
                              "n_points": stat(100.0)}
                          for g in groups}}


def test_compare_gates_drops_beyond_tolerance():
    base = _results()
    assert not regressed(compare_results(_results(sen_i=0.895, surface=0.51), base))
    worse = regressed(compare_results(_results(sen_i=0.88), base))
    assert [(c.metric, c.status) for c in worse] == [("sen_i", "worse")]
    assert regressed(compare_results(_results(surface=0.56), base))[0].metric == "surface_mean_mm"  # > 10 %
    assert not regressed(compare_results(_results(surface=0.56), base, {"surface_mean_mm": "20%"}))
    assert not regressed(compare_results(_results(sen_i=0.99, surface=0.1), base))  # improvements pass
    few = _results(surface=0.5)
    few["aggregate"]["plane/rgb/fast"]["n_points"] = {"mean": 3.0}
    assert not regressed(compare_results(_results(surface=5.0), few))  # too few points to gate the surface
    missing = regressed(compare_results(_results(groups=()), base))
    assert {c.status for c in missing} == {"missing"}
    assert parse_tolerance("0.02,10%") == [(0.02, False), (0.1, True)]
    with pytest.raises(ConfigError, match="--tolerance"):
        parse_tolerance("ten")


def test_compare_cli_exit_codes(tmp_path, capsys):
    (tmp_path / "base.json").write_text(json.dumps(_results()))
    (tmp_path / "ok.json").write_text(json.dumps(_results(sen_i=0.9)))
    (tmp_path / "bad.json").write_text(json.dumps(_results(sen_i=0.5)))
    assert main(["compare", str(tmp_path / "ok.json"), str(tmp_path / "base.json")]) == 0
    assert main(["compare", str(tmp_path / "bad.json"), str(tmp_path / "base.json")]) == 1
    assert "WORSE" in capsys.readouterr().out
    assert main(["compare", str(tmp_path / "bad.json"), str(tmp_path / "base.json"), "--tolerance", "sen_i=0.5"]) == 0
    (tmp_path / "junk.json").write_text("{")
    assert main(["compare", str(tmp_path / "junk.json"), str(tmp_path / "base.json")]) == 2
    assert main(["compare", str(tmp_path / "ok.json"), str(tmp_path / "base.json"), "--tolerance", "sen_x=1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("slbench: error: ") for line in err)
