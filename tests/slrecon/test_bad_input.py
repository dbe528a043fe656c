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
