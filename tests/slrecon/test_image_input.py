"""``slrecon decode IMAGE --filters F --calib C``: a bare image file decodes like its frame directory.

A small rendered frame's ``image_dn`` is written as the files a user brings (16-bit PNG and TIFF,
a multi-page TIFF, .npy, .npz) with its true calibration (``slrecon truth-calib``); decoding the
file must find the same spots, colours and fibres as decoding the frame. The 8-band frame is a
snapshot capture (one exposure for all bands), as a bare image file has no exposure times.
"""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import CSV_PROVENANCE
from slrecon.cli import main

ROOT = Path(__file__).resolve().parents[2]
SPOT_COLUMNS = ("u_px", "v_px", "area_px", "fibre_id")


def _run(argv, capsys):
    code = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("slrecon: error: ")
    return lines[0]


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> dict[str, tuple[Path, Path, np.ndarray, float]]:
    """camera -> (frame dir, its true calibration file, image_dn (H, W, C) uint16, black level DN);
    320 x 240 plane frames through the icx204_endoscope sensor."""
    d = tmp_path_factory.mktemp("image_input")
    out = {}
    for camera, capture in (("rgb", "auto"), ("ms8", "snapshot")):
        frame = d / camera
        subprocess.run([sys.executable, "-m", "slsim.cli", "render", str(ROOT / "scenes" / "plane.toml"), "--camera",
                        camera, "--sensor", "icx204_endoscope", "--capture", capture, "--width", "320", "--height",
                        "240", "--spp", "2", "--out", str(frame)], check=True, cwd=ROOT, capture_output=True)
        calib = d / f"{camera}_calib.json"
        assert main(["truth-calib", str(frame), "--out", str(calib)]) == 0
        with np.load(frame / "arrays.npz") as a:
            image_dn = a["image_dn"]
        black = json.loads((frame / "frame.json").read_text())["record"]["sensor"]["black_level_dn"]
        out[camera] = (frame, calib, image_dn, float(black))
    return out


def _spots(out: Path) -> list[dict]:
    with (out / "spots.csv").open() as f:
        return list(csv.DictReader(f))


def _decode(capsys, source, out, *options) -> list[dict]:
    code, stdout, err = _run(["decode", source, "--method", "fast", "--out", out, "--no-figure", *options], capsys)
    assert code == 0, err
    assert stdout.startswith(f"wrote {out}:")
    return _spots(out)


@pytest.fixture(scope="module")
def frame_spots(frames, tmp_path_factory) -> dict[str, list[dict]]:
    """camera -> spots.csv rows of the frame directory's own decode."""
    d = tmp_path_factory.mktemp("frame_decodes")
    rows = {}
    for camera, (frame, *_rest) in frames.items():
        assert main(["decode", str(frame), "--method", "fast", "--out", str(d / camera), "--no-figure"]) == 0
        rows[camera] = _spots(d / camera)
    return rows


def _assert_same_spots(got: list[dict], want: list[dict], colours: dict[str, str]):
    """Same spots, positions, areas and fibres; colour columns matched by channel name."""
    assert len(got) == len(want) > 100
    assert sum(int(r["fibre_id"]) >= 0 for r in got) > 100
    for g, w in zip(got, want, strict=True):
        assert all(g[c] == w[c] for c in SPOT_COLUMNS), (g, w)
        for gc, wc in colours.items():
            assert float(g[gc]) == pytest.approx(float(w[wc]), abs=2e-6)


def _same_colours(names) -> dict[str, str]:
    return {f"colour_{n}": f"colour_{n}" for n in names}


def test_rgb_png_tiff_and_npy_decode_like_the_frame(frames, frame_spots, tmp_path, capsys):
    """cv2.imwrite stores the (blue, green, red) image_dn as an RGB file; read back by name."""
    frame, calib, image_dn, black = frames["rgb"]
    want = frame_spots["rgb"]
    colours = _same_colours(("blue", "green", "red"))
    for suffix in (".png", ".tif"):
        path = tmp_path / f"image{suffix}"
        assert cv2.imwrite(str(path), image_dn)
        got = _decode(capsys, path, tmp_path / f"out{suffix}", "--filters", "rgb", "--calib", calib,
                      "--black-level", black)
        _assert_same_spots(got, want, colours)
        assert "truth_fibre_id" not in got[0]  # no truth in a bare image
    np.save(tmp_path / "image.npy", image_dn.astype(np.float32) - black)  # black level already removed
    got = _decode(capsys, tmp_path / "image.npy", tmp_path / "out_npy", "--filters", "rgb", "--calib", calib)
    _assert_same_spots(got, want, colours)
    summary = json.loads((tmp_path / "out_npy" / "decode.json").read_text())
    assert summary["image_source"] == "file" and summary["metrics"] is None
    assert summary["frame"] == str(tmp_path / "image.npy")


