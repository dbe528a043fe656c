"""The diffusion mode: its Monte Carlo profiles, and the rendered subsurface light against the other modes."""
from __future__ import annotations

import numpy as np
import pytest

from slsim.diffusion import (RHO_EDGES, beam_profiles, energy_radius_mm, monte_carlo_exit_radii,
                             radial_profile_per_mm2, unit_profile)
from slsim.tissue import TissueOptics, load_tissue


def _medium(tissue: TissueOptics, wavelength_nm: float) -> dict:
    mu_a, mu_s = float(tissue.absorption_per_mm(wavelength_nm)), float(tissue.scattering_per_mm(wavelength_nm))
    return {"albedo": mu_s / (mu_a + mu_s), "anisotropy": tissue.anisotropy, "extinction_per_mm": mu_a + mu_s}


@pytest.mark.parametrize("albedo, g", [(0.95, 0.9), (0.995, 0.9), (0.99, 0.7)])
def test_forward_scattering_walk_agrees_with_adding_doubling(albedo, g):
    # the Henyey-Greenstein walk's total reflectance vs iadpython (40k photons: <= 0.25 % absolute
    # standard error; 2 % relative allowed, iad's 16-point quadrature is itself good to ~1 % at g = 0.9)
    t = TissueOptics(name="hg", reduced_scattering_500nm_per_mm=1.0 - g, scattering_power=0.0, anisotropy=g,
                     background_absorption_per_mm=(1 - albedo) / albedo)
    assert monte_carlo_exit_radii(albedo, g).size / 40_000 == pytest.approx(
        float(t.total_diffuse_reflectance(500.0)), rel=0.02, abs=0.003)


def test_profiles_are_unit_integrals_and_widen_with_albedo():
    annulus = np.pi * np.diff(RHO_EDGES ** 2)
    for albedo in (0.5, 0.99, 0.9995):
        assert np.sum(unit_profile(albedo, 0.9) * annulus) == pytest.approx(1.0, rel=1e-9)
    radii = [energy_radius_mm(0.9, albedo=a, anisotropy=0.9, extinction_per_mm=10.0) for a in (0.9, 0.99, 0.999)]
    assert radii[0] < radii[1] < radii[2]  # less absorption: light travels further before it leaves


def test_footprint_convolution_keeps_the_energy():
    # integrate each tabulated beam profile over the plane: 1 up to the 0.5 % cut at r_max (+ quadrature)
    r_max, table = beam_profiles(albedo=np.array([0.95, 0.998]), anisotropy=np.array([0.9, 0.9]),
                                 extinction_per_mm=np.array([15.0, 15.0]), footprint_radius_mm=np.array([0.4, 0.6]))
    for rm, row in zip(r_max, table, strict=True):
        r = np.linspace(0.0, rm, len(row))
        assert np.trapezoid(row * 2 * np.pi * r, r) == pytest.approx(1.0 - 0.005, abs=0.02)
    # and the footprint flattens the core: the convolved centre is below the bare profile's
    bare = radial_profile_per_mm2(np.array([0.0]), albedo=0.95, anisotropy=0.9, extinction_per_mm=15.0)[0]
    assert table[0, 0] < bare


@pytest.mark.parametrize("preset", ["bowel_mucosa_porcine", "silicone_heart_phantom", "liver"])
def test_red_spots_spread_more_than_blue(preset):
    tissue = load_tissue(preset)
    r = {wl: energy_radius_mm(0.9, **_medium(tissue, wl)) for wl in (450.0, 550.0, 700.0)}
    assert r[700.0] > r[450.0]
    if tissue.blood_volume_fraction > 0:
        assert r[550.0] < r[700.0]  # haemoglobin absorbs green: smaller spots there


