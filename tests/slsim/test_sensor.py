"""The EMVA 1288 sensor model: photon transfer, shot-noise statistics, saturation, fixed patterns,
radiometry (QE, camera equation), auto exposure and config errors. No rendering needed."""
from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np
import pytest
from scipy import constants

from slsim import sensor as S
from slsim.camera import CAMERAS_DIR, CameraConfig
from slio.validate import ConfigError
from slio.filters import load_filter_set
from slsim.grid import WAVELENGTH_GRID_NM, on_grid
from slsim.photon_transfer import photon_transfer
from slsim.spectra import SPECTRA_DIR

SENSOR = S.SensorConfig()
CAMERA_FILE = CAMERAS_DIR / "icx204_endoscope.toml"


class FlatCamera(CameraConfig):
    """Stand-in camera without vignetting: relative illumination 1 everywhere."""

    def relative_illumination(self) -> np.ndarray:
        return np.ones((self.height_px, self.width_px), dtype=np.float32)


class RampCamera(CameraConfig):
    """Stand-in camera whose vignetting falls linearly from 1 (left) to 0.5 (right)."""

    def relative_illumination(self) -> np.ndarray:
        return np.tile(np.linspace(1.0, 0.5, self.width_px, dtype=np.float32), (self.height_px, 1))


def _pairs(rate: np.ndarray, exposures: list[float], sensor: S.SensorConfig, seed: int) -> dict:
    """Two frames per exposure, each with its own seed."""
    return {t: (S.expose(rate, sensor, t, seed=seed + 2 * i), S.expose(rate, sensor, t, seed=seed + 2 * i + 1))
            for i, t in enumerate(exposures)}


def _spatial_variance(frames: list[np.ndarray]) -> float:
    """EMVA 1288 spatial variance, DN^2: of the frames' mean, less the temporal variance left in it."""
    stack = np.stack(frames).astype(np.float64)
    return float(stack.mean(axis=0).var() - stack.var(axis=0, ddof=1).mean() / len(frames))


def _qe_table() -> dict[float, float]:
    """The QE file read independently of slsim.spectra: {wavelength_nm: qe}."""
    lines = [line for line in (SPECTRA_DIR / SENSOR.quantum_efficiency).read_text().splitlines()
             if not line.startswith("#")]
    assert lines[0] == "wavelength_nm,qe"
    return {float(w): float(q) for w, q in (line.split(",") for line in lines[1:])}


def test_photon_transfer_recovers_gain_read_noise_and_dark_current():
    # Flat field reaching 70 % of the well at 1 s; exposures up to 2 s (longer than a video frame, as
    # in an EMVA 1288 measurement) make the 25 e-/s dark current measurable; the last two saturate.
    shape = (512, 512)
    exposures = list(np.geomspace(0.01, 1.0, 10)) + [1.5, 2.0]
    flat = np.full(shape, 0.7 * SENSOR.full_well_e / 1.0, dtype=np.float32)
    ptc = photon_transfer(_pairs(flat, exposures, SENSOR, 0), _pairs(np.zeros(shape), exposures, SENSOR, 100))
    # 3 % / 5 %: the issue's acceptance; the estimates' own scatter at 262k pixels is ~0.3 %.
    assert ptc.gain_dn_per_e == pytest.approx(SENSOR.system_gain_dn_per_e, rel=0.03)
    assert ptc.read_noise_e == pytest.approx(SENSOR.read_noise_e, rel=0.05)
    assert ptc.dark_current_e_per_s == pytest.approx(SENSOR.dark_current_e_per_s, rel=0.05)
    in_fit = ptc.table["in_fit"]
    assert in_fit.sum() >= 8 and not in_fit[-3:].any()  # 70 % of saturation and above: out of the fit
    # the saturated pairs sit at the full well's DN, with no temporal noise left
    assert ptc.table["mu_y_dn"][-1] == pytest.approx(SENSOR.saturation_dn) and ptc.table["var_y_dn2"][-1] < 1e-3


