"""The endoscope's image-space optics (slsim.optics) against independent references: the PSF's second
moment against the diffraction formula, energy, the lateral colour's centroid shift against the
analytic magnification and scipy's affine warp, the field stop and vignetting against closed forms,
a rendered frame's decoded centroids against the lateral colour's prediction, and the ideal optics
leaving frames as they were."""
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

import slsim  # noqa: F401  (before drjit)
from slio.validate import ConfigError
from slsim.camera import CAMERAS_DIR
from slsim.optics import OpticsConfig, apply_optics, band_centres_nm, load_camera_optics
from tests.conftest import image_moments

REPO = Path(__file__).resolve().parents[2]
PITCH_UM = 4.65
WAVELENGTHS_NM = np.array([450.0, 550.0, 700.0])


def _apply(image, optics, *, centre=(31.5, 31.5), focal_px=400.0, wavelengths=WAVELENGTHS_NM):
    return apply_optics(image, optics, band_wavelength_nm=wavelengths, principal_point_px=centre,
                        focal_px=focal_px, pixel_pitch_um=PITCH_UM)


def _gaussian_spot(shape, u0, v0, sigma):
    v, u = np.mgrid[0:shape[0], 0:shape[1]]
    return np.exp(-((u - u0) ** 2 + (v - v0) ** 2) / (2 * sigma ** 2)).astype(np.float32)


@pytest.mark.parametrize("aberration_um", [0.0, 4.65, 9.3])
def test_point_source_has_the_psf_second_moment(aberration_um):
    optics = OpticsConfig(blur=True, f_number=5.6, aberration_sigma_um=aberration_um)
    image = np.zeros((64, 64, 3), dtype=np.float32)
    image[32, 32] = 1.0
    out = _apply(image, optics)
    for c, wavelength in enumerate(WAVELENGTHS_NM):
        # independent reference: the Airy pattern's least-squares Gaussian, sigma = 0.21 lambda / NA' with
        # NA' = 1 / (2 N) (Zhang et al. 2007), in quadrature with the aberration term, in pixels
        sigma_px = np.hypot(0.21 * wavelength * 1e-3 / (1 / (2 * 5.6)), aberration_um) / PITCH_UM
        total, (cu, cv), var_u, var_v = image_moments(out[..., c])
        # the discrete Gaussian kernel's variance is sigma^2 exactly (0.05-0.3 px^2 here, also below a
        # pixel); 2 % covers float32 sums and the kernel's truncation at 6 sigma (< 1e-8 of the energy)
        assert var_u == pytest.approx(sigma_px ** 2, rel=0.02)
        assert var_v == pytest.approx(sigma_px ** 2, rel=0.02)
        assert (cu, cv) == pytest.approx((32.0, 32.0), abs=1e-4)  # a symmetric kernel does not move it
        assert total == pytest.approx(1.0, rel=1e-5)               # energy: the kernel sums to 1 (float32)


def test_blur_and_magnification_conserve_energy():
    rng = np.random.default_rng(5)
    image = np.zeros((96, 96, 3), dtype=np.float32)
    image[24:72, 24:72] = rng.random((48, 48, 3), dtype=np.float32)  # away from the borders
    optics = OpticsConfig(blur=True, aberration_sigma_um=6.0, lateral_ca=True, lateral_ca_per_nm=1e-4)
    out = _apply(image, optics, centre=(47.5, 47.5))
    # blur: the kernel sums to 1; magnification: the 1 / m^2 factor keeps the band's integral. Bilinear
    # resampling of a rough (random) image keeps its sum to ~1e-3 (interpolation weights sum to 1 per
    # output pixel, the input's pixels are each weighted ~m^2 on average)
    np.testing.assert_allclose(out.sum(axis=(0, 1)), image.sum(axis=(0, 1)), rtol=2e-3)
    assert not np.shares_memory(out, image) and out.dtype == np.float32


