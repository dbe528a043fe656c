"""A suite's frames are built from one frame specification: every setting the suite gives (capture,
render settings, probe, pose) reaches the rendered frame's record, and the record renders it again."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import slsim
from slbench.run import run_suite
from slbench.suite import load_suite

REPO = Path(__file__).resolve().parents[2]


def test_suite_settings_reach_the_frame_records(tmp_path, variant):
    (tmp_path / "probe.toml").write_text("[probe]\npermutation_seed = 11\n")
    (tmp_path / "suite.toml").write_text(
        'name = "settings"\ncameras = ["ms8"]\nsensor = "none"\nspp = 1\nwidth_px = 96\nheight_px = 72\n'
        'methods = ["fast"]\nmanual = false\nprobe = "probe.toml"\n'
        'probe_set = { grin_pupil_aberration_mm = 2.5, transmission_spread = 0.1 }\n'
        'capture = { mode = "snapshot" }\nrender = { max_depth = 2, defensive_wavelengths = 2 }\n'
        f'[[scene]]\nfile = "{REPO / "scenes" / "plane.toml"}"\n'
        '[[scene.pose]]\nname = "yaw10"\nrotate_deg = [0.0, 10.0, 0.0]\n')
    suite = load_suite(tmp_path / "suite.toml")
    results = run_suite(suite, tmp_path / "cache")
    frame_dir = tmp_path / "cache" / results["frames"][0]["frame"]
    record = slsim.load_frame(frame_dir).record
    assert record["capture"]["mode"] == "snapshot"  # ms8 would be a filter wheel ("sequential") by default
    assert record["render"]["max_depth"] == 2 and record["render"]["defensive_wavelengths"] == 2
    assert record["render"]["spp"] == 1 and record["projector"]["permutation_seed"] == 11
    # probe_set overrides the probe file's fields, the others kept
    assert record["projector"]["grin_pupil_aberration_mm"] == 2.5 and record["projector"]["transmission_spread"] == 0.1
    assert record["scene"]["pose"] == {"rotate_deg": [0.0, 10.0, 0.0], "translate_mm": [0.0, 0.0, 0.0]}
    assert json.loads((frame_dir / "frame.json").read_text())["record"] == record
    # the record is the whole specification: rendering it again gives the cached frame, pose included
    from slsim.pipeline import render_record

    np.testing.assert_array_equal(render_record(record).image, slsim.load_frame(frame_dir).image)


def test_each_frame_is_decoded_once_per_method(tmp_path, monkeypatch, variant):
    """score_frame reconstructs and scores a method's points from its one decode (issue 20: nothing is
    decoded twice), and "manual" decodes nothing."""
    import slrecon.decode

    decoded, decode_frame = [], slrecon.decode.decode_frame

    def counting(frame, **options):
        decoded.append((frame.path.name, options["method"]))
        return decode_frame(frame, **options)

    monkeypatch.setattr(slrecon.decode, "decode_frame", counting)
    (tmp_path / "suite.toml").write_text(
        'name = "twice"\ncameras = ["rgb", "ms8"]\nsensor = "none"\nspp = 1\nwidth_px = 64\nheight_px = 48\n'
        f'methods = ["fast", "ncut"]\n[[scene]]\nfile = "{REPO / "scenes" / "plane.toml"}"\n')
    results = run_suite(load_suite(tmp_path / "suite.toml"), tmp_path / "cache")
    assert decoded == [(f["frame"], method) for f in results["frames"] for method in ("fast", "ncut")]
    assert all(set(f["decoders"]) == {"fast", "ncut", "manual"} for f in results["frames"])


def test_the_papers_decoder_runs_in_a_suite_and_its_report(tmp_path, variant):
    """methods = ["paper", ...] (issue 18): the paper's decoder as written is scored on the same frames
    as ours, and the report labels its rows apart from the paper's own published numbers."""
    from slbench.report import write_report
    from slio.validate import ConfigError

    text = ('name = "paper"\ncameras = ["rgb"]\nsensor = "none"\nspp = 1\nwidth_px = 160\nheight_px = 120\n'
            f'methods = ["paper", "fast"]\n[[scene]]\nfile = "{REPO / "scenes" / "heart_phantom.toml"}"\n')
    (tmp_path / "suite.toml").write_text(text)
    results = run_suite(load_suite(tmp_path / "suite.toml"), tmp_path / "cache")
    assert all(set(f["decoders"]) == {"paper", "fast", "manual"} for f in results["frames"])
    assert "heart_phantom/rgb/paper" in results["aggregate"]
    report = write_report(results, tmp_path / "report.md").read_text()
    assert "| Automatic (paper's decoder as written) | Mean |" in report and "| *Paper: Automatic* | Mean |" in report
    (tmp_path / "bad.toml").write_text(text.replace('"paper", "fast"', '"papers"'))
    with pytest.raises(ConfigError, match=r"methods: expected one of ncut, fast, ncut_components, paper, got 'papers'"):
        load_suite(tmp_path / "bad.toml")


