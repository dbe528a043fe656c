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
from tests.conftest import damage_npz

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def frame(tmp_path_factory) -> Path:
    """A 320 x 240 RGB plane frame through the icx204_endoscope sensor (image_dn uint16), with a
    white-light image (white_image_dn: a calibration pose's)."""
    out = tmp_path_factory.mktemp("bad_input") / "frame"
    subprocess.run([sys.executable, "-m", "slsim.cli", "render", str(ROOT / "scenes" / "plane.toml"), "--camera", "rgb",
                    "--sensor", "icx204_endoscope", "--width", "320", "--height", "240", "--spp", "1", "--white-image",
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


# --- A5: outputs checked before the work -------------------------------------------------------------

def _no_decoding(monkeypatch):
    """Make any decode a test failure: an output problem must be found before the work."""
    import slrecon.calibrate
    import slrecon.cli

    def decode(*args, **kwargs):
        raise AssertionError("decoded before the output was checked")

    monkeypatch.setattr(slrecon.cli, "decode_frame", decode)
    monkeypatch.setattr(slrecon.cli, "reconstruct_frame", decode)
    monkeypatch.setattr(slrecon.calibrate, "calibrate_frames", decode)  # imported by the command when it runs


def _commands(frame: Path, out: Path) -> dict[str, list]:
    return {"decode": ["decode", frame, "--out", out], "reconstruct": ["reconstruct", frame, "--calib",
                                                                        frame / "frame.json", "--out", out],
            "calibrate": ["calibrate", frame, "--out", out], "truth-calib": ["truth-calib", frame, "--out", out]}


COMMANDS = ("decode", "reconstruct", "calibrate", "truth-calib")


@pytest.mark.parametrize("command", COMMANDS)
def test_an_unwritable_out_is_an_error_before_any_work(frame, tmp_path, capsys, monkeypatch, command):
    _no_decoding(monkeypatch)
    (tmp_path / "a_file").write_text("in the way\n")
    out = tmp_path / "a_file" / "out"
    code = main([str(a) for a in _commands(frame, out)[command]])
    line = capsys.readouterr().err.strip()
    assert code == 2 and line == f"slrecon: error: {out}: cannot write in {out.parent} ({out.parent} is a file, " \
                                  f"not a directory)"


@pytest.mark.parametrize("command", COMMANDS)
def test_a_read_only_directory_is_an_error_before_any_work(frame, tmp_path, capsys, monkeypatch, command):
    """(The tests may run as root, for whom no directory is read-only: the probe is made to fail.)"""
    import tempfile

    def read_only(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    _no_decoding(monkeypatch)
    monkeypatch.setattr(tempfile, "mkdtemp", read_only)
    out = tmp_path / "out"
    _refused(capsys, _commands(frame, out)[command], out, f"{out}: cannot write in {tmp_path} (Permission denied)")


@pytest.mark.parametrize("command", COMMANDS)
def test_force_replaces_only_what_this_project_wrote(frame, tmp_path, capsys, monkeypatch, command):
    """--force replaced any directory or file (a user's data directory given as --out by mistake)."""
    _no_decoding(monkeypatch)
    if command in ("calibrate", "truth-calib"):
        foreign = kept = tmp_path / "notes.json"
    else:
        foreign = tmp_path / "data"
        foreign.mkdir()
        kept = foreign / "decode.json"  # the name alone does not make it a decode
    kept.write_text('{"mine": true}\n')
    what = {"decode": "decode directory", "reconstruct": "reconstruction directory"}.get(command, "calibration file")
    code = main([str(a) for a in [*_commands(frame, foreign)[command], "--force"]])
    line = capsys.readouterr().err.strip()
    assert code == 2 and line == f"slrecon: error: {foreign}: exists and is not a {what} this project wrote: --force " \
                                  f"replaces only those (remove it yourself, or choose another --out)"
    assert kept.read_text() == '{"mine": true}\n'
    code = main([str(a) for a in _commands(frame, foreign)[command]])  # and without --force: it exists
    assert code == 2 and "already exists (use --force to replace it)" in capsys.readouterr().err


def test_force_replaces_a_decode_and_a_calibration_of_this_project(frame, tmp_path, capsys):
    out, calib = tmp_path / "dec", tmp_path / "calib.json"
    for _ in range(2):
        assert main(["decode", str(frame), "--method", "fast", "--no-figure", "--out", str(out), "--force"]) == 0
        assert main(["truth-calib", str(frame), "--out", str(calib), "--force"]) == 0
        assert main(["reconstruct", str(frame), "--calib", str(calib), "--truth-correspondences", "--no-mesh",
                     "--out", str(tmp_path / "rec"), "--force"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calib.json", "dec", "rec"]


# --- A6: a damaged frame directory ---------------------------------------------------------------------

@pytest.mark.parametrize("how", ["truncated", "corrupted"])
@pytest.mark.parametrize("command, member", [("decode", "image_dn"), ("reconstruct", "image_dn"),
                                             ("calibrate", "white_image_dn")])
def test_a_damaged_arrays_npz_is_one_error_line_naming_it(frame, tmp_path, capsys, how, command, member):
    """Every command that reads a frame's arrays names the archive (and the member it could not read);
    calibrate read the white-light image with np.load, and a corrupted member was a zlib traceback."""
    damaged = tmp_path / "damaged"
    shutil.copytree(frame, damaged)
    damage_npz(damaged / "arrays.npz", how, member)
    out = tmp_path / ("out.json" if command == "calibrate" else "out")
    argv = {"decode": ["decode", damaged, "--method", "fast"],
            "reconstruct": ["reconstruct", damaged, "--calib", frame / "frame.json", "--method", "fast"],
            "calibrate": ["calibrate", damaged, "--method", "fast"]}[command]
    needle = "not a readable npz archive" if how == "truncated" else f"{member}: unreadable"
    _refused(capsys, [*argv, "--out", out], out, f"{damaged / 'arrays.npz'}: {needle}")


def test_truth_calib_reads_frame_json_alone(frame, tmp_path, capsys):
    """truth-calib writes frame.json's calibration: a damaged arrays.npz does not concern it, a damaged
    frame.json is one error line naming it."""
    damaged = tmp_path / "damaged"
    shutil.copytree(frame, damaged)
    damage_npz(damaged / "arrays.npz", "truncated")
    assert main(["truth-calib", str(damaged), "--out", str(tmp_path / "calib.json")]) == 0
    assert json.loads((tmp_path / "calib.json").read_text())["K"] == json.loads((frame / "frame.json").read_text())[
        "calibration"]["K"]
    text = (damaged / "frame.json").read_text()
    (damaged / "frame.json").write_text(text[:len(text) // 2])
    _refused(capsys, ["truth-calib", damaged, "--out", tmp_path / "out.json"], tmp_path / "out.json",
             f"{damaged / 'frame.json'}: not valid JSON")


def test_a_damaged_scene_mesh_is_one_error_line_naming_it(frame, tmp_path, capsys):
    """reconstruct scores against the frame's scene.ply: a truncated one was an IndexError traceback."""
    damaged = tmp_path / "damaged"
    shutil.copytree(frame, damaged)
    mesh = (damaged / "scene.ply").read_bytes()
    (damaged / "scene.ply").write_bytes(mesh[:len(mesh) // 2])
    _refused(capsys, ["reconstruct", damaged, "--calib", frame / "frame.json", "--truth-correspondences",
                      "--out", tmp_path / "out"], tmp_path / "out", f"{damaged / 'scene.ply'}: not a readable mesh")


# --- the numeric options --------------------------------------------------------------------------------

@pytest.mark.parametrize("command, option, value, needle", [
    ("decode", "--plane-z-mm", "nan", "expected a finite number, got nan"),
    ("decode", "--plane-z-mm", "inf", "expected a finite number, got inf"),
    ("decode", "--plane-z-mm", "0", "expected a number > 0, got 0.0"),
    ("decode", "--black-level", "nan", "expected a finite number, got nan"),
    ("decode", "--black-level", "-5", "expected a number >= 0, got -5.0"),
    ("reconstruct", "--plane-z-mm", "-100", "expected a number > 0, got -100.0"),
    ("reconstruct", "--max-residual-mm", "-1", "expected a number > 0, got -1.0"),
    ("reconstruct", "--max-residual-mm", "inf", "expected a finite number, got inf"),
    ("calibrate", "--square-mm", "nan", "expected a finite number, got nan"),
    ("calibrate", "--hollow-fraction", "1", "expected a fraction >= 0 and < 1 of the square, got 1.0"),
    ("calibrate", "--min-poses-per-ray", "1", "expected an integer >= 2 (a ray needs two points), got 1"),
    ("calibrate", "--max-point-residual-mm", "nan", "expected a finite number, got nan"),
    ("calibrate", "--board", "0x6", "0x6: board: inner_corners: expected two integers >= 2")])
def test_a_bad_number_names_its_option(frame, tmp_path, capsys, monkeypatch, command, option, value, needle):
    """They raised errors naming an options class's field (ReconstructOptions.max_residual_mm), the image
    file (--black-level) or nothing (--plane-z-mm inf: every spot unidentified, exit 0)."""
    _no_decoding(monkeypatch)
    argv = {"decode": ["decode", frame], "reconstruct": ["reconstruct", frame, "--calib", frame / "frame.json"],
            "calibrate": ["calibrate", frame, "--board", "9x6", "--square-mm", "5"]}[command]
    if option == "--black-level":  # an image file's option
        argv = ["decode", _write_image(tmp_path / "image.png", _image_dn(frame)), "--filters", "rgb", "--calib",
                frame / "frame.json"]
    _refused(capsys, [*argv, option, value, "--out", tmp_path / "out"], tmp_path / "out", f"error: {option}", needle)
