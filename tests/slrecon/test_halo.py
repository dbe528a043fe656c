"""Neighbours' halos (subsurface scattering): slrecon.preprocess.spot_halos and the decoder's use of it.

Synthetic images (slrecon.synthetic.render_spots with its exponential halo term): on tissue every
spot spreads into a halo that reaches the next spots' segments, so the colour summed over a dim
spot's segment is mostly its bright neighbours' (other wavelengths). The decoder takes colours
from each spot's own light (segment sum minus the modelled halos) and widens colour_sigma by the
model's error; on a clean image nothing changes.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from slrecon.decode import HALO_MODEL_ERROR, decode_image
from slio.filters import load_filter_set
from slrecon.geometry import Calibration
from slrecon.preprocess import colour_vectors, spectral_angle, spot_halos
from slrecon.reference import ReferencePattern
from slrecon.synthetic import hex_centres, render_spots
from slrecon.synthetic_pattern import probe_calibration, spots_on_plane


def _probe_frame(filters: str, *, halo_peak: float, seed: int = 0, dynamic_range: float = 30.0):
    """The 127-fibre probe on a tilted plane at 100 mm (1024 x 768, spots ~27.5 px apart), each
    spot's peak log-uniform in [1/dynamic_range, 1], a halo halo_peak x exp(-r / L) with L from
    0.25 (420 nm) to 0.5 (750 nm) spacings (red light spreads further in tissue).
    Returns (image, reference, true uv (n, 2), true fibre (n,))."""
    cal = Calibration.from_dict(probe_calibration(seed=seed))
    F = load_filter_set(filters)
    ref = ReferencePattern.from_calibration(cal, F)
    uv, _, ok = spots_on_plane(cal, [0.0, 0.0, 100.0], [0.2, 0.1, -1.0])
    fib = np.flatnonzero(ok)
    rng = np.random.default_rng(seed)
    wl = cal.centre_wavelength_nm[fib]
    pitch = 27.5
    amplitude = np.exp(rng.uniform(-np.log(dynamic_range), 0.0, fib.size))
    w, h = cal.image_size_px
    image = render_spots((h, w), uv[fib], colour_vectors(F.response(wl)), radius_px=0.3 * pitch,
                         amplitude=amplitude, halo_peak=halo_peak,
                         halo_length_px=pitch * np.interp(wl, [420.0, 750.0], [0.25, 0.5]), noise_sigma=3e-4, rng=rng)
    return image, ref, uv[fib], fib


def _identification_scores(res, uv_true, fibre_true):
    """(Sen, Pre) of identification: a detection within 2 px of a true spot must carry its fibre."""
    d = np.linalg.norm(res.centroids_px[:, None, :] - uv_true[None, :, :], axis=2)
    truth = np.where(d.min(axis=1) < 2.0, fibre_true[d.argmin(axis=1)], -1)
    assigned = res.identification.fibre >= 0
    correct = assigned & (res.identification.fibre == truth)
    return correct.sum() / fibre_true.size, correct.sum() / max(assigned.sum(), 1)


@pytest.mark.parametrize("filters", ["ms8", "rgb"])
def test_spots_are_identified_through_their_neighbours_halos(filters):
    """Halo 8 % of the peak: without the halo model the colours are off by 13-23 deg at the 90th
    percentile and identification collapses (measured Sen 22 % 8-band, 39 % RGB; asserted < 60 %);
    with it, every spot is identified correctly (measured 100 / 100 on seeds 0 and 1; asserted
    Sen >= 95 %, Pre >= 99 %: the issue's acceptance on the heart phantom, with some margin for
    other platforms' rounding)."""
    image, ref, uv, fib = _probe_frame(filters, halo_peak=0.08)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = decode_image(image, ref, method="fast", halo=False)
        res = decode_image(image, ref, method="fast")
    assert plain.n_spots == res.n_spots == fib.size
    assert _identification_scores(plain, uv, fib)[0] < 0.6
    sen, pre = _identification_scores(res, uv, fib)
    assert sen >= 0.95 and pre >= 0.99
    # colour_sigma carries the model's error: at least HALO_MODEL_ERROR x the halo fraction
    assert np.all(res.colour_sigma >= np.minimum(HALO_MODEL_ERROR * res.halo_fraction, np.pi / 2) - 1e-12)
    assert plain.halo_fraction is None


def _hex_scene(*, halo_peak: float, n_channels: int = 3, seed: int = 0, noise_sigma: float = 0.0):
    """61 spots 24 px apart (biweight radius 7 px), random colours, peaks log-uniform over 50:1,
    one halo length (8 px); labels = each spot's Voronoi cell within 12 px of its centre.
    Returns (image, labels, centres, colours, amplitude)."""
    rng = np.random.default_rng(seed)
    centres = hex_centres(4, 24.0, (150.0, 130.0)) + rng.uniform(-1.0, 1.0, (61, 2))
    colours = colour_vectors(rng.uniform(0.05, 1.0, (61, n_channels)) ** 3)
    amplitude = np.exp(rng.uniform(-np.log(50.0), 0.0, 61))
    image = render_spots((260, 300), centres, colours, radius_px=7.0, amplitude=amplitude, halo_peak=halo_peak,
                         halo_length_px=8.0, noise_sigma=noise_sigma, rng=rng)
    jj, ii = np.mgrid[0:260, 0:300]
    d = np.hypot(ii[..., None] - centres[:, 0], jj[..., None] - centres[:, 1])
    labels = np.where(d.min(axis=2) <= 12.0, d.argmin(axis=2) + 1, 0).astype(np.int32)
    return image, labels, centres, colours, amplitude


def test_spot_halos_recovers_each_spots_own_colour_and_the_halo_kernel():
    """Halo 4 % of the peak, 50:1 peaks: the segment sums are > 5 deg off for the worst 10 %
    (measured 13-19 deg on seeds 0-2), the own light within 1 deg (measured 0.4-0.5 deg: the model
    is exact here but for its piecewise-linear kernel, the halo beyond 2 spacings it ignores and the
    noise). The kernel, the fraction of a spot's own light per pixel at distance r, matches the
    rendered halo 0.04 exp(-r / 8) / (the spot's segment profile sum) within 10 % where it is well
    sampled (0.6-1.5 spacings; measured <= 6 %)."""
    image, labels, centres, colours, amplitude = _hex_scene(halo_peak=0.04, noise_sigma=1e-4)
    h = spot_halos(image, labels, centres)
    raw = np.degrees(spectral_angle(h.segment_sum, colours))
    own = np.degrees(spectral_angle(h.own, colours))
    assert np.quantile(raw, 0.9) > 5.0
    assert np.quantile(own, 0.9) < 1.0
    assert 21.0 < h.spacing_px < 24.5  # a 24 px lattice jittered by +-1 px: nearest neighbours ~23 px
    # the rendered profile of one spot, summed over a 12 px disc (its segment), without the halo part
    one = render_spots((41, 41), [[20.0, 20.0]], [[1.0]], radius_px=7.0, halo_peak=0.04, halo_length_px=8.0)[..., 0]
    jj, ii = np.mgrid[0:41, 0:41]
    own_sum = one[np.hypot(ii - 20, jj - 20) <= 12.0].sum()
    r = h.radii_px
    sampled = (r >= 0.6 * h.spacing_px) & (r <= 1.5 * h.spacing_px)
    expected = 0.04 * np.exp(-r[sampled] / 8.0) / own_sum
    np.testing.assert_allclose(h.kernel[:, sampled], np.broadcast_to(expected, (3, sampled.sum())), rtol=0.1)


def test_checkerboard_half_sampling_gives_the_same_model():
    """The default fit samples half of everything, on a checkerboard: the gap and far blocks, and
    the segment pixels its halo sums run over (a quadrature of the smooth kernel). On the hex scene
    (2.2k gap blocks, 8 knots, 12 px segments) the kernels of the two fits agree within 1 % of the
    kernel's peak (measured 0.2-0.6 % on seeds 0-2) and each spot's own colour within 0.2 deg at
    the 90th percentile (measured 0.09-0.10 deg; at most 0.28), against their 0.3-0.6 deg from
    the true colours: the gaps over-determine the kernel, and the quadrature's error is a small
    part of the model's."""
    for seed in range(3):
        image, labels, centres, colours, _ = _hex_scene(halo_peak=0.04, noise_sigma=1e-4, seed=seed)
        half = spot_halos(image, labels, centres)
        full = spot_halos(image, labels, centres, checkerboard=False)
        assert abs(half.n_gap_px / full.n_gap_px - 0.5) < 0.02
        assert np.abs(half.kernel - full.kernel).max() < 0.01 * np.abs(full.kernel).max()
        shift = np.degrees(spectral_angle(half.own, full.own))
        assert np.quantile(shift, 0.9) < 0.2 and shift.max() < 0.5


def test_spot_halos_leaves_a_clean_image_alone():
    """No halo: the gaps are dark, so the kernel and the halos are 0 and the own light is the
    segment sum, exactly without noise. With noise (1e-3 of the brightest peak, the dimmest at 0.02)
    the kernel fits noise only and the colours move by less than the noise moves them: measured on
    seeds 1-3, shift 0.12-0.32 deg vs the noise's 0.74-1.1 deg from the truth at the 90th
    percentile, and the own light no further from the truth than the segment sum (x 0.84-1.39);
    asserted: shift < the noise's error, own error < 2 x the segment sum's."""
    image, labels, centres, colours, _ = _hex_scene(halo_peak=0.0)
    h = spot_halos(image, labels, centres)
    assert np.all(h.kernel == 0.0) and np.all(h.halo == 0.0) and np.all(h.background == 0.0)
    np.testing.assert_array_equal(h.own, h.segment_sum)
    for seed in (1, 2, 3):
        noisy, labels, centres, colours, _ = _hex_scene(halo_peak=0.0, noise_sigma=1e-3, seed=seed)
        hn = spot_halos(noisy, labels, centres)
        plain = np.stack([np.bincount(labels[labels > 0] - 1, noisy[labels > 0][:, c]) for c in range(3)], axis=1)
        noise_error = np.quantile(np.degrees(spectral_angle(plain, colours)), 0.9)
        assert np.quantile(np.degrees(spectral_angle(hn.own, plain)), 0.9) < noise_error
        assert np.quantile(np.degrees(spectral_angle(hn.own, colours)), 0.9) < 2.0 * noise_error


def test_spot_halos_without_neighbours_models_no_halo():
    image = render_spots((40, 40), [[20.0, 20.0]], [[1.0, 0.5]], radius_px=5.0, halo_peak=0.05)
    labels = (np.hypot(*np.mgrid[0:40, 0:40] - 20.0) <= 8).astype(np.int32)
    h = spot_halos(image, labels, [[20.0, 20.0]])
    assert h.n_gap_px == 0 and np.all(h.halo == 0.0)
    np.testing.assert_allclose(h.own, h.segment_sum)
    empty = spot_halos(image, np.zeros((40, 40), np.int32), np.zeros((0, 2)))
    assert empty.own.shape == (0, 2) and empty.halo_fraction.shape == (0,)


def test_halo_model_scales_with_each_channel():
    """The decoder fits the halos on the unscaled image and scales the result (SpotHalos.scaled):
    the fit is linear in each channel, so this equals fitting the channel-scaled image up to float32
    rounding of the scaled pixels (1e-6 relative); the kernel and the gap count do not change."""
    image, labels, centres, _, _ = _hex_scene(halo_peak=0.04, noise_sigma=1e-4)
    scale = np.array([0.5, 3.0, 40.0])
    direct = spot_halos(image * scale.astype(np.float32), labels, centres)
    scaled = spot_halos(image, labels, centres).scaled(scale)
    for name in ("own", "halo", "segment_sum", "background"):
        a, b = getattr(direct, name), getattr(scaled, name)
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6 * np.abs(a).max(), err_msg=name)
    np.testing.assert_allclose(scaled.kernel, direct.kernel, rtol=1e-5, atol=1e-9)
    assert scaled.n_gap_px == direct.n_gap_px


def test_fit_halos_names_block_means_of_the_wrong_shape():
    """Block means from another block size (or image) are refused with the expected shape named."""
    from slrecon.preprocess import channel_sum_and_block_means, fit_halos, segment_sums

    image, labels, centres, _, _ = _hex_scene(halo_peak=0.04, noise_sigma=1e-4)
    sums, area = segment_sums(image, labels, len(centres))
    _, other = channel_sum_and_block_means(image, block_px=8)
    with pytest.raises(ValueError, match="block_means: expected shape"):
        fit_halos(image, labels, centres, sums, area, block_means=other)
    _, same = channel_sum_and_block_means(image)
    given = fit_halos(image, labels, centres, sums, area, block_means=same)
    np.testing.assert_array_equal(given.own, fit_halos(image, labels, centres, sums, area).own)
