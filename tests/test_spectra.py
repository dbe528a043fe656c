"""Physics and format tests of the shipped spectral data and its loader."""

import hashlib
import os
import subprocess
import sys
import tomllib

import colour
import numpy as np
import pytest

from slsim import spectra
from slsim.spectra import SPECTRA_DIR, SpectraFormatError

PROVENANCE_CSV = "# source: test\n# units: test\n# licence: CC0-1.0\n# kind: measured\n"
PROVENANCE_TOML = '[provenance]\nsource = "test"\nunits = "test"\nlicence = "CC0-1.0"\nkind = "measured"\n'
GOOD_BAND = {"name": '"b500"', "centre_nm": "500", "fwhm_nm": "50", "peak": "0.9", "shape": '"gaussian"'}


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _fwhm(wavelength_nm: np.ndarray, transmission: np.ndarray) -> float:
    above = wavelength_nm[transmission >= transmission.max() / 2]
    return float(above[-1] - above[0])


def _band_toml(**fields: str) -> str:
    return PROVENANCE_TOML + "\n[[band]]\n" + "".join(f"{k} = {v}\n" for k, v in fields.items())


def test_hashes_match_and_every_file_is_listed():
    recorded = dict(line.split()[::-1] for line in (SPECTRA_DIR / "SHA256SUMS").read_text().splitlines())
    assert sorted(recorded) == sorted(spectra.DATA_FILES)
    on_disk = {p.name for p in SPECTRA_DIR.iterdir()} - {"README.md", "SHA256SUMS"}
    assert on_disk == set(spectra.DATA_FILES)
    for name in spectra.DATA_FILES:
        assert hashlib.sha256((SPECTRA_DIR / name).read_bytes()).hexdigest() == recorded[name], name


@pytest.mark.parametrize("name", spectra.DATA_FILES)
def test_provenance(name):
    prov = spectra.read_provenance(SPECTRA_DIR / name)
    assert prov["kind"] in ("measured", "modelled")
    if prov["kind"] == "modelled":
        assert "MODELLED ASSUMPTION" in prov["how"]


def test_sf11_matches_data_sheet_and_has_normal_dispersion():
    glass = spectra.load_sf11_sellmeier()
    # 1e-4: the data sheet rounds n_d to 5 decimals and the coefficients to ~9 digits.
    assert glass.n(np.array([587.56]))[0] == pytest.approx(1.78471, abs=1e-4)
    n = glass.n(np.arange(420.0, 750.1, 1.0))
    assert np.all(np.diff(n) < 0)


def test_supercontinuum_is_the_documented_model():
    sd = spectra.load_supercontinuum()
    lam = sd.wavelengths
    p = (0.35 + 0.65 * (lam - 400) / 380) * _sigmoid((lam - 425) / 6) * _sigmoid((755 - lam) / 6)
    # 1e-5 relative: the file is tabulated with 6 significant digits.
    np.testing.assert_allclose(sd.values, p / p.max(), rtol=1e-5)
    assert sd.values.max() == 1.0
    assert sd[450] < sd[550] < sd[650]  # rises towards the red: blue spots dimmer


def test_rgb_export_is_faithful_and_channels_are_ordered():
    rgb = spectra.load_rgb_sensitivities()
    ref = colour.MSDS_CAMERA_SENSITIVITIES["Nikon 5100 (NPL)"]
    np.testing.assert_array_equal(rgb.wavelengths, ref.wavelengths)
    for label in ("red", "green", "blue"):
        # 1e-6: exported with 10 significant digits, so only text rounding may differ.
        np.testing.assert_allclose(rgb.signals[label].values, ref.signals[label].values, rtol=0, atol=1e-6)
    assert list(rgb.labels) == ["blue", "green", "red"]
    peaks = rgb.wavelengths[np.argmax(rgb.values, axis=0)]
    assert np.all(np.diff(peaks) > 0)


@pytest.mark.parametrize("shape", ["gaussian", "flat_top"])
def test_bandpass_fwhm_is_exact(shape):
    x = np.arange(400.0, 600.0, 0.01)
    t = spectra.bandpass_transmission(x, centre_nm=500.0, fwhm_nm=50.0, peak=0.9, shape=shape)
    # 0.02 nm: twice the 0.01 nm grid step.
    assert _fwhm(x, t) == pytest.approx(50.0, abs=0.02)
    assert t.max() == pytest.approx(0.9)