def test_volumetric_encircled_energy_matches_the_diffusion_radius(variant):
    # the acceptance, at one wavelength: the volumetric medium's encircled fraction at the diffusion
    # profile's r90, measured the reciprocal way (2^13 paths: ~1 % noise), is 0.9 within 0.05
    from slsim.meters import spot_energy_fraction

    tissue, wl = load_tissue("bowel_mucosa_porcine"), 650.0
    r90 = energy_radius_mm(0.9, **_medium(tissue, wl))
    inside = spot_energy_fraction(tissue, wl, r90, samples=1 << 13, seed=1)
    total = spot_energy_fraction(tissue, wl, 30 * r90, samples=1 << 13, seed=2)
    assert inside / total == pytest.approx(0.9, abs=0.05)
    assert total == pytest.approx(float(tissue.total_diffuse_reflectance(wl)), rel=0.05)


def test_diffusion_and_none_modes_carry_the_same_energy(variant, projector, ms8):
    # on a thick slab every beam's diffuse light leaves the surface in both modes; only its spread differs,
    # so each band's image sum agrees (3 %: light spread past the image border and 4-spp noise)
    from slsim.camera import CameraConfig
    from slsim.render import render_image
    from slsim.scene import scene_from_dict
    from slsim.settings import RenderSettings

    camera = CameraConfig(width_px=160, height_px=120, hfov_deg=40.0, principal_offset_px=(-45.0, 0.0))
    sums = {}
    for mode in ("none", "diffusion"):
        scene = scene_from_dict({"name": "slab", "shape": [{
            "type": "plane", "center_mm": [0.0, 0.0, 100.0], "normal": [0.0, 0.0, -1.0], "size_mm": [300.0, 300.0],
            "material": {"preset": "bowel_mucosa_porcine", "subsurface": mode}}]}, source="test")
        sums[mode] = render_image(scene, camera, ms8, projector, RenderSettings(spp=4)).sum(axis=(0, 1))
    np.testing.assert_allclose(sums["diffusion"], sums["none"], rtol=0.03)


def test_under_white_light_diffusion_tissue_is_its_lambertian_albedo(variant, projector):
    # a broad light integrates the radial profile out: the diffusion material renders as `none`
    from slsim.camera import CameraConfig
    from slio.filters import load_filter_set
    from slsim.render import render_image
    from slsim.scene import scene_from_dict
    from slsim.settings import RenderSettings

    images = {}
    for mode in ("none", "diffusion"):
        scene = scene_from_dict({"name": "slab", "shape": [{
            "type": "plane", "center_mm": [0.0, 0.0, 100.0], "normal": [0.0, 0.0, -1.0], "size_mm": [300.0, 300.0],
            "material": {"preset": "liver", "subsurface": mode}}]}, source="test")
        images[mode] = render_image(scene, CameraConfig(width_px=64, height_px=48), load_filter_set("rgb"), projector,
                                    RenderSettings(spp=2, illumination="white"))
    assert images["none"].max() > 0
    np.testing.assert_array_equal(images["diffusion"], images["none"])


def test_single_scattering_limit_matches_the_closed_form():
    # a = 0.1, isotropic: nearly all reflected light is singly scattered. Closed form: a photon
    # scattered at depth z ~ Exp(1) escapes in direction mu = cos(theta) (uniform on (0, 1]) with
    # probability exp(-z / mu), at radius z tan(theta). The walk's encircled energy must follow it:
    # multiple scattering adds ~8 % of the light, further out (-0.01..-0.02), and 400k photons leave
    # ~6600 escapes (binomial error ~0.006): 0.03 absolute allowed.
    rng = np.random.default_rng(0)
    z, mu = -np.log(rng.random(1_000_000)), rng.random(1_000_000)
    weight, rho = np.exp(-z / mu), z * np.sqrt(1 - mu**2) / mu
    walk = monte_carlo_exit_radii(0.1, 0.0, n_photons=400_000)
    for radius in (0.25, 0.5, 1.0):
        assert np.mean(walk < radius) == pytest.approx(np.sum(weight * (rho < radius)) / weight.sum(), abs=0.03)
