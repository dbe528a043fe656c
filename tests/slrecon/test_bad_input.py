"""Bad input to slrecon's commands (issue 19): one error line naming the file and the field, exit
status 2, and nothing written (no output, no hidden partial sibling).

Each case runs the command line in-process (``main([...])``, stderr captured) on a small rendered
frame made wrong in one way. ``_refused`` is the whole check of a case.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from slrecon.cli import main

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def frame(tmp_path_factory) -> Path:
    """A 320 x 240 RGB plane frame through the icx204_endoscope sensor (image_dn uint16)."""
    out = tmp_path_factory.mktemp("bad_input") / "frame"
    subprocess.run([sys.executable, "-m", "slsim.cli", "render", str(ROOT / "scenes" / "plane.toml"), "--camera", "rgb",
                    "--sensor", "icx204_endoscope", "--width", "320", "--height", "240", "--spp", "1",
                    "--out", str(out)], check=True, cwd=ROOT, capture_output=True)
    return out


@pytest.fixture(scope="module")
def calib(frame) -> dict:
    """The frame's true calibration (frame.json's ``calibration``)."""
    return json.loads((frame / "frame.json").read_text())["calibration"]


def _refused(capsys, argv, out: Path, *needles: str) -> str:
    """Run ``slrecon ARGV``: exit 2, exactly one stderr line ``slrecon: error: ...`` holding every
    needle, ``out`` not written and no hidden sibling of it (``.NAME.partial-*``) left. Returns the line."""
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("slrecon: error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert not out.exists()
    assert not [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
    return lines[0]


def _image_dn(frame: Path) -> np.ndarray:
    with np.load(frame / "arrays.npz") as arrays:
        return arrays["image_dn"]


def _write_image(path: Path, image: np.ndarray) -> Path:
    """An image file as a user brings it: .npy by numpy, PNG/TIFF by OpenCV."""
    if path.suffix == ".npy":
        np.save(path, image)
    else:
        assert cv2.imwrite(str(path), image)
    return path


# --- A1: an 8-bit image ---------------------------------------------------------------------------

@pytest.mark.parametrize("suffix", [".png", ".tif", ".npy"])
def test_an_8_bit_image_is_refused(frame, tmp_path, capsys, suffix):
    """An 8-bit file is a display image (gamma-encoded), not linear sensor values: refused, saying
    what is expected and why; the same values in 16 bits decode."""
    calib = tmp_path / "calib.json"
    assert main(["truth-calib", str(frame), "--out", str(calib)]) == 0
    capsys.readouterr()
    image8 = (_image_dn(frame) >> 4).clip(0, 255).astype(np.uint8)
    path = _write_image(tmp_path / f"image8{suffix}", image8)
    _refused(capsys, ["decode", path, "--filters", "rgb", "--calib", calib, "--out", tmp_path / "out"],
             tmp_path / "out", f"{path}: dtype uint8: expected 16-bit integer or floating-point linear values",
             "gamma-encoded display image")
    path16 = _write_image(tmp_path / f"image16{suffix}", image8.astype(np.uint16))
    assert main(["decode", str(path16), "--filters", "rgb", "--calib", str(calib), "--method", "fast", "--no-figure",
                 "--out", str(tmp_path / "out16")]) == 0


# --- A2: a calibration no real camera has, or of another image size --------------------------------

def _with(calib: dict, **changes) -> dict:
    return {**json.loads(json.dumps(calib)), **changes}


def _bad_calibrations(calib: dict) -> dict[str, tuple[dict, tuple[str, ...]]]:
    """case -> (calibration dict, what the error line must say)."""
    (fx, _, cx), (_, fy, cy), _ = calib["K"]
    return {
        "another image size": (_with(calib, image_size_px=[1024, 768]),
                               ("image_size_px: (1024, 768) but the image is 320 x 240", "arrays.npz: image_dn")),
        "zero focal length": (_with(calib, K=[[0.0, 0, cx], [0, 0.0, cy], [0, 0, 1]]),
                              ("K: expected positive focal lengths",)),
        "enormous focal length": (_with(calib, K=[[1e9, 0, cx], [0, 1e9, cy], [0, 0, 1]]),
                                  ("K: focal length fx = 1e+09 px",)),
        "principal point far outside": (_with(calib, K=[[fx, 0, 1e6], [0, fy, cy], [0, 0, 1]]),
                                        ("K: principal point (1e+06, 119.5) px is far outside the 320 x 240 image",)),
        "last row not 0 0 1": (_with(calib, K=[[fx, 0, cx], [0, fy, cy], [0, 0, 2]]),
                               ("K: expected the form [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]",)),
        "skew": (_with(calib, K=[[fx, 5.0, cx], [0, fy, cy], [0, 0, 1]]), ("no skew",)),
        "non-finite K": (_with(calib, K=[[float("nan"), 0, cx], [0, fy, cy], [0, 0, 1]]),
                         ("K: contains non-finite values",)),
        "k1 = 1e10": (_with(calib, distortion=[1e10, 0, 0, 0, 0]), ("distortion[0] (k1): expected |k1| <= 100",)),
        "a wavelength in mm": (_with(calib, centre_wavelength_nm=[w * 1e-6 for w in calib["centre_wavelength_nm"]]),
                               ("centre_wavelength_nm: fibre 0, 1, 2", "expected 100-3000 nm")),
    }


@pytest.mark.parametrize("case", ["another image size", "zero focal length", "enormous focal length",
                                  "principal point far outside", "last row not 0 0 1", "skew", "non-finite K",
                                  "k1 = 1e10", "a wavelength in mm"])
@pytest.mark.parametrize("command", [["decode", "--method", "fast"], ["reconstruct", "--method", "fast"],
                                     ["reconstruct", "--truth-correspondences"]])
def test_an_implausible_calibration_is_refused(frame, calib, tmp_path, capsys, case, command):
    """Each gave "0 identified" (or every spot identified with the wrong camera) and exit 0."""
    bad, needles = _bad_calibrations(calib)[case]
    path = tmp_path / "calib.json"
    path.write_text(json.dumps(bad))
    _refused(capsys, [command[0], frame, *command[1:], "--calib", path, "--out", tmp_path / "out"], tmp_path / "out",
             f"{path}: ", *needles)