@pytest.mark.parametrize("mean_e", [0.004, 0.05, 0.83, 2.9, 5.0, 25.0])  # thinning, inversion, numpy
def test_shot_noise_is_poisson_bin_by_bin(mean_e):
    # K = 1 DN/e-, no read noise, no offset, no fixed pattern: the DN are the electron counts.
    counter = replace(SENSOR, read_noise_e=0.0, system_gain_dn_per_e=1.0, black_level_dn=0.0, bit_depth=16,
                      prnu=0.0, dsnu_e_per_s=0.0, dark_current_e_per_s=mean_e)
    counts = S.expose(np.zeros((512, 512)), counter, 1.0, seed=7).ravel()
    k = np.arange(int(mean_e + 8 * math.sqrt(mean_e) + 8))
    pmf = np.exp(-mean_e + k * math.log(mean_e) - np.array([math.lgamma(i + 1) for i in k]))
    observed = np.bincount(counts, minlength=k.size)[:k.size] / counts.size
    z = (observed - pmf) / np.sqrt(pmf * (1 - pmf) / counts.size)
    # 5 sigma per bin: ~30 bins, so a correct sampler fails this with probability < 1e-5.
    assert np.abs(z[pmf > 1e-7]).max() < 5
    assert counts.max() < k.size


def test_mixed_regimes_in_one_frame_keep_their_poisson_statistics():
    # Columns of four means: thinning (0.001 e-), inversion over a few draws only (0.5), Generator.poisson
    # (10) and the Gaussian regime (100), as in an SL frame (dark background, spot edges, spot cores).
    counter = replace(SENSOR, read_noise_e=0.0, system_gain_dn_per_e=1.0, black_level_dn=0.0, bit_depth=16,
                      prnu=0.0, dsnu_e_per_s=0.0, dark_current_e_per_s=0.0)
    groups = {0.001: slice(0, 464), 0.5: slice(464, 488), 10.0: slice(488, 500), 100.0: slice(500, 512)}
    rate = np.zeros((512, 512), dtype=np.float32)
    for mean_e, cols in groups.items():
        rate[:, cols] = mean_e
    counts = S.expose(rate, counter, 1.0, seed=11).astype(np.float64)
    for mean_e, cols in groups.items():
        group = counts[:, cols]
        # 5 sigma: the scatter of a mean of N Poisson draws is sqrt(mean / N)
        assert abs(group.mean() - mean_e) < 5 * math.sqrt(mean_e / group.size)
        if mean_e < 1:  # and P(X = 0), binomial scatter
            p0 = math.exp(-mean_e)
            assert abs(np.mean(group == 0) - p0) < 5 * math.sqrt(p0 * (1 - p0) / group.size)


def test_every_pixel_drawn_keeps_the_poisson_statistics(monkeypatch):
    # The two tests above, with no block taken as sparse: the faint pixels are thinned among all.
    monkeypatch.setattr(S, "SPARSE_MAX_FRACTION", -1.0)
    test_shot_noise_is_poisson_bin_by_bin(0.004)
    test_mixed_regimes_in_one_frame_keep_their_poisson_statistics()


def test_gaussian_regime_has_variance_equal_to_mean():
    counter = replace(SENSOR, read_noise_e=0.0, system_gain_dn_per_e=1.0, black_level_dn=0.0, bit_depth=16,
                      prnu=0.0, dsnu_e_per_s=0.0, dark_current_e_per_s=0.0)
    counts = S.expose(np.full((512, 512), 400.0), counter, 1.0, seed=3).astype(np.float64)
    # 1 %: the variance estimate's scatter at 262k samples is 0.3 %; the mean's is 0.01 %.
    assert counts.mean() == pytest.approx(400.0, rel=1e-3)
    assert counts.var() == pytest.approx(400.0 + 1 / 12, rel=0.01)


def test_full_well_saturates_before_the_12_bit_adc():
    frame = S.expose(np.full((64, 64, 3), 1e9, dtype=np.float32), SENSOR, 0.01, seed=0)
    assert frame.dtype == np.uint16 and frame.shape == (64, 64, 3)
    assert np.all(frame == round(0.32 * 12000 + 64))  # 3904 DN: the well, below the ADC's 4095


def test_adc_saturates_first_at_high_gain_and_8_bits_end_at_255():
    bright = np.full((64, 64), 1e9, dtype=np.float32)
    high_gain = replace(SENSOR, system_gain_dn_per_e=0.5)  # 12 ke- would be 6064 DN
    assert np.all(S.expose(bright, high_gain, 0.01, seed=0) == 4095)
    eight_bit = replace(SENSOR, bit_depth=8, system_gain_dn_per_e=0.05, black_level_dn=4.0)
    frame = S.expose(bright, eight_bit, 0.01, seed=0)
    assert frame.dtype == np.uint16 and frame.shape == (64, 64) and np.all(frame == 255)
    mid = S.expose(np.full((64, 64), 1e5, dtype=np.float32), eight_bit, 0.01, seed=0)  # 1000 e- -> ~54 DN
    assert mid.min() > 40 and mid.max() < 70


