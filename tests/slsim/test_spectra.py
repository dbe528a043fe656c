"""Physics and provenance of the shipped spectral data (spectra/) and slsim's loaders."""

import hashlib
import os
import subprocess
import sys

import numpy as np
import pytest

from slio.datafile import read_provenance
from slsim import spectra
from slsim.spectra import SPECTRA_DIR


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def test_hashes_match_and_every_file_is_listed():
    recorded = dict(line.split()[::-1] for line in (SPECTRA_DIR / "SHA256SUMS").read_text().splitlines())
    assert sorted(recorded) == sorted(spectra.DATA_FILES)
    on_disk = {p.name for p in SPECTRA_DIR.iterdir()} - {"README.md", "SHA256SUMS"}
    assert on_disk == set(spectra.DATA_FILES)
    for name in spectra.DATA_FILES:
        assert hashlib.sha256((SPECTRA_DIR / name).read_bytes()).hexdigest() == recorded[name], name


@pytest.mark.parametrize("name", spectra.DATA_FILES)
def test_provenance(name):
    prov = read_provenance(SPECTRA_DIR / name)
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
    lam, power = sd.wavelength_nm, sd.column("relative_power")
    p = (0.35 + 0.65 * (lam - 400) / 380) * _sigmoid((lam - 425) / 6) * _sigmoid((755 - lam) / 6)
    # 1e-5 relative: the file is tabulated with 6 significant digits.
    np.testing.assert_allclose(power, p / p.max(), rtol=1e-5)
    assert power.max() == 1.0
    at = lambda nm: np.interp(nm, lam, power)  # noqa: E731
    assert at(450) < at(550) < at(650)  # rises towards the red: blue spots dimmer


def test_spectra_dir_can_be_overridden(tmp_path):
    env = {**os.environ, "SLSIM_SPECTRA_DIR": str(tmp_path)}
    code = "from slsim.spectra import SPECTRA_DIR; print(SPECTRA_DIR)"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(tmp_path)