def test_lateral_ca_moves_a_spot_radially_by_k_delta_lambda_r():
    centre = (63.5, 63.5)
    u0, v0 = 63.5 + 52.0, 63.5 - 32.5  # r = 61.3 px from the principal point
    spot = _gaussian_spot((128, 128), u0, v0, 1.5)
    image = np.repeat(spot[..., None], 3, axis=2)
    k = 1e-4
    optics = OpticsConfig(lateral_ca=True, lateral_ca_per_nm=k, lateral_ca_reference_nm=550.0)
    out = _apply(image, optics, centre=centre)
    for c, wavelength in enumerate(WAVELENGTHS_NM):
        m = 1 + k * (wavelength - 550.0)  # -1 %, 0, +1.5 %: -0.61, 0, +0.92 px at r = 61.3 px
        expected = (centre[0] + m * (u0 - centre[0]), centre[1] + m * (v0 - centre[1]))
        total, centroid, _, _ = image_moments(out[..., c])
        # analytic position: the magnified spot is a Gaussian of sigma 1.5 m there; bilinear resampling
        # of a 1.5 px Gaussian biases its centroid by < 0.01 px, well inside the 0.05 px asked
        assert centroid == pytest.approx(expected, abs=0.05)
        assert total == pytest.approx(spot.sum(), rel=1e-3)
        # the same scaling by an independent warp: scipy's affine_transform (bilinear, the same inverse map)
        inverse = np.diag([1 / m, 1 / m])
        offset = np.array([centre[1], centre[0]]) * (1 - 1 / m)      # scipy's axes are (v, u)
        reference = ndimage.affine_transform(spot, inverse, offset=offset, order=1, mode="grid-constant") / m ** 2
        np.testing.assert_allclose(out[..., c], reference, atol=2e-4)  # float32 weights of the two warps


@pytest.mark.parametrize("radius", [0.0, 20.0, 41.0, 48.0, 50.0, 55.0, 59.0, 70.0])
def test_field_stop_and_vignetting_follow_their_closed_forms(radius):
    r0, w, focal, n = 50.0, 16.0, 80.0, 4.0
    optics = OpticsConfig(field_stop=True, field_stop_radius_px=r0, field_stop_edge_px=w, vignetting=True,
                          vignetting_exponent=n)
    centre = (80.0, 80.0)  # a pixel centre: pixel (80 + r, 80) lies at distance r
    out = _apply(np.ones((161, 161, 3), dtype=np.float32), optics, centre=centre, focal_px=focal)
    # closed forms: a raised-cosine edge from r0 - w/2 to r0 + w/2, and cos^4 of the chief ray's angle
    edge = 1.0 if radius <= r0 - w / 2 else 0.0 if radius >= r0 + w / 2 else \
        0.5 * (1 + np.cos(np.pi * (radius - r0 + w / 2) / w))
    cos4 = np.cos(np.arctan(radius / focal)) ** n
    np.testing.assert_allclose(out[80, 80 + int(radius)], edge * cos4, rtol=1e-6, atol=1e-7)  # float32
    if radius == r0:
        assert edge == pytest.approx(0.5)  # the stop's radius is its 50 % point


def test_each_part_switches_on_alone_and_the_ideal_optics_return_the_image():
    image = np.random.default_rng(1).random((40, 40, 3), dtype=np.float32)
    assert _apply(image, OpticsConfig()) is image  # ideal: no copy, no arithmetic, bit for bit
    on = dict(blur=True, aberration_sigma_um=4.0, lateral_ca=True, lateral_ca_per_nm=1e-4, field_stop=True,
              field_stop_radius_px=15.0, field_stop_edge_px=4.0, vignetting=True)
    changed = []
    for part in ("blur", "lateral_ca", "field_stop", "vignetting"):
        alone = OpticsConfig(**{**on, **{p: p == part for p in ("blur", "lateral_ca", "field_stop", "vignetting")}})
        assert not alone.is_ideal
        changed.append(not np.array_equal(_apply(image, alone, centre=(19.5, 19.5)), image))
    assert changed == [True] * 4