def test_colour_file_channels_are_taken_by_name(frames, frame_spots, tmp_path, capsys):
    """A filter set with columns red, green, blue (the reverse of rgb's order) reads the same PNG in
    its own order: the spots and fibres do not change, the colour columns follow the names."""
    from slio.filters import load_filter_set

    frame, calib, image_dn, black = frames["rgb"]
    rgb = load_filter_set("rgb")
    curves = tmp_path / "red_green_blue.csv"
    lines = [CSV_PROVENANCE + "wavelength_nm,red,green,blue"]
    lines += [f"{w:g}," + ",".join(f"{t:.8g}" for t in rgb.transmission[::-1, i])
              for i, w in enumerate(rgb.wavelength_nm)]
    curves.write_text("\n".join(lines) + "\n")
    png = tmp_path / "image.png"
    cv2.imwrite(str(png), image_dn)
    got = _decode(capsys, png, tmp_path / "out", "--filters", curves, "--calib", calib, "--black-level", black)
    _assert_same_spots(got, frame_spots["rgb"], _same_colours(("red", "green", "blue")))
    assert list(got[0]).index("colour_red") < list(got[0]).index("colour_blue")


def test_ms8_multipage_tiff_and_npz_decode_like_the_frame(frames, frame_spots, tmp_path, capsys):
    frame, calib, image_dn, black = frames["ms8"]
    want = frame_spots["ms8"]
    colours = _same_colours([f"b{nm}" for nm in range(440, 721, 40)])
    tif = tmp_path / "bands.tiff"
    assert cv2.imwritemulti(str(tif), [image_dn[..., c] for c in range(8)])  # one page per band
    got = _decode(capsys, tif, tmp_path / "out_tif", "--filters", "ms8", "--calib", calib, "--black-level", black)
    _assert_same_spots(got, want, colours)
    np.savez_compressed(tmp_path / "bands.npz", anything=image_dn)
    got = _decode(capsys, tmp_path / "bands.npz", tmp_path / "out_npz", "--filters", "ms8", "--calib", calib,
                  "--black-level", black)
    _assert_same_spots(got, want, colours)


def test_bad_image_inputs_exit_2_with_one_line(frames, tmp_path, capsys):
    frame, calib, image_dn, black = frames["rgb"]
    out = tmp_path / "o"
    png = tmp_path / "image.png"
    cv2.imwrite(str(png), image_dn)

    def error(source, *options) -> str:
        code, _, err = _run(["decode", source, "--out", out, *options], capsys)
        assert code == 2 and not out.exists()
        return _one_error_line(err)

    # no filter set / calibration for a bare image
    line = error(png)
    assert f"{png}: " in line and "--filters and --calib" in line
    line = error(png, "--filters", "rgb")
    assert f"{png}: " in line and "pass --calib" in line
    # channel count vs the filter set
    line = error(png, "--filters", "ms8", "--calib", calib)
    assert f"{png}: has 3 channels but the filter set ms8 has 8" in line
    # unreadable, missing, of an unknown kind, not one array, not numbers
    (tmp_path / "junk.tif").write_bytes(b"not an image")
    assert f"{tmp_path / 'junk.tif'}: cannot read it as an image" in error(tmp_path / "junk.tif", "--filters", "rgb",
                                                                            "--calib", calib)
    assert "not found" in error(tmp_path / "nope.png", "--filters", "rgb", "--calib", calib)
    (tmp_path / "junk.npy").write_bytes(b"not an array")
    assert f"{tmp_path / 'junk.npy'}: not a readable .npy file" in error(tmp_path / "junk.npy", "--filters", "rgb",
                                                                          "--calib", calib)
    np.savez(tmp_path / "two.npz", a=image_dn, b=image_dn)
    assert "expected an archive of one image array, got 2 (a, b)" in error(tmp_path / "two.npz", "--filters", "rgb",
                                                                            "--calib", calib)
    np.save(tmp_path / "complex.npy", image_dn.astype(np.complex64))
    assert "dtype complex64: expected integer or floating-point" in error(tmp_path / "complex.npy", "--filters",
                                                                          "rgb", "--calib", calib)
    np.save(tmp_path / "4d.npy", image_dn[None])
    assert "expected an image of shape (H, W, C) or (H, W)" in error(tmp_path / "4d.npy", "--filters", "rgb",
                                                                     "--calib", calib)
    # --black-level belongs to image files (a frame records its own)
    assert "--black-level: only for an image file" in error(frame, "--black-level", "64")
    assert "--black-level: expected a finite number" in error(png, "--filters", "rgb", "--calib", calib,
                                                            "--black-level", "nan")
