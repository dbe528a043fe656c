"""Bad input to slbench's commands (issue 19): one error line naming the file and the field, exit
status 2, and nothing written (no output, no hidden partial sibling), in-process (``main([...])``).
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from slbench.cli import main

REPO = Path(__file__).resolve().parents[2]


def _refused(capsys, argv, *needles: str, nothing_at: tuple[Path, ...] = ()) -> str:
    """Run ``slbench ARGV``: exit 2, exactly one stderr line ``slbench: error: ...`` (besides the
    progress line) holding every needle, and none of ``nothing_at`` written nor a hidden sibling of
    it left. Returns the line."""
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and not ln.lstrip().startswith("[")]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("slbench: error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    for out in nothing_at:
        assert not out.exists()
        assert not [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
    return lines[0]


# --- A3: results that are not comparable ------------------------------------------------------------

def _results(**suite) -> dict:
    """A results file of the CI suite's set-up (``suite`` fields changed) with one group."""
    setup = {"name": "ci", "width_px": 320, "height_px": 240, "cameras": ["rgb", "ms8"], "methods": ["fast"],
             "tolerance": {}, **suite}
    stat = {"median": 0.9, "mean": 0.9, "max": 0.9, "std": 0.0, "n": 1}
    return {"format": "slbench-results/1", "suite": setup, "aggregate": {"plane/rgb/fast": {"sen_i": stat}}}


@pytest.mark.parametrize("change, needle", [
    ({"name": "heart_phantom"}, "suite 'ci' vs 'heart_phantom'"),
    ({"width_px": 640, "height_px": 480}, "image size 320 x 240 vs 640 x 480"),
    ({"width_px": None, "height_px": None}, "image size 320 x 240 vs the sensor's own"),
    ({"cameras": ["rgb"]}, "cameras ms8, rgb vs rgb"),
    ({"methods": ["fast", "ncut"]}, "methods fast vs fast, ncut")])
def test_results_of_another_setup_are_not_compared(tmp_path, capsys, change, needle):
    """They said OK (the same group names measuring another thing) or listed every row MISSING."""
    (tmp_path / "results.json").write_text(json.dumps(_results()))
    (tmp_path / "baseline.json").write_text(json.dumps(_results(**change)))
    _refused(capsys, ["compare", tmp_path / "results.json", tmp_path / "baseline.json"],
             f"{tmp_path / 'results.json'} vs {tmp_path / 'baseline.json'}: these results are not comparable: ", needle)


def test_a_camera_file_is_compared_by_its_name(tmp_path, capsys):
    """A filter file's recorded path differs between checkouts; its stem names the camera."""
    (tmp_path / "results.json").write_text(json.dumps(_results(cameras=["/here/filters/equal16.toml"])))
    (tmp_path / "baseline.json").write_text(json.dumps(_results(cameras=["/there/filters/equal16.toml"])))
    assert main(["compare", str(tmp_path / "results.json"), str(tmp_path / "baseline.json")]) == 0
    assert "OK" in capsys.readouterr().out


# --- A4: a scene or pose name that would leave the cache -------------------------------------------

SUITE = ('name = "escape"\ncameras = ["rgb"]\nsensor = "none"\nspp = 1\nwidth_px = 32\nheight_px = 24\n'
         'methods = ["fast"]\nmanual = false\n[[scene]]\nfile = "{scene}"\n')


@pytest.mark.parametrize("where, table", [("scene[0].name", 'name = "../../x"\n'),
                                          ("scene[0].name", 'name = ".hidden"\n'),
                                          ("scene[0].pose[0].name", '[[scene.pose]]\nname = "../../y"\n'),
                                          ("scene[0].pose[0].name", '[[scene.pose]]\nname = "a/b"\n')])
def test_a_name_that_leaves_the_cache_is_refused_at_load(tmp_path, capsys, where, table):
    """``../../x`` wrote the frame two directories above --cache; now nothing is rendered or written."""
    suite = tmp_path / "suite.toml"
    suite.write_text(SUITE.format(scene=REPO / "scenes" / "plane.toml") + table)
    cache = tmp_path / "a" / "b" / "cache"
    _refused(capsys, ["run", suite, "--cache", cache, "--out", tmp_path / "results.json"],
             f"{suite}: {where}: expected a name of letters, digits, _, -, + and .", nothing_at=(tmp_path / "results.json",))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["suite.toml"]


def test_a_scene_files_own_name_is_checked_too(tmp_path, capsys):
    """Without [[scene]] name, the scene file's ``name`` names the frames: the error says where to set one."""
    text = (REPO / "scenes" / "plane.toml").read_text()
    assert 'name = "plane"' in text
    (tmp_path / "scene.toml").write_text(text.replace('name = "plane"', 'name = "my plane"', 1))
    (tmp_path / "suite.toml").write_text(SUITE.format(scene=tmp_path / "scene.toml"))
    _refused(capsys, ["run", tmp_path / "suite.toml", "--cache", tmp_path / "cache", "--out", tmp_path / "r.json"],
             f"{tmp_path / 'scene.toml'}: name (with {tmp_path / 'suite.toml'}: scene[0]; or set scene[0].name)",
             "got 'my plane'", nothing_at=(tmp_path / "r.json",))


def test_the_cache_path_stays_inside_the_cache_whatever_built_the_suite():
    """cache_name, where the path is built, refuses a name with a separator or a leading dot (a Suite
    built in Python skips load_suite's check)."""
    from types import SimpleNamespace

    from slbench.run import cache_name
    from slio.validate import ConfigError

    spec = SimpleNamespace(digest="0" * 64)
    assert cache_name("plane", "yaw10", "equal_8_40", 0, spec).startswith("plane-yaw10-equal_8_40-s0-")
    for scene, pose in (("../../x", "as_is"), ("plane", "a/b"), (".x", "as_is"), ("plane", "a\\b")):
        with pytest.raises(ConfigError, match="would put the frame outside the cache"):
            cache_name(scene, pose, "rgb", 0, spec)