def test_presets_and_bad_optics(tmp_path):
    optics = load_camera_optics("icx204_rigid_endoscope")
    assert optics.name == "rigid_endoscope" and optics.blur and optics.lateral_ca and optics.field_stop
    assert optics.vignetting
    assert load_camera_optics("icx204_endoscope").is_ideal  # a camera file without [optics]
    with pytest.raises(ConfigError, match="optics.aberration_sigma_um"):
        OpticsConfig(aberration_sigma_um=-1.0)
    with pytest.raises(ConfigError, match="optics.blur"):
        OpticsConfig(blur="yes")
    text = (CAMERAS_DIR / "icx204_rigid_endoscope.toml").read_text()
    for old, new, field in (("f_number = 5.6                     # must", "f_number = 4.0  # must", "optics.f_number"),
                            ("vignetting_exponent = 4.0", "vignetting_exponant = 4.0", "optics.vignetting_exponant")):
        (tmp_path / "bad.toml").write_text(text.replace(old, new))
        with pytest.raises(ConfigError, match=field):  # one lens, one f-number; a misspelt field is named
            load_camera_optics(str(tmp_path / "bad.toml"))
    # cos^4 in the geometry and in the optics: refused (applied twice)
    (tmp_path / "twice.toml").write_text(text.replace("vignetting_cos4 = false", "vignetting_cos4 = true"))
    with pytest.raises(ConfigError, match="optics.vignetting"):
        load_camera_optics(str(tmp_path / "twice.toml"))
    # another image width (same field of view): the field stop's radius and edge scale with it, exactly
    half = load_camera_optics("icx204_rigid_endoscope", width_px=512)
    assert (half.field_stop_radius_px, half.field_stop_edge_px) == (0.5 * optics.field_stop_radius_px,
                                                                    0.5 * optics.field_stop_edge_px)
    assert half.aberration_sigma_um == optics.aberration_sigma_um
    # symmetric gaussian bands: the response-weighted mean is the band's centre_nm
    from slio.filters import load_filter_set
    np.testing.assert_allclose(band_centres_nm(load_filter_set("ms8")), np.arange(440, 721, 40), atol=0.5)


# --- rendered frames ---------------------------------------------------------------------------------

def _crop_spec(sensor="icx204_rigid_endoscope", **optics_overrides):
    """A 400 x 352 crop of the full 1024 x 768 frame around the plane's spot pattern: the same focal
    length (hfov 25.42 deg at 400 px), the principal point where the full frame has it (cx = -23.5,
    cy = 176.5), so the spots lie 190-420 px from it as in the full frame."""
    from slsim.settings import RenderSettings
    from slsim.spec import frame_spec
    spec = frame_spec(REPO / "scenes" / "plane.toml", camera="ms8", sensor=sensor, width_px=400, height_px=352,
                      render=RenderSettings(spp=4, seed=7), optics_overrides=optics_overrides or None)
    camera = replace(spec.camera, hfov_deg=float(np.degrees(2 * np.arctan(200 / 886.81))),
                     principal_offset_px=(-223.0, 1.0))
    # the crop keeps the full frame's focal length, so the field stop keeps its full-frame radius in px
    optics = replace(load_camera_optics(sensor), **optics_overrides)
    return replace(spec, camera=camera, optics=optics)


@pytest.fixture(scope="module")
def preset_frame(tmp_path_factory):
    """The preset with a 3.3x stronger lateral colour (5e-5 / nm: -1.6 px blue, +2.5 px red at 300 px),
    so that its bias stands well above the decoder's own (< 0.1 px)."""
    from slsim.pipeline import make_frame, write_frame
    spec = _crop_spec(lateral_ca_per_nm=5e-5)
    out = tmp_path_factory.mktemp("optics") / "frame"
    write_frame(make_frame(spec), out)
    return spec, out