def test_black_level_offset_and_clip_at_zero():
    noiseless = replace(SENSOR, read_noise_e=0.0, dark_current_e_per_s=0.0, dsnu_e_per_s=0.0)
    assert np.all(S.expose(np.zeros((32, 32, 2)), noiseless, 0.033, seed=0) == 64)
    dark = S.expose(np.zeros((256, 256)), SENSOR, 0.033, seed=0).astype(np.float64)
    # mean black + K D t; 0.05 DN is > 10x the mean's scatter (3.8 DN / 256)
    assert dark.mean() == pytest.approx(64 + 0.32 * 25 * 0.033, abs=0.05)
    no_offset = replace(SENSOR, black_level_dn=0.0)
    clipped = S.expose(np.zeros((256, 256)), no_offset, 0.001, seed=0)
    assert clipped.min() == 0 and 0.4 < np.mean(clipped == 0) < 0.6  # read noise below 0 DN is clipped


def test_fixed_pattern_belongs_to_the_sensor_and_has_the_configured_std():
    prnu, dsnu = S.fixed_patterns(SENSOR, (512, 512))
    again = S.fixed_patterns.__wrapped__(SENSOR, (512, 512))  # regenerated, not from the cache
    np.testing.assert_array_equal(prnu, again[0])
    np.testing.assert_array_equal(dsnu, again[1])
    other = S.fixed_patterns(replace(SENSOR, fpn_seed=SENSOR.fpn_seed + 1), (512, 512))[0]
    assert abs(np.corrcoef(prnu.ravel(), other.ravel())[0, 1]) < 0.01
    assert dsnu.min() >= -SENSOR.dark_current_e_per_s  # no pixel has negative dark current
    # measured EMVA-style from frames (4 per point): PRNU on a half-full flat, DSNU on 2 s darks.
    # 3 %: the estimates' scatter at 262k pixels is < 0.5 %.
    t, shape = 0.02, (512, 512)
    flat = np.full(shape, 0.5 * SENSOR.full_well_e / t, dtype=np.float32)
    flats = [S.expose(flat, SENSOR, t, seed=s) for s in range(4)]
    darks = [S.expose(np.zeros(shape), SENSOR, t, seed=10 + s) for s in range(4)]
    signal = np.mean(flats, dtype=np.float64) - np.mean(darks, dtype=np.float64)
    prnu_measured = math.sqrt(_spatial_variance(flats) - _spatial_variance(darks)) / signal
    assert prnu_measured == pytest.approx(SENSOR.prnu, rel=0.03)
    long_darks = [S.expose(np.zeros(shape), SENSOR, 2.0, seed=20 + s) for s in range(4)]
    dsnu_measured = math.sqrt(_spatial_variance(long_darks)) / (SENSOR.system_gain_dn_per_e * 2.0)
    assert dsnu_measured == pytest.approx(SENSOR.dsnu_e_per_s, rel=0.03)


def test_temporal_noise_comes_from_the_seed_alone(monkeypatch):
    no_fpn = replace(SENSOR, prnu=0.0, dsnu_e_per_s=0.0)
    rate = np.full((256, 256, 2), 1e5, dtype=np.float32)
    a = S.expose(rate, no_fpn, 0.03, seed=1)
    b = S.expose(rate, no_fpn, 0.03, seed=2)
    monkeypatch.setattr(S, "THREADS", 1)
    np.testing.assert_array_equal(S.expose(rate, no_fpn, 0.03, seed=1), a)  # any thread count
    assert np.mean(a != b) > 0.9
    # independent: |r| < 5 / sqrt(N) with N = 131k pixel-channels
    assert abs(np.corrcoef(a.ravel().astype(float), b.ravel().astype(float))[0, 1]) < 5 / math.sqrt(a.size)


def _sl_like(shape=(512, 512, 2), lit_columns=slice(448, 512), mean_e=400.0, t=1e-5) -> np.ndarray:
    """e-/s: dark but for a band of lit columns in channel 1, at exposure t (s) mean_e electrons."""
    rate = np.zeros(shape, dtype=np.float32)
    rate[:, lit_columns, 1] = mean_e / t
    return rate


