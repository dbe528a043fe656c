"""A suite's frames are built from one frame specification: every setting the suite gives (capture,
render settings, probe, pose) reaches the rendered frame's record, and the record renders it again."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import slsim
from slbench.run import run_suite
from slbench.suite import load_suite

REPO = Path(__file__).resolve().parents[2]


def test_suite_settings_reach_the_frame_records(tmp_path, variant):
    (tmp_path / "probe.toml").write_text("[probe]\npermutation_seed = 11\n")
    (tmp_path / "suite.toml").write_text(
        'name = "settings"\ncameras = ["ms8"]\nsensor = "none"\nspp = 1\nwidth_px = 96\nheight_px = 72\n'
        'methods = ["fast"]\nmanual = false\nprobe = "probe.toml"\n'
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
    assert record["scene"]["pose"] == {"rotate_deg": [0.0, 10.0, 0.0], "translate_mm": [0.0, 0.0, 0.0]}
    assert json.loads((frame_dir / "frame.json").read_text())["record"] == record
    # the record is the whole specification: rendering it again gives the cached frame, pose included
    from slsim.pipeline import render_record

    np.testing.assert_array_equal(render_record(record).image, slsim.load_frame(frame_dir).image)