def test_ms8_bands_have_their_fwhm_overlap_and_cover_the_band():
    bands = tomllib.loads((SPECTRA_DIR / "ms8_filters.toml").read_text())["band"]
    filters = spectra.load_ms8_filters()
    assert len(bands) == 8 and list(filters.labels) == [b["name"] for b in bands]
    np.testing.assert_array_equal(filters.wavelengths, np.arange(380.0, 781.0))
    x = np.arange(300.0, 900.0, 0.01)
    for i, band in enumerate(bands):
        params = {k: v for k, v in band.items() if k != "name"}
        # 0.5 nm: well above the 0.01 nm grid step, well below any meaningful FWHM error.
        assert _fwhm(x, spectra.bandpass_transmission(x, **params)) == pytest.approx(band["fwhm_nm"], abs=0.5)
        np.testing.assert_allclose(filters.values[:, i], spectra.bandpass_transmission(filters.wavelengths, **params))
    for i in range(len(bands) - 1):
        mid = (bands[i]["centre_nm"] + bands[i + 1]["centre_nm"]) / 2
        assert filters[mid][i : i + 2].min() > 0.1  # neighbouring passbands overlap
    in_band = (filters.wavelengths >= 420) & (filters.wavelengths <= 750)
    assert filters.values[in_band].sum(axis=1).min() > 0.2  # no gap in 420-750 nm


def test_spectra_dir_can_be_overridden(tmp_path):
    env = {**os.environ, "SLSIM_SPECTRA_DIR": str(tmp_path)}
    code = "from slsim.spectra import SPECTRA_DIR; print(SPECTRA_DIR)"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(tmp_path)


def test_csv_with_a_wrong_column_names_file_and_column(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text(PROVENANCE_CSV + "wavelength_nm,red,green,bleu\n400,0.1,0.2,0.3\n405,0.1,0.2,0.3\n")
    with pytest.raises(SpectraFormatError, match=r"bad\.csv: line 5, column 4: expected 'blue'.*got 'bleu'"):
        spectra.load_csv_spectra(path, columns=("wavelength_nm", "red", "green", "blue"))


@pytest.mark.parametrize(
    "body, message",
    [
        ("wavelength,x\n400,1\n405,1\n", r"line 5, column 1: expected 'wavelength_nm'"),
        ("wavelength_nm,x\n400,1\n400,1\n", r"line 7, column wavelength_nm: expected strictly increasing"),
        ("wavelength_nm,x\n400,1\n405,one\n", r"line 7, column x: expected a finite number, got 'one'"),
    ],
)
def test_csv_format_errors_name_file_line_and_column(tmp_path, body, message):
    path = tmp_path / "bad.csv"
    path.write_text(PROVENANCE_CSV + body)
    with pytest.raises(SpectraFormatError, match=r"bad\.csv: " + message):
        spectra.load_csv_spectra(path)


def test_modelled_file_without_how_is_rejected(tmp_path):
    path = tmp_path / "model.csv"
    path.write_text(PROVENANCE_CSV.replace("measured", "modelled") + "wavelength_nm,x\n400,1\n405,1\n")
    with pytest.raises(SpectraFormatError, match=r"model\.csv: provenance\.how"):
        spectra.read_provenance(path)


@pytest.mark.parametrize(
    "fields, message",
    [
        ({**GOOD_BAND, "fwhm_nm": "-5"}, r"band\[0\]\.fwhm_nm: expected a positive number, got -5"),
        ({**GOOD_BAND, "shape": '"gausian"'}, r"band\[0\]\.shape: expected one of"),
        ({**GOOD_BAND, "peak": "1.5"}, r"band\[0\]\.peak: expected a number in \(0, 1\]"),
    ],
)
def test_toml_band_with_a_bad_value_names_file_band_and_field(tmp_path, fields, message):
    path = tmp_path / "bad_filters.toml"
    path.write_text(_band_toml(**fields))
    with pytest.raises(SpectraFormatError, match=r"bad_filters\.toml: " + message):
        spectra.load_filter_set_toml(path)


def test_toml_band_with_a_misspelt_or_missing_field_is_rejected(tmp_path):
    path = tmp_path / "bad_filters.toml"
    without_fwhm = {k: v for k, v in GOOD_BAND.items() if k != "fwhm_nm"}
    path.write_text(_band_toml(**without_fwhm, fwhm="50"))
    with pytest.raises(SpectraFormatError, match=r"bad_filters\.toml: band\[0\]\.fwhm: .*unknown field 'fwhm'"):
        spectra.load_filter_set_toml(path)
    path.write_text(_band_toml(**without_fwhm))
    with pytest.raises(SpectraFormatError, match=r"bad_filters\.toml: band\[0\]\.fwhm_nm: .*missing"):
        spectra.load_filter_set_toml(path)


def test_toml_bands_must_increase_in_centre(tmp_path):
    path = tmp_path / "bad_filters.toml"
    second = "".join(f"{k} = {v}\n" for k, v in {**GOOD_BAND, "name": '"b450"', "centre_nm": "450"}.items())
    path.write_text(_band_toml(**GOOD_BAND) + "\n[[band]]\n" + second)
    with pytest.raises(SpectraFormatError, match=r"bad_filters\.toml: band\[1\]\.centre_nm"):
        spectra.load_filter_set_toml(path)