def test_dark_pixels_of_a_sparse_frame_have_the_exact_read_noise_distribution():
    # An SL frame's background: no electron at a 10 us exposure, so each DN is the read noise alone,
    # round(K N(0, 12 e-) + 64) (3.84 DN rms), drawn from the inversion table. Compared bin by bin
    # with the normal CDF, 5 sigma per bin (~40 bins: a correct sampler fails with p < 1e-4).
    no_dark = replace(SENSOR, dark_current_e_per_s=0.0, dsnu_e_per_s=0.0)
    frame = S.expose(_sl_like(), no_dark, 1e-5, seed=5)
    dn = np.concatenate([frame[..., 0].ravel(), frame[:, :448, 1].ravel()])
    scale = no_dark.system_gain_dn_per_e * no_dark.read_noise_e
    k = np.arange(100)
    cdf = np.array([0.5 * math.erfc(-(x + 0.5 - no_dark.black_level_dn) / (scale * math.sqrt(2))) for x in k])
    pmf = np.diff(cdf, prepend=0.0)
    observed = np.bincount(dn, minlength=k.size)[:k.size] / dn.size
    binned = pmf > 1e-7
    z = (observed[binned] - pmf[binned]) / np.sqrt(pmf[binned] * (1 - pmf[binned]) / dn.size)
    assert np.abs(z).max() < 5 and dn.max() < k.size
    # read noise recovered within 1 % (its estimate scatters by 0.1 % at 491k pixels)
    assert math.sqrt(dn.var() - 1 / 12) / no_dark.system_gain_dn_per_e == pytest.approx(no_dark.read_noise_e, rel=0.01)


COUNTER = replace(SENSOR, read_noise_e=0.0, system_gain_dn_per_e=1.0, black_level_dn=0.0, bit_depth=16, prnu=0.0,
                  dsnu_e_per_s=0.0)  # DN = electrons: shot noise alone


@pytest.mark.parametrize("sensor, mean_e", [(replace(SENSOR, prnu=0.0, dsnu_e_per_s=0.0), 400.0), (COUNTER, 10.0)])
def test_lit_pixels_of_a_sparse_frame_keep_shot_and_read_noise(monkeypatch, sensor, mean_e):
    # 1/16 of the frame lit, in the Gaussian (400 e-) or the Poisson regime (10 e-): those pixels
    # alone are drawn; their mean and variance (e-) are those of a frame lit all over, and the model's.
    k, black = sensor.system_gain_dn_per_e, sensor.black_level_dn
    sparse = S.expose(_sl_like(mean_e=mean_e), sensor, 1e-5, seed=8)
    dense = S.expose(np.full((256, 256), mean_e / 1e-5, dtype=np.float32), sensor, 1e-5, seed=9)
    expected_e = mean_e + sensor.dark_current_e_per_s * 1e-5
    for lit in (sparse[:, 448:, 1], dense):
        e = (lit.astype(np.float64) - black) / k
        # 5 sigma for the mean (sqrt(var / N), N = 32k or 65k); 4 % for the variance (its scatter < 0.8 %)
        assert abs(e.mean() - expected_e) < 5 * math.sqrt(e.var() / e.size)
        assert e.var() == pytest.approx(expected_e + sensor.read_noise_e ** 2 + 1 / (12 * k ** 2), rel=0.04)
    monkeypatch.setattr(S, "THREADS", 1)  # seeded: the same frame on any number of threads
    np.testing.assert_array_equal(S.expose(_sl_like(mean_e=mean_e), sensor, 1e-5, seed=8), sparse)


def test_qe_file_is_the_documented_model():
    table = _qe_table()
    lam = np.array(sorted(table))
    np.testing.assert_array_equal(lam, np.arange(380.0, 781.0, 5.0))
    w = np.where(lam < 530, 135.0, 240.0)
    # 1e-5 relative: tabulated with 6 significant digits.
    np.testing.assert_allclose([table[x] for x in lam], 0.58 * np.exp(-((lam - 530) / w) ** 2), rtol=1e-5)
    assert 0.28 < table[420.0] < 0.32 and 0.23 < table[750.0] < 0.27 and max(table.values()) == 0.58


