"""The data-file convention (slio.datafile) and the filter sets (slio.filters): the band model, the
shipped sets, the readers' error messages, and the one reader both packages use."""

import tomllib

import colour
import numpy as np
import pytest

from slio.datafile import DataFileError, load_csv_table, read_provenance, spectra_dir
from slio.filters import FilterError, bandpass_transmission, filter_set_from_record, load_filter_set

SPECTRA_DIR = spectra_dir()
PROVENANCE_CSV = "# source: test\n# units: test\n# licence: CC0-1.0\n# kind: measured\n"
PROVENANCE_TOML = '[provenance]\nsource = "test"\nunits = "test"\nlicence = "CC0-1.0"\nkind = "measured"\n'
GOOD_BAND = {"name": '"b500"', "centre_nm": "500", "fwhm_nm": "50", "peak": "0.9", "shape": '"gaussian"'}


def _fwhm(wavelength_nm: np.ndarray, transmission: np.ndarray) -> float:
    above = wavelength_nm[transmission >= transmission.max() / 2]
    return float(above[-1] - above[0])


def _band_toml(**fields: str) -> str:
    return PROVENANCE_TOML + "\n[[band]]\n" + "".join(f"{k} = {v}\n" for k, v in fields.items())


def test_rgb_export_is_faithful_and_channels_are_ordered():
    rgb = load_filter_set("rgb")
    ref = colour.MSDS_CAMERA_SENSITIVITIES["Nikon 5100 (NPL)"]
    np.testing.assert_array_equal(rgb.wavelength_nm, ref.wavelengths)
    for c, label in enumerate(rgb.names):
        # 1e-6: exported with 10 significant digits, so only text rounding may differ.
        np.testing.assert_allclose(rgb.transmission[c], ref.signals[label].values, rtol=0, atol=1e-6)
    assert rgb.names == ("blue", "green", "red") and rgb.kind == "sensitivity"
    assert np.all(np.diff(rgb.peak_wavelength_nm) > 0)


@pytest.mark.parametrize("shape", ["gaussian", "flat_top"])
def test_bandpass_fwhm_is_exact(shape):
    x = np.arange(400.0, 600.0, 0.01)
    t = bandpass_transmission(x, centre_nm=500.0, fwhm_nm=50.0, peak=0.9, shape=shape)
    # 0.02 nm: twice the 0.01 nm grid step.
    assert _fwhm(x, t) == pytest.approx(50.0, abs=0.02)
    assert t.max() == pytest.approx(0.9)


def test_ms8_bands_have_their_fwhm_overlap_and_cover_the_band():
    bands = tomllib.loads((SPECTRA_DIR / "ms8_filters.toml").read_text())["band"]
    filters = load_filter_set("ms8")
    assert len(bands) == 8 and list(filters.names) == [b["name"] for b in bands]
    np.testing.assert_array_equal(filters.wavelength_nm, np.arange(380.0, 781.0))
    x = np.arange(300.0, 900.0, 0.01)
    for i, band in enumerate(bands):
        params = {k: v for k, v in band.items() if k != "name"}
        # 0.5 nm: well above the 0.01 nm grid step, well below any meaningful FWHM error.
        assert _fwhm(x, bandpass_transmission(x, **params)) == pytest.approx(band["fwhm_nm"], abs=0.5)
        np.testing.assert_allclose(filters.transmission[i], bandpass_transmission(filters.wavelength_nm, **params))
    for i in range(len(bands) - 1):
        mid = (bands[i]["centre_nm"] + bands[i + 1]["centre_nm"]) / 2
        assert filters.response([mid])[0, i:i + 2].min() > 0.1  # neighbouring passbands overlap
    in_band = (filters.wavelength_nm >= 420) & (filters.wavelength_nm <= 750)
    assert filters.transmission[:, in_band].sum(axis=0).min() > 0.2  # no gap in 420-750 nm


