"""The command line as a user runs it: a frame on disk, and one clear error line for bad input."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import slsim
from slsim.frame import FrameFormatError

REPO = Path(__file__).resolve().parents[1]


def _slsim(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "slsim.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=600)


def test_render_writes_a_labelled_frame_that_renders_again_bit_for_bit(tmp_path):
    out = tmp_path / "frame"
    run = _slsim("render", REPO / "scenes" / "plane.toml", "--camera", "rgb", "--spp", "2", "--seed", "7",
                 "--width", "128", "--height", "96", "--out", out)
    assert run.returncode == 0, run.stderr
    assert "127/127 spots visible" in run.stdout
    for name in ("frame.json", "arrays.npz", "spots.csv", "scene.ply", "preview.png", "labels.png"):
        assert (out / name).is_file(), name
    frame = slsim.load_frame(out)
    assert frame.image.shape == (96, 128, 3) and frame.image.dtype == np.float32
    assert frame.channels == ("blue", "green", "red")
    assert frame.label.shape == (96, 128) and frame.depth_mm.shape == (96, 128)
    assert frame.visible.sum() == 127 and len(frame.spots["fibre_id"]) == 127
    assert frame.record["render"]["seed"] == 7 and frame.calibration["image_size_px"] == [128, 96]
    again = tmp_path / "again"
    run = _slsim("rerender", out, "--out", again)
    assert run.returncode == 0, run.stderr
    np.testing.assert_array_equal(slsim.load_frame(again).image, frame.image)
    # an existing output is not replaced without --force
    run = _slsim("rerender", out, "--out", again)
    assert run.returncode == 2 and "already exists" in run.stderr


@pytest.mark.parametrize("case", ["unknown camera", "filter columns", "misspelt field", "missing field",
                                  "negative spp", "missing scene"])
def test_bad_input_gives_one_clear_error_line_and_no_output(tmp_path, case):
    scene = REPO / "scenes" / "plane.toml"
    camera = "ms8"
    spp = "4"
    expected: tuple[str, ...]
    if case == "unknown camera":
        camera, expected = "rgbx", ("camera", "rgbx")
    elif case == "filter columns":
        bad = tmp_path / "filters.csv"
        bad.write_text("# source: t\n# units: t\n# licence: t\n# kind: measured\nwavelength,red\n400,1\n500,1\n")
        camera, expected = str(bad), ("filters.csv", "wavelength")
    elif case == "misspelt field":
        scene = tmp_path / "scene.toml"
        scene.write_text((REPO / "scenes" / "plane.toml").read_text().replace("albedo =", "albedoo ="))
        expected = ("scene.toml", "shape[0].albedoo", "unknown field")
    elif case == "missing field":
        scene = tmp_path / "scene.toml"
        scene.write_text((REPO / "scenes" / "plane.toml").read_text().replace("size_mm =", "# size_mm ="))
        expected = ("scene.toml", "shape[0].size_mm", "missing")
    elif case == "negative spp":
        spp, expected = "-3", ("--spp", "-3")
    else:
        scene, expected = tmp_path / "nothing.toml", ("nothing.toml", "not found")
    out = tmp_path / "out"
    run = _slsim("render", scene, "--camera", camera, "--spp", spp, "--out", out)
    assert run.returncode != 0
    lines = [line for line in run.stderr.splitlines() if line.strip()]
    if case == "negative spp":  # argparse prints its usage line first, then the error
        lines = lines[-1:]
    assert len(lines) == 1, run.stderr
    for word in expected:
        assert word in lines[0], (word, lines[0])
    assert not out.exists()
    assert not list(tmp_path.glob(".out.partial-*"))


def test_load_frame_rejects_a_directory_that_is_not_a_frame(tmp_path):
    with pytest.raises(FrameFormatError, match="frame.json: not found"):
        slsim.load_frame(tmp_path)
    (tmp_path / "frame.json").write_text('{"format": "slsim-frame", "format_version": 99}')
    with pytest.raises(FrameFormatError, match="format_version: expected 1, got 99"):
        slsim.load_frame(tmp_path)


@pytest.mark.parametrize("bands", [4, 8, 16])
def test_filter_ablation_sets_render_end_to_end(tmp_path, bands):
    """4, 8 and 16 equally spaced bands from TOML files: no code changes, one command each."""
    out = tmp_path / f"equal{bands}"
    run = _slsim("render", REPO / "scenes" / "plane.toml", "--camera", REPO / "filters" / f"equal{bands:02d}.toml",
                 "--spp", "2", "--width", "96", "--height", "72", "--out", out)
    assert run.returncode == 0, run.stderr
    frame = slsim.load_frame(out)
    assert frame.image.shape == (72, 96, bands) and len(frame.band_time_s) == bands  # a filter wheel
    # every band sees light: the bands tile 420-750 nm, where the fibres emit
    assert np.all(frame.image.sum(axis=(0, 1)) > 0)


def test_render_through_a_named_camera_sensor(tmp_path):
    out = tmp_path / "rgb"
    run = _slsim("render", REPO / "scenes" / "plane.toml", "--camera", "rgb", "--sensor", "icx204_endoscope",
                 "--spp", "2", "--width", "128", "--height", "96", "--out", out)
    assert run.returncode == 0, run.stderr
    frame = slsim.load_frame(out)
    assert frame.raw_dn.shape == (96, 128) and frame.image_dn.shape == (96, 128, 3)
    assert frame.record["camera"]["distortion"][0] == -0.15  # geometry from cameras/icx204_endoscope.toml
    assert (out / "preview_dn.png").is_file()


@pytest.mark.parametrize("case", ["band outside range", "zero fwhm", "bit depth", "csv not increasing"])
def test_bad_camera_input_names_file_and_field(tmp_path, case):
    args = ["--camera", "ms8"]
    if case in ("band outside range", "zero fwhm"):
        text = (REPO / "filters" / "equal04.toml").read_text()
        text = text.replace("centre_nm = 461.2500", "centre_nm = 900.0") if case == "band outside range" \
            else text.replace("fwhm_nm = 103.1250", "fwhm_nm = 0.0", 1)
        (tmp_path / "bands.toml").write_text(text)
        args = ["--camera", tmp_path / "bands.toml"]
        expected = ("bands.toml", "band[0].centre_nm" if case == "band outside range" else "band[0].fwhm_nm")
    elif case == "bit depth":
        text = (REPO / "cameras" / "icx204_endoscope.toml").read_text().replace("bit_depth = 12", "bit_depth = 0")
        (tmp_path / "cam.toml").write_text(text)
        args += ["--sensor", tmp_path / "cam.toml"]
        expected = ("cam.toml", "bit_depth")
    else:
        (tmp_path / "curves.csv").write_text("# source: t\n# units: t\n# licence: t\n# kind: measured\n"
                                             "wavelength_nm,a\n400,0.5\n390,0.6\n")
        args = ["--camera", tmp_path / "curves.csv"]
        expected = ("curves.csv", "wavelength")
    out = tmp_path / "out"
    run = _slsim("render", REPO / "scenes" / "plane.toml", *args, "--spp", "1", "--out", out)
    lines = [line for line in run.stderr.splitlines() if line.strip()]
    assert run.returncode == 2 and len(lines) == 1, run.stderr
    for word in expected:
        assert word in lines[0], (word, lines[0])
    assert not out.exists()