def test_electron_filter_set_converts_to_electrons_per_joule():
    ms8 = on_grid(load_filter_set("ms8"))
    electrons = S.electron_filter_set(ms8, SENSOR)
    assert electrons.names == ms8.names and electrons.spec == "ms8+qe:icx204_endoscope"
    i = int(np.flatnonzero(WAVELENGTH_GRID_NM == 550.0)[0])
    expected = _qe_table()[550.0] * 550e-9 / (constants.h * constants.c)
    # 1e-6: the tolerance; both sides are float64 products of the same numbers.
    np.testing.assert_allclose(electrons.transmission[:, i] / ms8.transmission[:, i], expected, rtol=1e-6)


def test_electron_rate_is_the_camera_equation_times_pixel_area():
    radiance = 2.5e12  # e- s^-1 mm^-2 sr^-1
    expected = np.pi * radiance * SENSOR.optics_transmission / (4 * SENSOR.f_number ** 2) * (4.65e-3) ** 2
    rate = S.electron_rate(np.full((48, 64, 3), radiance, dtype=np.float32), FlatCamera(width_px=64, height_px=48),
                           SENSOR)
    assert rate.dtype == np.float32 and rate.shape == (48, 64, 3)
    np.testing.assert_allclose(rate, expected, rtol=3e-7)  # float32: a few roundings of 6e-8
    ramp = RampCamera(width_px=64, height_px=48)
    vignetted = S.electron_rate(np.full((48, 64), radiance, dtype=np.float32), ramp, SENSOR)
    np.testing.assert_allclose(vignetted, expected * ramp.relative_illumination(), rtol=3e-7)
    with pytest.raises(ValueError, match="expected shape"):
        S.electron_rate(np.zeros((10, 10, 3)), ramp, SENSOR)


def _blob(shape=(128, 128, 2), peak=1e6, sigma_px=10.0) -> np.ndarray:
    """A smooth spot (e-/s) in channel 1 of an otherwise dark frame."""
    y, x = np.mgrid[:shape[0], :shape[1]]
    rate = np.zeros(shape, dtype=np.float32)
    rate[..., 1] = peak * np.exp(-((x - 60) ** 2 + (y - 70) ** 2) / (2 * sigma_px ** 2))
    return rate


def test_auto_exposure_puts_the_brightest_pixel_at_the_target():
    rate = _blob()
    t = S.auto_exposure(rate, SENSOR)
    peak_e = (rate.max() + SENSOR.dark_current_e_per_s) * t
    # 1 %: the robust peak is the brightest neighbour of the spot's peak, exp(-1/200) below it
    assert 0.8 * SENSOR.full_well_e <= peak_e <= 0.81 * SENSOR.full_well_e
    frame = S.expose(rate, SENSOR, t, seed=0).astype(np.float64)
    core = frame[69:72, 59:62, 1].mean()  # the 3 x 3 core; 1 %: PRNU and noise average over 9 pixels
    assert core == pytest.approx(0.32 * 0.8 * SENSOR.full_well_e + 64, rel=0.01)
    firefly = rate.copy()
    firefly[10, 100, 0] = 1e3 * rate.max()  # a lone outlier does not set the exposure
    assert S.auto_exposure(firefly, SENSOR) == t
    high_gain = replace(SENSOR, system_gain_dn_per_e=0.5)  # the ADC saturates at 8062 e-
    peak_adc = (rate.max() + SENSOR.dark_current_e_per_s) * S.auto_exposure(rate, high_gain)
    assert 0.8 * (4095 - 64) / 0.5 <= peak_adc <= 0.81 * (4095 - 64) / 0.5


@pytest.mark.parametrize("shape", [(768, 1024, 8), (97, 131, 5), (1, 50, 3), (50, 1, 3), (64, 80)])
def test_auto_exposure_reads_the_brightest_neighbour_pair_exactly(shape):
    # Blocks are skipped where their brightest pixel cannot beat the pairs found: the result must be
    # the brute-force max over all 4-neighbour pairs of the dimmer pixel, per channel.
    rng = np.random.default_rng(sum(shape))
    rate = (rng.random(shape) ** 8 * 1e6).astype(np.float32)  # a few bright pixels among many dim ones
    x = rate if rate.ndim == 3 else rate[..., None]
    pairs = [np.minimum(x[1:], x[:-1]), np.minimum(x[:, 1:], x[:, :-1])]
    peak = np.max([p.max(axis=(0, 1)) for p in pairs if p.size], axis=0).astype(np.float64)
    peak += SENSOR.dark_current_e_per_s
    expected = np.minimum(SENSOR.exposure_max_s, 0.8 * SENSOR.saturation_e / peak)
    if rate.ndim == 3:
        np.testing.assert_array_equal(S.auto_exposure(rate, SENSOR, per_channel=True), expected)
    assert S.auto_exposure(rate, SENSOR) == expected.min()


