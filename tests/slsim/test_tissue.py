"""Tissue optics: cited data, formulas, presets, and validation against adding-doubling (iadpython)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from slio.validate import ConfigError
from slsim.diffusion import monte_carlo_exit_radii
from slsim.tissue import (TissueOptics, haemoglobin_absorption_per_mm, load_tissue, material_from_value,
                          preset_names)

PRESETS = ("bowel_mucosa_porcine", "liver", "silicone_heart_phantom")


def test_prahl_table_holds_the_published_values():
    # DESIGN.md quotes Prahl's table: (nm, HbO2, Hb) in cm^-1/M; whole blood mu_a = 2.303 e 150 / 64500
    grid, oxy, deoxy = haemoglobin_absorption_per_mm()
    per_mm = math.log(10) * 150 / 64500 / 10
    for wl, e_oxy, e_deoxy in ((420, 480360, 407560), (560, 32613.2, 53788), (600, 3200, 14677.2), (700, 290, 1794.28)):
        i = int(np.flatnonzero(grid == wl)[0])
        assert oxy[i] == pytest.approx(e_oxy * per_mm, rel=1e-9)
        assert deoxy[i] == pytest.approx(e_deoxy * per_mm, rel=1e-9)
    assert grid[0] <= 380 and grid[-1] >= 780  # covers the film's whole range


def test_absorption_and_scattering_follow_the_formulas():
    t = TissueOptics(name="t", blood_volume_fraction=0.1, oxygen_saturation=0.25, background_absorption_per_mm=0.02,
                     reduced_scattering_500nm_per_mm=2.0, scattering_power=1.5, anisotropy=0.8)
    grid, oxy, deoxy = haemoglobin_absorption_per_mm()
    i = int(np.flatnonzero(grid == 560)[0])
    assert t.absorption_per_mm(560.0) == pytest.approx(0.1 * (0.25 * oxy[i] + 0.75 * deoxy[i]) + 0.02, rel=1e-12)
    assert t.reduced_scattering_per_mm(500.0) == pytest.approx(2.0)
    assert t.reduced_scattering_per_mm(1000.0) == pytest.approx(2.0 * 2.0 ** -1.5)
    assert t.scattering_per_mm(500.0) == pytest.approx(2.0 / 0.2)
    assert t.specular_reflectance == pytest.approx(((1.4 - 1) / 2.4) ** 2)


def test_blood_makes_the_haemoglobin_bands_darker():
    # oxy-haemoglobin's Q bands (542, 576 nm) absorb: mucosa reflects less there than at 500 or 650 nm
    r = load_tissue("bowel_mucosa_porcine").total_diffuse_reflectance(np.array([500.0, 542.0, 576.0, 650.0]))
    assert r[1] < r[0] and r[2] < r[0] and r[1] < r[3] and r[2] < r[3]
    silicone = load_tissue("silicone_heart_phantom").total_diffuse_reflectance(np.array([450.0, 542.0, 700.0]))
    # no blood: a pale phantom without absorption bands, brighter in the blue (more scattering there)
    assert silicone.min() > 0.4 and silicone[0] > silicone[1] > silicone[2]


@pytest.mark.parametrize("albedo", [0.5, 0.9, 0.99])
def test_adding_doubling_agrees_with_an_independent_monte_carlo(albedo):
    # isotropic scattering (g = 0), matched boundary: iadpython's R_d vs this project's analog walk
    # (40k photons: binomial standard error <= 0.25 % absolute; 1 % relative allowed)
    t = TissueOptics(name="iso", reduced_scattering_500nm_per_mm=1.0, scattering_power=0.0, anisotropy=0.0,
                     background_absorption_per_mm=(1 - albedo) / albedo)
    r_ad = float(t.total_diffuse_reflectance(500.0))
    r_mc = monte_carlo_exit_radii(albedo).size / 40_000
    assert r_mc == pytest.approx(r_ad, rel=0.01, abs=0.002)


@pytest.mark.parametrize("name", PRESETS)
def test_presets_load_with_provenance(name):
    assert name in preset_names()
    t = load_tissue(name)
    assert t.source and t.name == name
    r = t.total_diffuse_reflectance(np.linspace(380, 780, 9))
    assert np.all((r > 0) & (r < 1))


def test_a_user_preset_in_toml(tmp_path):
    path = tmp_path / "pigmented.toml"
    wl = list(range(370, 800, 10))
    path.write_text(f'[tissue]\nname = "pigmented"\nanisotropy = 0.8\n[absorber]\nwavelength_nm = {wl}\n'
                    f'absorption_per_mm = {[0.5 if w < 500 else 0.0 for w in wl]}\n')
    t = load_tissue(path)
    assert t.absorption_per_mm(450.0) == pytest.approx(0.5) and t.absorption_per_mm(600.0) == pytest.approx(0.0)
    material = material_from_value({"preset": str(path), "subsurface": "none", "roughness": 0.3},
                                   source="scene.toml", field="shape[0].material")
    assert material.tissue.roughness == 0.3 and material.subsurface == "none"


@pytest.mark.parametrize("absorber, expected", [
    ('wavelength_nm = [380, 500, 780]\nabsorption_per_mm = [0.1, 0.1, 0.1]', "gap from 380 to 500 nm"),
    ('wavelength_nm = [380, 390, 400]\nabsorption_per_mm = [0.1, 0.1, 0.1]', "cover the rendered range"),
    ('wavelength_nm = [380, 390, 400]\nabsorption_per_mm = [0.1, -0.1, 0.1]', "expected finite values >= 0"),
])
def test_bad_optical_property_spectra_are_named(tmp_path, absorber, expected):
    path = tmp_path / "bad.toml"
    path.write_text(f'[tissue]\nname = "bad"\n[absorber]\n{absorber}\n')
    with pytest.raises(ConfigError, match=expected) as err:
        load_tissue(path)
    assert "bad.toml: absorber" in str(err.value)


def test_unknown_preset_and_bad_fields_are_named():
    with pytest.raises(ConfigError, match="shape\\[0\\].material.preset: tissue preset 'kidney': unknown"):
        material_from_value("kidney", source="s.toml", field="shape[0].material")
    with pytest.raises(ConfigError, match="shape\\[0\\].material.subsurface: expected one of"):
        material_from_value({"preset": "liver", "subsurface": "fast"}, source="s.toml", field="shape[0].material")
    with pytest.raises(ConfigError, match="oxygen_saturation: expected a number <= 1.0"):
        material_from_value({"preset": "liver", "oxygen_saturation": 1.5}, source="s.toml", field="shape[0].material")


# ------------------------------------------------------------------------------------------------
# Validation of the volumetric mode against adding-doubling (the acceptance, at fewer
# wavelengths and samples than benchmarks/subsurface.py)
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name, wavelength_nm", [("silicone_heart_phantom", 450.0), ("silicone_heart_phantom", 700.0),
                                                 ("bowel_mucosa_porcine", 480.0), ("bowel_mucosa_porcine", 650.0),
                                                 ("liver", 600.0)])
def test_volumetric_slab_matches_adding_doubling(variant, name, wavelength_nm):
    # Mitsuba volpath, thick slab, index-matched boundary, collimated normal light vs iadpython (n = 1).
    # 2^16 paths: per-path standard deviation measured ~1.9 R (albedo 0.995, g 0.9), i.e. <= 1.4 %
    # relative error of the mean here: 5 % (the acceptance) is > 3.5 sigma.
    from slsim.meters import thick_slab_reflectance

    tissue = load_tissue(name)
    rendered = thick_slab_reflectance(tissue, wavelength_nm, samples=1 << 16, seed=1)
    assert rendered == pytest.approx(float(tissue.total_diffuse_reflectance(wavelength_nm)), rel=0.05)


def test_none_mode_albedo_matches_the_volumetric_boundary(variant):
    # the volumetric material's own boundary (null + F0 specular) vs the closed form behind the
    # Lambertian albedo: F0 (the meter sees the specular reflection too) + (1 - F0)^2 R_d / (1 - F0 R_d)
    from slsim.meters import thick_slab_reflectance

    tissue = load_tissue("silicone_heart_phantom")  # g = 0.7: the least noisy preset (~0.3 % at 2^15)
    f0, r_d = tissue.specular_reflectance, float(tissue.total_diffuse_reflectance(600.0))
    rendered = thick_slab_reflectance(tissue, 600.0, samples=1 << 15, boundary="material", seed=2)
    assert rendered == pytest.approx(f0 + (1 - f0) * float(tissue.lambertian_albedo(600.0)), rel=0.02)
    assert (1 - f0) * float(tissue.lambertian_albedo(600.0)) == pytest.approx((1 - f0) ** 2 * r_d / (1 - f0 * r_d))