def test_a_preset_frame_decodes_with_the_predicted_radial_colour_bias(preset_frame):
    from slrecon.decode import decode_frame
    from slrecon.inputs import read_frame
    spec, path = preset_frame
    fd = read_frame(path)
    res = decode_frame(fd, method="fast")
    assert res.metrics.sen_i > 0.9 and res.metrics.pre_i > 0.9
    spots = slsim.load_frame(path).spots
    row = {int(f): k for k, f in enumerate(spots["fibre_id"])}
    truth_u, truth_v = spots["u_px"], spots["v_px"]                    # the geometric (ray-cast) truth
    wavelength = spots["centre_wavelength_nm"]
    K = spec.camera.K
    cx, cy = K[0, 2], K[1, 2]
    m = 1 + 5e-5 * (np.arange(440, 721, 40) - 550.0)                   # the ms8 bands' magnifications
    radial_err, predicted, groups = [], [], []
    for i, fibre in enumerate(res.identification.fibre_id):
        if fibre < 0:
            continue
        fibre = row[int(fibre)]
        du, dv = res.centroids_px[i, 0] - truth_u[fibre], res.centroids_px[i, 1] - truth_v[fibre]
        ru, rv = truth_u[fibre] - cx, truth_v[fibre] - cy
        r = np.hypot(ru, rv)
        if np.hypot(du, dv) > 4:                                       # a misidentified spot: not this test's
            continue
        # prediction: each band moves the spot by (m_c - 1) r; the decoder's centroid weights the bands by
        # their share of the spot's signal in its own input (the labelled pixels' channel sums)
        share = fd.image[res.labels == i + 1].sum(axis=0)
        share = share / share.sum()
        predicted.append(float(share @ (m - 1)) * r)
        radial_err.append((du * ru + dv * rv) / r)
        groups.append("blue" if wavelength[fibre] < 480 else "red" if wavelength[fibre] > 640 else "mid")
        # direction: radial, the tangential part is the decoder's own error (< 0.1 px; 0.3 px with noise)
        assert abs(du * rv - dv * ru) / r < 0.3
    radial_err, predicted, groups = np.array(radial_err), np.array(predicted), np.array(groups)
    for group, sign in (("blue", -1), ("red", +1)):
        sel = groups == group
        assert sel.sum() >= 15
        assert np.all(np.sign(predicted[sel]) == sign)
        # 0.2-3 px (by radius and wavelength within the group), ~1.3 px in the median: well above the
        # decoder's own error
        assert np.all(np.abs(predicted[sel]) > 0.2) and np.median(np.abs(predicted[sel])) > 0.8
        # per spot within 0.25 px (the decoder's noise and its half-height threshold mixing the bands;
        # measured within 0.1 px), and in the median within 0.1 px
        assert np.all(np.abs(radial_err[sel] - predicted[sel]) < 0.25)
        assert abs(np.median(radial_err[sel] - predicted[sel])) < 0.1


def test_the_ideal_optics_leave_a_frame_bit_for_bit_and_out_of_its_record():
    from slsim.pipeline import make_frame
    from slsim.spec import FrameSpec
    plain = _crop_spec(sensor="icx204_endoscope")
    assert plain.optics.is_ideal and "optics" not in plain.to_dict()
    off = replace(plain, optics=OpticsConfig(name="switched_off", f_number=8.0, aberration_sigma_um=5.0))
    assert off.digest == plain.digest                                   # ideal optics: the same record
    a, b = make_frame(plain), make_frame(off)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.image_dn, b.image_dn)
    assert a.record == b.record and "optics" not in a.record
    assert FrameSpec.from_dict(a.record, version=a.record["record_version"]).optics.is_ideal
    on = replace(plain, optics=load_camera_optics("icx204_rigid_endoscope"))
    assert on.to_dict()["optics"]["name"] == "rigid_endoscope"
    assert FrameSpec.from_dict(on.to_dict()).optics == on.optics       # named in the record, read back


def test_the_memory_check_counts_the_optics_copy_and_refuses_a_frame_too_big(monkeypatch):
    """FrameSpec.memory_bytes: the optics stage adds MEMORY_OPTICS_BYTES_PER_PIXEL_CHANNEL per pixel and
    channel (its float32 output); check_memory refuses a frame above 80 % of the machine's memory
    (a machine of 0.9 GB, monkeypatched: 0.72 GB allowed) before anything is allocated, naming the size."""
    from slsim import spec as spec_module
    from slsim.spec import frame_spec

    scene = str(Path(__file__).resolve().parents[2] / "scenes" / "plane.toml")
    plain = frame_spec(scene, camera="ms8", sensor="icx204_endoscope")
    through = frame_spec(scene, camera="ms8", sensor="icx204_rigid_endoscope")
    pixels = 1024 * 768
    assert through.memory_bytes() - plain.memory_bytes() == pytest.approx(
        pixels * 8 * spec_module.MEMORY_OPTICS_BYTES_PER_PIXEL_CHANNEL, rel=1e-12)
    page = 4096
    monkeypatch.setattr(spec_module.os, "sysconf", lambda name: page if name == "SC_PAGE_SIZE" else 0.9e9 / page)
    with pytest.raises(ConfigError, match=r"camera: 1024 x 768 px: this frame needs ~0\.788 GB of memory"):
        through.check_memory()