@pytest.mark.parametrize("line, match", [
    ("probe_set = { grin_pupil = 1.0 }", r"probe_set\.grin_pupil: unknown field"),
    ("probe_set = { grin_pupil_aberration_mm = 99.0 }", r"probe_set: projector\.grin_pupil_aberration_mm: expected"),
    ("probe_set = 3", r"probe_set: expected a table of probe fields, got 3")])
def test_a_bad_probe_set_names_the_field(tmp_path, line, match):
    from slio.validate import ConfigError

    (tmp_path / "suite.toml").write_text(
        f'name = "bad"\ncameras = ["ms8"]\nsensor = "none"\n{line}\n[[scene]]\nfile = "{REPO / "scenes" / "plane.toml"}"\n')
    with pytest.raises(ConfigError, match=match):
        load_suite(tmp_path / "suite.toml")


def test_optics_set_overrides_the_camera_files_optics(tmp_path):
    """optics_set (issue 18's error budget: the depth of field off, the rest of the endoscope kept)
    replaces fields of the sensor camera file's [optics] in every frame's spec, and so in its record."""
    from slbench.run import frame_spec_of

    (tmp_path / "suite.toml").write_text(
        'name = "optics"\ncameras = ["ms8"]\nsensor = "icx204_rigid_endoscope"\nwidth_px = 96\nheight_px = 72\n'
        'optics_set = { defocus = false, aberration_sigma_um = 2.0 }\n'
        f'[[scene]]\nfile = "{REPO / "scenes" / "plane.toml"}"\n')
    suite = load_suite(tmp_path / "suite.toml")
    scene = suite.scenes[0]
    spec = frame_spec_of(suite, scene, scene.poses[0], "ms8", 0)
    assert not spec.optics.defocus and spec.optics.aberration_sigma_um == 2.0
    assert spec.optics.blur and spec.optics.lateral_ca                # the file's other fields kept
    assert spec.to_dict()["optics"]["aberration_sigma_um"] == 2.0 and "defocus" not in spec.to_dict()["optics"]
    assert suite.to_dict()["optics_set"] == {"defocus": False, "aberration_sigma_um": 2.0}


@pytest.mark.parametrize("line, match", [
    ("optics_set = { defocuss = false }", r"optics_set\.defocuss: unknown field"),
    ("optics_set = { defocus = 1 }", r"optics_set: optics\.defocus: expected true or false, got 1"),
    ("optics_set = { focus_distance_mm = -5.0 }", r"optics_set: optics\.focus_distance_mm: expected a distance > 0"),
    ('sensor = "none"\noptics_set = { defocus = false }', r"optics_set: expected a table of optics fields with a sensor")])
def test_a_bad_optics_set_names_the_field(tmp_path, line, match):
    from slio.validate import ConfigError

    (tmp_path / "suite.toml").write_text(
        f'name = "bad"\ncameras = ["ms8"]\n{line}\n[[scene]]\nfile = "{REPO / "scenes" / "plane.toml"}"\n')
    with pytest.raises(ConfigError, match=match):
        load_suite(tmp_path / "suite.toml")
