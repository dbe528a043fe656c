"""The error budget's per-run device files (benchmarks/error_budget.py): a run that turns a camera effect off is
calibrated through a camera file the budget writes itself; that file must be the suite's camera with only the
``optics_set`` fields changed, or the run's calibration would not be its frames' camera."""
from __future__ import annotations

import importlib.util
from dataclasses import replace
from pathlib import Path

import slsim  # noqa: F401  (before drjit)
from slio.validate import read_toml
from slsim.camera import camera_file
from slsim.spec import frame_spec

REPO = Path(__file__).resolve().parents[2]


def _error_budget():
    spec = importlib.util.spec_from_file_location("error_budget", REPO / "benchmarks" / "error_budget.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_written_camera_file_is_the_camera_with_the_optics_overrides(tmp_path):
    toml_tables = _error_budget().toml_tables
    camera = read_toml(camera_file("icx204_rigid_endoscope"), what="camera file")
    scene = REPO / "scenes" / "plane.toml"
    same = tmp_path / "same.toml"
    same.write_text(toml_tables(camera))
    original, written = (frame_spec(scene, camera="ms8", sensor=s) for s in ("icx204_rigid_endoscope", str(same)))
    # read back: the same geometry, sensor model and optics (every string, number, list and bool survives)
    assert written.camera == original.camera and written.sensor == original.sensor
    assert written.optics == original.optics and read_toml(same, what="camera file") == camera
    camera["optics"] = {**camera["optics"], "defocus": False}
    off = tmp_path / "off.toml"
    off.write_text(toml_tables(camera))
    assert frame_spec(scene, camera="ms8", sensor=str(off)).optics == replace(original.optics, defocus=False)