def test_equal_bands_are_read_back_from_their_record_exactly():
    """equal:N is the same set whether generated, or read back from a frame's recorded text (no file)."""
    made = load_filter_set("equal:8:40")
    again = filter_set_from_record(made.record)
    assert made.record["file_text"].startswith("[provenance]") and made.record["file_suffix"] == ".toml"
    assert again.names == made.names and np.array_equal(again.transmission, made.transmission)
    # the spacing 330 / 8 nm and the 40 nm width: centres at 440.6, 481.9, ... (4 decimals in the text)
    assert made.peak_wavelength_nm[0] == 441.0 and made.n_channels == 8


def test_csv_with_a_wrong_column_names_file_and_column(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text(PROVENANCE_CSV + "wavelength_nm,red,green,bleu\n400,0.1,0.2,0.3\n405,0.1,0.2,0.3\n")
    with pytest.raises(DataFileError, match=r"bad\.csv: line 5, column 4: expected 'blue'.*got 'bleu'"):
        load_csv_table(path, columns=("wavelength_nm", "red", "green", "blue"))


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
    with pytest.raises(DataFileError, match=r"bad\.csv: " + message):
        load_csv_table(path)


def test_modelled_file_without_how_is_rejected(tmp_path):
    path = tmp_path / "model.csv"
    path.write_text(PROVENANCE_CSV.replace("measured", "modelled") + "wavelength_nm,x\n400,1\n405,1\n")
    with pytest.raises(DataFileError, match=r"model\.csv: provenance\.how"):
        read_provenance(path)


@pytest.mark.parametrize(
    "fields, message",
    [
        ({**GOOD_BAND, "fwhm_nm": "-5"}, r"band\[0\]\.fwhm_nm: expected a width of 1-400 nm, got -5"),
        ({**GOOD_BAND, "fwhm_nm": "1e-9"}, r"band\[0\]\.fwhm_nm: expected a width of 1-400 nm, got 1e-09"),
        ({**GOOD_BAND, "shape": '"gausian"'}, r"band\[0\]\.shape: expected one of"),
        ({**GOOD_BAND, "peak": "1.5"}, r"band\[0\]\.peak: expected a number in \(0, 1\]"),
    ],
)
def test_toml_band_with_a_bad_value_names_file_band_and_field(tmp_path, fields, message):
    path = tmp_path / "bad_filters.toml"
    path.write_text(_band_toml(**fields))
    with pytest.raises(DataFileError, match=r"bad_filters\.toml: " + message):
        load_filter_set(str(path))


def test_toml_band_with_a_misspelt_or_missing_field_is_rejected(tmp_path):
    path = tmp_path / "bad_filters.toml"
    without_fwhm = {k: v for k, v in GOOD_BAND.items() if k != "fwhm_nm"}
    path.write_text(_band_toml(**without_fwhm, fwhm="50"))
    with pytest.raises(DataFileError, match=r"bad_filters\.toml: band\[0\]\.fwhm: .*unknown field 'fwhm'"):
        load_filter_set(str(path))
    path.write_text(_band_toml(**without_fwhm))
    with pytest.raises(DataFileError, match=r"bad_filters\.toml: band\[0\]\.fwhm_nm: .*missing"):
        load_filter_set(str(path))


def test_toml_bands_must_increase_in_centre(tmp_path):
    path = tmp_path / "bad_filters.toml"
    second = "".join(f"{k} = {v}\n" for k, v in {**GOOD_BAND, "name": '"b450"', "centre_nm": "450"}.items())
    path.write_text(_band_toml(**GOOD_BAND) + "\n[[band]]\n" + second)
    with pytest.raises(DataFileError, match=r"bad_filters\.toml: band\[1\]\.centre_nm"):
        load_filter_set(str(path))


def test_curves_outside_zero_to_one_are_not_transmissions(tmp_path):
    path = tmp_path / "gain.csv"
    path.write_text(PROVENANCE_CSV + "wavelength_nm,a,b\n400,0.1,0.2\n500,0.5,5.0\n")
    with pytest.raises(FilterError, match=r"gain\.csv: channel 'b': expected a response in \[0, 1\].*got 0\.2\.\.5"):
        load_filter_set(str(path))
