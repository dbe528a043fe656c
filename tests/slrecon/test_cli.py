"""``slrecon decode``: outputs, metrics on rendered sensor frames, error messages, atomic writes."""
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
from slrecon.cli import build_parser, main
from slrecon.decode import DECODE_METHODS
from slrecon.figures import CANVAS_PX
from slrecon.geometry import load_calibration

ROOT = Path(__file__).resolve().parents[2]


def _render(out: Path, camera: str, scene: str = "plane") -> Path:
    subprocess.run([sys.executable, "-m", "slsim.cli", "render", str(ROOT / "scenes" / f"{scene}.toml"), "--camera",
                    camera, "--sensor", "icx204_endoscope", "--width", "640", "--height", "480", "--spp", "4",
                    "--out", str(out)], check=True, cwd=ROOT, capture_output=True)
    return out


@pytest.fixture(scope="session")
def frames(tmp_path_factory) -> dict[str, Path]:
    """640 x 480 frames with the icx204_endoscope sensor (image_dn: demosaiced RGB / 8-band stack)."""
    d = tmp_path_factory.mktemp("slrecon_cli")
    return {"rgb": _render(d / "rgb", "rgb"), "ms8": _render(d / "ms8", "ms8")}


def _run(argv, capsys):
    code = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.mark.parametrize("camera, method", [("ms8", "ncut"), ("rgb", "fast")])