def test_auto_exposure_of_a_dim_scene_is_the_frame_time():
    assert S.auto_exposure(np.full((32, 32), 10.0), SENSOR) == SENSOR.exposure_max_s
    assert S.auto_exposure(np.zeros((32, 32)), replace(SENSOR, dark_current_e_per_s=0.0, dsnu_e_per_s=0.0)) == 0.033


def test_the_named_camera_is_the_default_sensor():
    assert S.load_sensor("icx204_endoscope") == SENSOR
    assert S.load_sensor(str(CAMERA_FILE)) == SENSOR


@pytest.mark.parametrize("field, value, message", [
    ("bit_depth", 0, "sensor.bit_depth: expected one of 8, 10, 12, 14, 16, got 0"),
    ("full_well_e", -1.0, "sensor.full_well_e: expected a number > 0, got -1.0"),
    ("prnu", 0.5, "sensor.prnu: expected a fraction in [0, 0.1], got 0.5"),
    ("black_level_dn", 300.0, "sensor.black_level_dn: expected a number in [0, 255), got 300.0"),
    ("quantum_efficiency", "nope.csv", "sensor.quantum_efficiency: expected a .csv file in"),
])
def test_bad_sensor_values_name_the_field(field, value, message):
    kwargs = {field: value, **({"bit_depth": 8} if field == "black_level_dn" else {})}
    with pytest.raises(ConfigError, match=re.escape(message)):
        S.SensorConfig(**kwargs)


@pytest.mark.parametrize("edit, message", [
    (("bit_depth = 12", "bit_depth = 0"), "sensor.bit_depth: expected one of 8, 10, 12, 14, 16, got 0"),
    (("full_well_e = 12000.0", "full_well_e = -12000"), "sensor.full_well_e: expected a number > 0, got -12000.0"),
    (("full_well_e = 12000.0", 'full_well_e = "big"'), "sensor.full_well_e: expected a number, got 'big'"),
    (("read_noise_e =", "read_nosie_e ="), "sensor.read_nosie_e: unknown field (did you mean 'read_noise_e'?)"),
    (("dark_current_e_per_s = 25.0", ""), "sensor.dark_current_e_per_s: required field is missing"),
])
def test_bad_camera_file_names_file_and_field(tmp_path, edit, message):
    path = tmp_path / "bad_camera.toml"
    text = CAMERA_FILE.read_text()
    assert edit[0] in text
    path.write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(ConfigError, match=re.escape(f"{path}: {message}")):
        S.load_sensor(str(path))


def test_unknown_camera_and_missing_table_are_errors(tmp_path):
    with pytest.raises(ConfigError, match=r"no_such_camera.toml: camera file not found \(named cameras: icx204_endoscope"):
        S.load_sensor("no_such_camera")
    path = tmp_path / "geometry_only.toml"
    path.write_text("[geometry]\nwidth_px = 1024\n")
    with pytest.raises(ConfigError, match=re.escape(f"{path}: sensor: required table is missing")):
        S.load_sensor(str(path))


def test_camera_sensitivities_are_not_given_the_qe_twice():
    """'rgb' curves are whole-camera sensitivities (QE inside): only the peak QE scales them."""
    from slsim.grid import WAVELENGTH_GRID_NM

    sensor = S.SensorConfig()
    photons_per_j = WAVELENGTH_GRID_NM * 1e-9 / (constants.h * constants.c)
    rgb, ms8 = on_grid(load_filter_set("rgb")), on_grid(load_filter_set("ms8"))
    np.testing.assert_allclose(S.electron_filter_set(rgb, sensor).transmission,
                               rgb.transmission * S.quantum_efficiency(sensor).max() * photons_per_j, rtol=1e-12)
    np.testing.assert_allclose(S.electron_filter_set(ms8, sensor).transmission,
                               ms8.transmission * S.quantum_efficiency(sensor) * photons_per_j, rtol=1e-12)
