"""Filter-ablation machinery: generated equal-band filter sets, suite sensor overrides, slbench ablate
(one small run whose answer is known: burying the spots' colours in read noise must cost identifications)."""
import json
from pathlib import Path

import numpy as np
import pytest

from slbench.ablate import load_ablation
from slbench.cli import main
from slbench.suite import load_suite
from slio.errors import InputError
from slio.filters import load_filter_set
from slio.validate import ConfigError
from slsim.grid import WAVELENGTH_GRID_NM, on_grid

REPO = Path(__file__).resolve().parents[2]
STEP_NM = float(WAVELENGTH_GRID_NM[1] - WAVELENGTH_GRID_NM[0])


def test_equal_band_sets_are_evenly_spaced_over_the_source_band():
    for n in (3, 8, 16):
        f = on_grid(load_filter_set(f"equal:{n}"))
        spacing_nm = 330.0 / n
        # bands are tabulated on the 1 nm filter grid, then resampled linearly: peaks within half a
        # 1 nm step of 420 + (k + 0.5) * spacing
        assert f.n_channels == n
        assert np.allclose(f.peak_wavelength_nm, 420 + (np.arange(n) + 0.5) * spacing_nm, atol=0.5 + 1e-9)
    # the default FWHM is 1.25 x the spacing: half maximum at centre +- FWHM / 2 (linear between grid points)
    f = on_grid(load_filter_set("equal:4"))
    t = f.transmission[0] / f.transmission[0].max()
    assert np.interp(461.25 + 0.625 * 82.5, WAVELENGTH_GRID_NM, t) == pytest.approx(0.5, abs=0.01)
    narrow = on_grid(load_filter_set("equal:8:10"))
    assert (narrow.transmission > 0.45).sum(axis=1).max() * STEP_NM <= 10 + STEP_NM  # ~10 nm above half max
    # the shipped ablation file filters/equal04.toml is the same set
    shipped = on_grid(load_filter_set(str(REPO / "filters" / "equal04.toml")))
    assert np.array_equal(f.transmission, shipped.transmission)


@pytest.mark.parametrize("spec", ["equal:0", "equal:x", "equal:8:0", "equal:8:40:1", "equal:"])
def test_bad_equal_band_spec_is_a_clear_error(spec):
    with pytest.raises(InputError, match=r"expected equal:N or equal:N:FWHM_NM"):
        load_filter_set(spec)


def _base(tmp_path: Path) -> Path:
    path = tmp_path / "base.toml"
    path.write_text(f'name = "tiny"\ncameras = ["equal:8"]\nsensor = "icx204_endoscope"\nspp = 2\n'
                    f'width_px = 320\nheight_px = 240\nmethods = ["fast"]\nmanual = false\n'
                    f'[[scene]]\nfile = "{REPO / "scenes" / "plane.toml"}"\n')
    return path


def test_sensor_set_overrides_the_sensor_and_names_bad_fields(tmp_path):
    base = _base(tmp_path).read_text()
    (tmp_path / "s.toml").write_text(base.replace("spp = 2", "spp = 2\nsensor_set = { read_noise_e = 48 }"))
    assert load_suite(tmp_path / "s.toml").sensor_config().read_noise_e == 48.0
    for bad, match in (("sensor_set = { read_nose_e = 1.0 }", r"sensor_set\.read_nose_e: unknown field"),
                       ('sensor_set = { read_noise_e = "x" }', r"sensor_set: sensor\.read_noise_e: expected a finite")):
        (tmp_path / "b.toml").write_text(base.replace("spp = 2", f"spp = 2\n{bad}"))
        with pytest.raises(ConfigError, match=match):
            load_suite(tmp_path / "b.toml")


def test_ablation_errors_name_the_axis_point(tmp_path):
    _base(tmp_path)
    head = 'name = "a"\nsuite = "base.toml"\n'
    axis = '[[axis]]\nname = "x"\n'
    cases = (('', 'field = "cameras"\nvalues = [["equal:0"]]\n', r"axis\[0\]\.values\[0\] \(cameras = \['equal:0'\]\)"),
             ('', 'field = "cameras"\nvalues = [["rgb"]]\nlabels = ["a", "b"]\n', r"axis\[0\]\.labels: expected 1"),
             ('', 'field = "spp"\nvalues = [0]\n', r"axis\[0\]\.values\[0\].*spp: expected an integer >= 1"),
             ('', 'field = "sensor_set.fullwell"\nvalues = [1.0]\n', r"sensor_set\.fullwell: unknown field"),
             ('method = "ncut"\n', 'field = "spp"\nvalues = [1]\n', r"method: 'ncut' is not a decoder of axis 'x'"))
    for top, body, match in cases:
        (tmp_path / "a.toml").write_text(head + top + axis + body)
        with pytest.raises(ConfigError, match=match):
            load_ablation(tmp_path / "a.toml")
    assert main(["ablate", str(tmp_path / "a.toml"), "--out", str(tmp_path / "o.json")]) == 2
    assert not (tmp_path / "o.json").exists()


def test_ablation_runs_and_read_noise_costs_identifications(tmp_path):
    _base(tmp_path)
    # auto-exposure fills the 12 000 e- well at the brightest pixel; at 3000 e- rms read noise even the
    # brightest spot's channels have SNR <= 4, so its colour (hence its fibre) is lost in the noise, while at
    # the sensor's 12 e- rms the plane's spots are identified (> 90 %, as the CI suite's plane)
    (tmp_path / "a.toml").write_text('name = "a"\nsuite = "base.toml"\n'
                                     '[[axis]]\nname = "read noise"\nfield = "sensor_set.read_noise_e"\n'
                                     'values = [12.0, 3000.0]\n'
                                     '[[axis]]\nname = "filters"\nfield = "cameras"\n'
                                     f'values = [["rgb"], ["equal:8"], ["{REPO / "filters" / "equal04.toml"}"]]\n')
    out = tmp_path / "abl.json"
    assert main(["ablate", str(tmp_path / "a.toml"), "--out", str(out), "--cache", str(tmp_path / "cache"),
                 "--report", str(tmp_path / "abl.md")]) == 0
    res = json.loads(out.read_text())
    noise, filters = res["axes"]
    assert [p["label"] for p in noise["points"]] == ["12.0", "3000.0"]
    assert [p["label"] for p in filters["points"]] == ["rgb", "equal:8", str(REPO / "filters" / "equal04.toml")]
    quiet, loud = (p["metrics"]["sen_i"]["mean"] for p in noise["points"])
    assert quiet > 0.9 and loud < 0.5
    # the equal:8 point of the second axis is the read-noise axis's base point: rendered once, then cached
    assert len(list((tmp_path / "cache").iterdir())) == 4
    # a user TOML filter file is a camera like any other: its frame records the file's text
    user = json.loads(next((tmp_path / "cache").glob("plane-as_is-equal04-*/frame.json")).read_text())
    assert user["record"]["filter_set"]["file_text"] == (REPO / "filters" / "equal04.toml").read_text()
    text = (tmp_path / "abl.md").read_text()
    assert "## read noise (`sensor_set.read_noise_e`)" in text
    assert (tmp_path / "abl_ablation.png").stat().st_size > 10_000
    # slbench report takes an ablation's results too
    assert main(["report", str(out), "--out", str(tmp_path / "again.md")]) == 0
    assert (tmp_path / "again.md").read_text().splitlines()[0] == text.splitlines()[0]