def test_decode_writes_spots_json_and_figure(frames, tmp_path, capsys, camera, method):
    out = tmp_path / "dec"
    code, stdout, err = _run(["decode", frames[camera], "--method", method, "--out", out], capsys)
    assert code == 0, err
    assert "identification Sen" in stdout
    assert sorted(p.name for p in out.iterdir()) == ["calibration.json", "decode.json", "decode.png", "spots.csv"]
    summary = json.loads((out / "decode.json").read_text())
    m = summary["metrics"]
    assert summary["method"] == method and summary["image_source"] == "image_dn"
    assert summary["segment_method"] == DECODE_METHODS[method]  # "fast" segments with the watershed
    # what was decoded: the image's digest, and the calibration the spots were identified with (issue 20)
    own = frames[camera] / "frame.json"
    assert len(summary["image_sha256"]) == 64 and summary["calibration"] == f"{own}: calibration"
    assert load_calibration(out / "calibration.json").difference(load_calibration(own)) is None
    assert m["sen_d"] >= 0.95 and m["pre_d"] >= 0.98 and m["pre_i"] >= 0.99 and m["sen_i"] >= 0.9
    with (out / "spots.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == summary["n_spots"]
    cols = rows[0].keys()
    for c in ("u_px", "v_px", "area_px", "wavelength_nm", "fibre_id", "confidence", "truth_fibre_id"):
        assert c in cols
    assert sum(k.startswith("colour_") for k in cols) == (8 if camera == "ms8" else 3) + 1  # + colour_sigma_rad
    ident = [r for r in rows if int(r["fibre_id"]) >= 0]
    assert all(0.0 < float(r["confidence"]) <= 1.0 for r in ident)
    right = sum(r["fibre_id"] == r["truth_fibre_id"] for r in ident)
    assert right / len(ident) == pytest.approx(m["pre_i"], abs=0.02)
    # the 8-band camera decodes wavelengths to ~1 nm; RGB poorly in the blue
    if camera == "ms8":
        from slrecon.inputs import read_frame
        lam = read_frame(frames[camera]).meta["calibration"]["centre_wavelength_nm"]
        err = [abs(float(r["wavelength_nm"]) - lam[int(r["fibre_id"])]) for r in ident]
        assert np.median(err) < 1.5


def test_filters_file_and_calib_file(frames, tmp_path, capsys):
    """--filters CURVES.csv (the ms8 bands written as a CSV) and --calib FILE.json give the same result."""
    from slio.filters import load_filter_set

    f = load_filter_set("ms8")
    csv_path = tmp_path / "ms8.csv"
    lines = [CSV_PROVENANCE + "wavelength_nm," + ",".join(f.names)]
    # 17 significant digits write each float64 exactly: both decodes see the same curves, so their
    # metrics are equal (not merely close, which would leave a near-threshold decision to rounding)
    lines += [f"{w:.17g}," + ",".join(f"{t:.17g}" for t in f.transmission[:, i])
              for i, w in enumerate(f.wavelength_nm)]
    csv_path.write_text("\n".join(lines) + "\n")
    meta = json.loads((frames["ms8"] / "frame.json").read_text())
    calib = meta["calibration"]
    assert calib["distortion"] == meta["record"]["camera"]["distortion"]  # the true lens distortion
    calib_path = tmp_path / "calib.json"
    calib_path.write_text(json.dumps(calib))
    code, _, err = _run(["decode", frames["ms8"], "--method", "fast", "--filters", csv_path, "--calib", calib_path,
                         "--out", tmp_path / "a", "--no-figure"], capsys)
    assert code == 0, err
    code, _, err = _run(["decode", frames["ms8"], "--method", "fast", "--out", tmp_path / "b", "--no-figure"], capsys)
    assert code == 0, err
    a = json.loads((tmp_path / "a" / "decode.json").read_text())
    b = json.loads((tmp_path / "b" / "decode.json").read_text())
    assert a["metrics"] == b["metrics"] and not (tmp_path / "a" / "decode.png").exists()
    assert a["calibration_warnings"] == [] and b["calibration_warnings"] == []


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("slrecon: error: ")
    return lines[0]


def test_bad_inputs_exit_2_with_one_line(frames, tmp_path, capsys):
    out = tmp_path / "o"
    # not a frame directory
    code, _, err = _run(["decode", tmp_path, "--out", out], capsys)
    assert code == 2 and "frame.json: not found" in _one_error_line(err)
    code, _, err = _run(["decode", tmp_path / "missing", "--out", out], capsys)
    assert code == 2 and "not a directory" in _one_error_line(err)
    # channel count mismatch between the filters and the image
    three = tmp_path / "three.csv"
    three.write_text(CSV_PROVENANCE + "wavelength_nm,a,b,c\n400,1,0,0\n550,0,1,0\n700,0,0,1\n")
    code, _, err = _run(["decode", frames["ms8"], "--filters", three, "--out", out], capsys)
    line = _one_error_line(err)
    assert code == 2 and "three.csv" in line and "3 channels" in line and "has 8" in line
    # a broken filter file, a broken calibration file
    (tmp_path / "bad.csv").write_text(CSV_PROVENANCE + "lambda,a\n400,1\n")
    code, _, err = _run(["decode", frames["ms8"], "--filters", tmp_path / "bad.csv", "--out", out], capsys)
    assert code == 2 and "bad.csv: line 5, column 1" in _one_error_line(err)
    (tmp_path / "uncited.csv").write_text("wavelength_nm,a\n400,1\n500,1\n")  # curves must say where they come from
    code, _, err = _run(["decode", frames["ms8"], "--filters", tmp_path / "uncited.csv", "--out", out], capsys)
    assert code == 2 and "uncited.csv: provenance.source: expected a non-empty string" in _one_error_line(err)
    (tmp_path / "calib.json").write_text(json.dumps({"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}))
    code, _, err = _run(["decode", frames["ms8"], "--calib", tmp_path / "calib.json", "--out", out], capsys)
    assert code == 2 and "calib.json: projector_centre_mm: missing" in _one_error_line(err)
    # wrong method, existing output
    with pytest.raises(SystemExit) as exc:
        main(["decode", str(frames["ms8"]), "--method", "kmeans", "--out", str(out)])
    assert exc.value.code == 2
    capsys.readouterr()
    out.mkdir()
    code, _, err = _run(["decode", frames["ms8"], "--out", out], capsys)
    assert code == 2 and "already exists" in _one_error_line(err)
    assert not any(p.name.startswith(".o.partial") for p in tmp_path.iterdir())


def test_channel_mismatch_in_the_frame_itself(frames, tmp_path, capsys):
    """frame.json lists 3 channels but image_dn has 8: the error names arrays.npz and the field."""
    import shutil

    bad = tmp_path / "bad_frame"
    shutil.copytree(frames["ms8"], bad)
    meta = json.loads((bad / "frame.json").read_text())
    meta["channels"] = ["a", "b", "c"]
    (bad / "frame.json").write_text(json.dumps(meta))
    code, _, err = _run(["decode", bad, "--out", tmp_path / "o"], capsys)
    line = _one_error_line(err)
    assert code == 2 and "arrays.npz: image_dn: has 8 channels" in line


def test_output_is_atomic_on_failure(frames, tmp_path, monkeypatch, capsys):
    """A failure while writing (here: the figure) leaves neither the output nor a partial directory;
    an error that is not the input's is a bug: its traceback and a request to report it, status 70."""
    import slrecon.outputs

    def boom(*a, **k):
        raise RuntimeError("figure failed")

    monkeypatch.setattr(slrecon.outputs, "plot_decode", boom)
    out = tmp_path / "o"
    assert main(["decode", str(frames["rgb"]), "--method", "fast", "--out", str(out)]) == 70
    err = capsys.readouterr().err
    assert "RuntimeError: figure failed" in err and "this is a bug in slrecon" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", [["decode", "f"], ["calibrate", "t"], ["reconstruct", "f", "--calib", "c"]])
def test_every_command_takes_the_decoders_of_the_method_table(command, capsys):
    """One table of decoder names (slrecon.decode.DECODE_METHODS) gives every command's --method
    choices, passed on as they are (no command translates them)."""
    for method in DECODE_METHODS:
        assert build_parser().parse_args([*command, "--out", "o", "--method", method]).method == method
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args([*command, "--out", "o", "--method", "watershed"])  # a segmentation, not a decoder
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "--method: invalid choice" in err and "watershed" in err and all(m in err for m in DECODE_METHODS)


def test_decode_imports_no_plotting_library(frames, tmp_path):
    """Issue 20: a decode imports neither matplotlib nor skimage, with the figure (drawn with OpenCV)
    or without it (``--no-figure``: no decode.png); the figure is the canvas's size."""
    for flags, figure in (([], True), (["--no-figure"], False)):
        out = tmp_path / ("figure" if figure else "none")
        code = ("import sys\n"
                "from slrecon.cli import main\n"
                f"code = main(['decode', {str(frames['rgb'])!r}, '--method', 'fast', *{flags!r}, '--out', "
                f"{str(out)!r}])\n"
                "print(code, sorted({m.split('.')[0] for m in sys.modules} & {'matplotlib', 'skimage'}))\n")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
        assert r.returncode == 0, r.stderr
        assert r.stdout.splitlines()[-1] == "0 []"
        written = ["calibration.json", "decode.json", *(["decode.png"] if figure else []), "spots.csv"]
        assert sorted(p.name for p in out.iterdir()) == written
    picture = cv2.imread(str(tmp_path / "figure" / "decode.png"))
    assert picture.shape == (CANVAS_PX[1], CANVAS_PX[0], 3) and picture.any()


def test_module_entry_point(frames, tmp_path):
    r = subprocess.run([sys.executable, "-m", "slrecon.cli", "decode", str(frames["rgb"]), "--method", "fast",
                        "--out", str(tmp_path / "o"), "--no-figure"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"wrote {tmp_path / 'o'}")
