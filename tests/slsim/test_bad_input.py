"""Every bad input of slsim's command line gives one error line naming the file and the field, a
non-zero exit, and leaves nothing behind (issue 19's cases, each as a user would meet it)."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import hypothesis.strategies as st
import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings

from slio.errors import InputError
from tests.conftest import CSV_PROVENANCE

REPO = Path(__file__).resolve().parents[2]
PLANE = (REPO / "scenes" / "plane.toml").read_text()
SPHERE = (REPO / "scenes" / "sphere.toml").read_text()
HEART = (REPO / "scenes" / "heart_phantom.toml").read_text()
SMALL = ["--width", "64", "--height", "48", "--spp", "1"]


def _slsim(*args, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "slsim.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=600)


def _scene(tmp_path: Path, text: str, name: str = "scene.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _bad_mesh(tmp_path: Path) -> str:
    box = trimesh.creation.box(extents=(40.0, 40.0, 10.0))
    vertices = box.vertices.copy()
    vertices[3] = np.nan
    trimesh.Trimesh(vertices, box.faces, process=False).export(tmp_path / "bad.ply")
    return ('name = "m"\n[[shape]]\ntype = "mesh"\nfile = "bad.ply"\ntranslate_mm = [0.0, 0.0, 100.0]\n'
            'albedo = 0.5\n')


def _filters(tmp_path: Path, name: str, text: str) -> str:
    (tmp_path / name).write_text(text)
    return str(tmp_path / name)


BAND = '[[band]]\nname = "{name}"\ncentre_nm = {centre}\nfwhm_nm = {fwhm}\npeak = 0.9\nshape = "gaussian"\n'
TOML_PROVENANCE = '[provenance]\nsource = "t"\nunits = "t"\nlicence = "t"\nkind = "measured"\n'

#: case -> (scene text or a builder of it, extra arguments, the words the error line must hold)
CASES = {
    "nan centre": (PLANE.replace("center_mm = [0.0, 0.0, 100.0]", "center_mm = [0.0, nan, 100.0]"), [],
                   ("scene.toml", "shape[0].center_mm[1]", "finite")),
    "inf size": (PLANE.replace("size_mm = [240.0, 180.0]", "size_mm = [inf, 180.0]"), [],
                 ("scene.toml", "shape[0].size_mm[0]", "finite")),
    "nan normal": (PLANE.replace("normal = [0.0, 0.0, -1.0]", "normal = [nan, 0.0, -1.0]"), [],
                   ("scene.toml", "shape[0].normal[0]", "finite")),
    "huge radius": (SPHERE.replace("radius_mm = 35.0", "radius_mm = 1e308"), [],
                    ("scene.toml", "shape[0].radius_mm", "<= 10000")),
    "huge centre": (PLANE.replace("center_mm = [0.0, 0.0, 100.0]", "center_mm = [0.0, 0.0, 1e308]"), [],
                    ("scene.toml", "shape[0].center_mm", "10000 mm")),
    "nan rig position": (PLANE.replace("projector_position_mm = [50.0, 0.0, 0.0]",
                                       "projector_position_mm = [nan, 0.0, 0.0]"), [],
                         ("scene.toml", "rig.projector_position_mm[0]", "finite")),
    "inf roll": (PLANE.replace("projector_roll_deg = 0.0", "projector_roll_deg = inf"), [],
                 ("scene.toml", "rig.projector_roll_deg", "finite")),
    "nan albedo": (PLANE.replace("albedo = 0.8", "albedo = nan"), [], ("scene.toml", "shape[0].albedo", "finite")),
    "nan period": (PLANE + '\n[motion]\namplitude_mm = [0.0, 0.0, 1.0]\nperiod_s = nan\n', [],
                   ("scene.toml", "motion.period_s", "finite")),
    "nan thickness": (PLANE.replace("albedo = 0.8", "albedo = 0.8\nthickness_mm = nan"), [],
                      ("scene.toml", "shape[0].thickness_mm", "finite")),
    "nan blood": (HEART.replace('subsurface = "diffusion" }', 'subsurface = "diffusion", blood_volume_fraction = nan }'),
                  [], ("scene.toml", "shape[0].material.blood_volume_fraction", "finite")),
    "nan mesh vertex": (_bad_mesh, [], ("scene.toml", "shape[0].file", "bad.ply", "vertex 3 is not finite")),
    "plane behind the camera": (PLANE.replace("center_mm = [0.0, 0.0, 100.0]", "center_mm = [0.0, 0.0, -100.0]"),
                                [], ("scene.toml", "behind the camera")),
    "curve above 1": (PLANE, lambda t: ["--camera", _filters(t, "c.csv", CSV_PROVENANCE + "wavelength_nm,a,b\n"
                                                             "400,0.1,0.2\n500,0.5,5.0\n")],
                      ("c.csv", "channel 'b'", "[0, 1]")),
    "curve of 1e308": (PLANE, lambda t: ["--camera", _filters(t, "c.csv", CSV_PROVENANCE + "wavelength_nm,a\n"
                                                              "400,1e308\n500,0.5\n")],
                       ("c.csv", "channel 'a'", "[0, 1]")),
    "overlapping bands": (PLANE, lambda t: ["--camera", _filters(t, "f.toml", TOML_PROVENANCE + BAND.format(
        name="a", centre=500, fwhm=60) + BAND.format(name="b", centre=500.5, fwhm=60))],
                          ("f.toml", "channels 'a' and 'b' respond alike")),
    "fwhm 1e-9": (PLANE, lambda t: ["--camera", _filters(t, "f.toml", TOML_PROVENANCE + BAND.format(
        name="a", centre=500, fwhm=1e-9))], ("f.toml", "band[0].fwhm_nm", "1-400 nm")),
    "fwhm 1e308": (PLANE, lambda t: ["--camera", _filters(t, "f.toml", TOML_PROVENANCE + BAND.format(
        name="a", centre=500, fwhm=1e308))], ("f.toml", "band[0].fwhm_nm", "1-400 nm")),
    "huge image": (PLANE, ["--width", "100000", "--height", "100000"], ("camera", "100000 x 100000 px", "GB")),
    "qe not a csv": (PLANE, lambda t: ["--sensor", _filters(t, "cam.toml", (REPO / "cameras" / "icx204_endoscope.toml")
                                                            .read_text().replace('"qe_icx204_modelled.csv"',
                                                                                 '"sf11_sellmeier.toml"'))],
                     ("cam.toml", "sensor.quantum_efficiency", ".csv")),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_gives_one_line_naming_file_and_field_and_no_output(case, tmp_path):
    text, extra, words = CASES[case]
    scene = _scene(tmp_path, text(tmp_path) if callable(text) else text)
    args = extra(tmp_path) if callable(extra) else extra
    out = tmp_path / "out"
    run = _slsim("render", scene, *SMALL, *args, "--out", out)
    lines = [line for line in run.stderr.splitlines() if line.strip()]
    assert run.returncode == 2 and len(lines) == 1 and lines[0].startswith("slsim: error: "), run.stderr
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert not out.exists() and not list(tmp_path.glob(".out.*"))


def test_an_unwritable_output_is_refused_before_the_work(tmp_path):
    (tmp_path / "a_file").write_text("not a directory")
    run = _slsim("render", REPO / "scenes" / "plane.toml", *SMALL, "--out", tmp_path / "a_file" / "frame")
    assert run.returncode == 2 and "a_file/frame: cannot write in" in run.stderr, run.stderr
    assert "rendering" not in run.stderr  # refused before the render started


def test_force_replaces_only_a_frame(tmp_path):
    """--force onto a file or onto a directory that is not a frame: refused, left as it was."""
    (tmp_path / "notes.txt").write_text("keep me")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "data.csv").write_text("1,2,3")
    for target in (tmp_path / "notes.txt", tmp_path / "results"):
        run = _slsim("render", REPO / "scenes" / "plane.toml", *SMALL, "--out", target, "--force")
        assert run.returncode == 2 and "is not a frame directory this project wrote" in run.stderr, run.stderr
    assert (tmp_path / "notes.txt").read_text() == "keep me" and (tmp_path / "results" / "data.csv").is_file()
    frame = tmp_path / "frame"
    assert _slsim("render", REPO / "scenes" / "plane.toml", *SMALL, "--out", frame).returncode == 0
    assert _slsim("render", REPO / "scenes" / "plane.toml", *SMALL, "--out", frame, "--force").returncode == 0


def test_rerender_needs_only_the_record_and_names_a_broken_one(tmp_path):
    frame = tmp_path / "frame"
    assert _slsim("render", REPO / "scenes" / "plane.toml", *SMALL, "--out", frame).returncode == 0
    (frame / "arrays.npz").unlink()  # the record is all rerender reads
    assert _slsim("rerender", frame, "--out", tmp_path / "again").returncode == 0
    (frame / "frame.json").write_text((frame / "frame.json").read_text()[:200])
    run = _slsim("rerender", frame, "--out", tmp_path / "never")
    assert run.returncode == 2 and "frame.json: not valid JSON" in run.stderr and not (tmp_path / "never").exists()


def test_a_frame_write_killed_midway_leaves_nothing_a_later_run_takes_for_a_frame(tmp_path):
    """SIGKILL while a frame directory is written: no frame appears, only a hidden temporary sibling
    that names this host and the dead pid, and the next write of that output removes it."""
    script = ("import os, signal, sys\nfrom pathlib import Path\nfrom slio.atomic import write_dir_atomic\n"
              "def half(tmp):\n    (tmp / 'frame.json').write_text('{}')\n    (tmp / 'arrays.npz').write_bytes(b'PK')\n"
              "    os.kill(os.getpid(), signal.SIGKILL)\n"
              "write_dir_atomic(Path(sys.argv[1]), half)\n")
    out = tmp_path / "frame"
    run = subprocess.run([sys.executable, "-c", script, str(out)], cwd=REPO, capture_output=True, text=True)
    assert run.returncode == -signal.SIGKILL
    leftovers = list(tmp_path.glob(".frame.partial-*"))
    assert not out.exists() and len(leftovers) == 1 and (leftovers[0] / "arrays.npz").is_file()
    assert _slsim("render", REPO / "scenes" / "plane.toml", *SMALL, "--out", out).returncode == 0
    assert not list(tmp_path.glob(".frame.partial-*")) and json.loads((out / "frame.json").read_text())["format"]


# --- property-based: every number of every input file --------------------------------------------

BAD_NUMBERS = st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e308, -1e308, -1.0, 0.0, 1e-300])


def _spec_or_input_error(build) -> None:
    """``build()`` either succeeds or raises an InputError: never another exception."""
    try:
        build()
    except InputError:
        pass


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(field=st.sampled_from([("shape", 0, "center_mm", 2), ("shape", 0, "normal", 0), ("shape", 0, "size_mm", 1),
                              ("shape", 0, "albedo"), ("rig", "projector_position_mm", 0),
                              ("rig", "projector_toe_in_deg"), ("rig", "projector_roll_deg")]),
       value=BAD_NUMBERS)
def test_any_bad_scene_number_is_an_input_error(field, value):
    import tomllib

    from slsim.spec import frame_spec

    table = tomllib.loads(PLANE)
    node = table
    for key in field[:-1]:
        node = node[key]
    node[field[-1]] = value
    _spec_or_input_error(lambda: frame_spec(table, scene_source="plane.toml", camera="rgb", width_px=32,
                                            height_px=24))
    if not np.isfinite(value):
        with pytest.raises(InputError):
            frame_spec(table, scene_source="plane.toml", camera="rgb", width_px=32, height_px=24)


@settings(max_examples=40, deadline=None)
@given(field=st.sampled_from(["source_power_w", "coupling_efficiency", "prism_apex_deg", "lens_focal_mm",
                              "array_pitch_um", "core_diameter_um", "grin_focal_mm", "beam_blur",
                              "lens_axis_wavelength_nm"]), value=BAD_NUMBERS)
def test_any_bad_probe_number_is_an_input_error(field, value, tmp_path_factory):
    from slsim.projector import load_probe

    path = tmp_path_factory.mktemp("probe") / "probe.toml"
    text = "nan" if value != value else ("inf" if value == float("inf") else "-inf" if value == -float("inf")
                                          else repr(value))
    path.write_text(f"[probe]\n{field} = {text}\n")
    _spec_or_input_error(lambda: load_probe(path))
    if not np.isfinite(value):
        with pytest.raises(InputError):
            load_probe(path)


@settings(max_examples=40, deadline=None)
@given(field=st.sampled_from(["full_well_e", "read_noise_e", "dark_current_e_per_s", "prnu", "system_gain_dn_per_e",
                              "black_level_dn", "f_number", "optics_transmission", "exposure_max_s"]),
       value=BAD_NUMBERS)
def test_any_bad_sensor_number_is_an_input_error(field, value, tmp_path_factory):
    import re

    from slsim.sensor import load_sensor

    text = (REPO / "cameras" / "icx204_endoscope.toml").read_text()
    literal = "nan" if value != value else ("inf" if value == float("inf") else "-inf" if value == -float("inf")
                                             else repr(value))
    path = tmp_path_factory.mktemp("sensor") / "cam.toml"
    path.write_text(re.sub(rf"(?m)^{field} = [^#\n]*", f"{field} = {literal}  ", text))
    _spec_or_input_error(lambda: load_sensor(str(path)))
    if not np.isfinite(value):
        with pytest.raises(InputError, match=field):
            load_sensor(str(path))


@settings(max_examples=40, deadline=None)
@given(field=st.sampled_from(["centre_nm", "fwhm_nm", "peak"]), value=BAD_NUMBERS)
def test_any_bad_filter_number_is_an_input_error(field, value, tmp_path_factory):
    from slio.filters import load_filter_set

    band = {"centre_nm": "500", "fwhm_nm": "50", "peak": "0.9"}
    band[field] = "nan" if value != value else ("inf" if value == float("inf") else "-inf" if value == -float("inf")
                                                else repr(value))
    path = tmp_path_factory.mktemp("filters") / "f.toml"
    path.write_text(TOML_PROVENANCE + BAND.format(name="a", centre=band["centre_nm"], fwhm=band["fwhm_nm"])
                    .replace("peak = 0.9", f"peak = {band['peak']}"))
    _spec_or_input_error(lambda: load_filter_set(str(path)))
    if not np.isfinite(value):
        with pytest.raises(InputError):
            load_filter_set(str(path))

