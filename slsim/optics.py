"""The rigid endoscope's image-space optics: depth of field, per-band blur, lateral chromatic aberration,
field stop, vignetting.

Applied to the rendered band images (radiance or electron-weighted radiance, (H, W, C) float32)
before the sensor converts them to photo-electrons and adds noise, so the noise stays that of the
blurred, vignetted signal. For band c, with lambda_c its centre wavelength (``band_centres_nm``):

    defocus      depth of field of the equivalent thin lens (pupil magnification 1): the surface point
                 seen at pixel p, at depth z(p) (camera z, mm: the frame's depth truth), spreads over a
                 uniform disc of radius R_c(p) = A |1/z(p) - V_c| px, A = f_px^2 pitch / (2 N) (the
                 entrance pupil's radius D / 2 = f_px pitch / (2 N), mm, times f_px), V_c = 1 / d_f
                 + k_ax (lambda_c - lambda_ax) the vergence imaged sharp in band c (axial colour:
                 d_f the focus distance at lambda_ax). A scatter: each pixel's light leaves along its own
                 disc (occlusion by nearer surfaces neglected), mixed from pixel-coverage disc kernels of
                 fixed radii on their measured variances, so a point's image keeps the variance R^2 / 4
                 of its disc. Light spread past the image's edge is lost
    lateral CA   the band's image magnified about the principal point (cx, cy) by
                 m_c = 1 + k_lat (lambda_c - lambda_ref): out(p) = in(c + (p - c) / m_c) / m_c^2
                 (bilinear, cv2.warpAffine; the 1 / m^2 keeps the band's energy)
    blur         the system PSF, a Gaussian of variance sigma_c^2 = sigma_diff^2 + sigma_aberr^2 (px^2):
                 sigma_diff = 0.21 lambda_c / NA' / pitch, NA' = 1 / (2 N) the image-space numerical
                 aperture of working f-number N (the least-squares Gaussian of the Airy pattern, Zhang,
                 Zerubia & Olivo-Marin, Appl. Opt. 46(10) 1819 (2007), doi:10.1364/AO.46.001819:
                 sigma = 0.21 lambda / NA = 0.42 lambda N); sigma_aberr a modelled aberration/defocus
                 term. Applied as the discrete Gaussian kernel (Lindeberg: e^-t I_n(t), t = sigma^2), whose
                 variance is exactly sigma^2 for every sigma and which sums to 1 (truncated at 6 sigma
                 + 2 px and renormalised)
    field stop   T(r) = 1 inside r_stop - w/2, 0 outside r_stop + w/2, a raised cosine between
                 (r: distance to the principal point, px; w the soft edge's width, px)
    vignetting   relative illumination cos^n(theta), tan(theta) = r / f_px (the chief ray's angle
                 for an undistorted image of focal length f_px); n = 4 is the natural cos^4 law

in that order (the field stop and vignetting multiply the blurred image). ``OpticsConfig()`` is the
ideal camera: every part off, the image returned unchanged (the same array). numpy, scipy, cv2 only.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from functools import lru_cache

import cv2
import numpy as np
from scipy import special

from slio.filters import FilterSet
from slio.validate import ConfigError, check_keys, read_toml
from slsim.camera import CameraConfig, camera_file

__all__ = ["OpticsConfig", "apply_optics", "band_centres_nm", "load_optics", "load_camera_optics", "psf_sigma_px",
           "magnification", "field_stop_transmission", "relative_illumination", "defocus_radius_px",
           "defocus_plane", "defocus_weights", "disc_kernel", "disc_levels", "sharp_vergence_per_mm"]

SWITCHES = ("defocus", "blur", "lateral_ca", "field_stop", "vignetting")
KERNEL_RADIUS_SIGMAS = 6.0  # discrete Gaussian truncated at 6 sigma + 2 px: the lost tail is < 1e-8
#: the defocus fields, in a record only when defocus is on (records from before them stay as they were)
DEFOCUS_FIELDS = ("defocus", "focus_distance_mm", "axial_ca_per_nm", "axial_ca_reference_nm")
#: blur-disc radii the defocus interpolates between, px: 0, then 1 px (a smaller disc about a pixel centre
#: covers hardly more than its pixel) to 2 px every 0.25 px, then 10 % apart. A disc between two of them is
#: their mixture of the same variance: a point's image is within 4 % of its peak of Mitsuba's thin-lens
#: camera's from R = 1.5 px, within 9 % below 1 px (a mix of no blur and the 1 px disc; the PSF's blur
#: dominates there), tests/slsim/test_defocus.py
DISC_FIRST_PX, DISC_STEP_PX, DISC_LINEAR_UP_TO_PX, DISC_RATIO = 1.0, 0.25, 2.0, 1.1
DISC_SUBSAMPLES = 16  # per pixel and axis: the disc kernel's pixel coverage, to ~1e-3 of a pixel's area


@dataclass(frozen=True)
class OpticsConfig:
    """The endoscope's image-space optics; each part switched on by its own flag. Defaults: all off
    (the ideal camera). Presets: the ``[optics]`` table of cameras/*.toml (icx204_rigid_endoscope)."""

    name: str = "ideal"                      # the preset's name, recorded in the frame
    defocus: bool = False                    # depth of field: each surface point's thin-lens blur disc
    focus_distance_mm: float = 100.0         # d_f: the depth (camera z) imaged sharp at axial_ca_reference_nm
    axial_ca_per_nm: float = 0.0             # k_ax: change of the sharp vergence 1 / d_f per nm, 1/mm per nm
    axial_ca_reference_nm: float = 550.0     # lambda_ax: the wavelength in focus at focus_distance_mm
    blur: bool = False                       # optical PSF per band (diffraction + aberration)
    f_number: float = 5.6                    # working (image-space) f-number, for diffraction
    aberration_sigma_um: float = 0.0         # aberration/defocus Gaussian sigma on the sensor, um
    lateral_ca: bool = False                 # per-band magnification about the principal point
    lateral_ca_per_nm: float = 0.0           # k_lat: relative magnification change per nm
    lateral_ca_reference_nm: float = 550.0   # lambda_ref: the wavelength imaged at magnification 1
    field_stop: bool = False                 # circular image field
    field_stop_radius_px: float = 1e9        # radius of the field stop's image (50 % transmission), px
    field_stop_edge_px: float = 0.0          # width of its soft (raised-cosine) edge, px
    vignetting: bool = False                 # relative illumination cos^n of the chief ray angle
    vignetting_exponent: float = 4.0         # n (4: the natural cos^4 law)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "bool":
                if not isinstance(value, bool):
                    raise ConfigError(f"optics.{f.name}: expected true or false, got {value!r}")
            elif f.type == "str":
                if not (isinstance(value, str) and value.strip()):
                    raise ConfigError(f"optics.{f.name}: expected a non-empty string, got {value!r}")
            else:
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise ConfigError(f"optics.{f.name}: expected a finite number, got {value!r}")
                object.__setattr__(self, f.name, float(value))
        for name, ok, expected in (("f_number", self.f_number >= 0.5, "a number >= 0.5"),
                                   ("focus_distance_mm", self.focus_distance_mm > 0, "a distance > 0 mm"),
                                   ("axial_ca_per_nm", abs(self.axial_ca_per_nm) < 1e-3,
                                    "a number with |k| < 1e-3 per mm per nm"),
                                   ("axial_ca_reference_nm", 300 <= self.axial_ca_reference_nm <= 1100,
                                    "a wavelength in [300, 1100] nm"),
                                   ("aberration_sigma_um", self.aberration_sigma_um >= 0, "a number >= 0"),
                                   ("lateral_ca_per_nm", abs(self.lateral_ca_per_nm) < 1e-3,
                                    "a number with |k| < 1e-3 per nm"),
                                   ("lateral_ca_reference_nm", 300 <= self.lateral_ca_reference_nm <= 1100,
                                    "a wavelength in [300, 1100] nm"),
                                   ("field_stop_radius_px", self.field_stop_radius_px > 0, "a number > 0"),
                                   ("field_stop_edge_px", 0 <= self.field_stop_edge_px <= 2 * self.field_stop_radius_px,
                                    "a number in [0, 2 field_stop_radius_px]"),
                                   ("vignetting_exponent", 0 <= self.vignetting_exponent <= 8, "a number in [0, 8]")):
            if not ok:
                raise ConfigError(f"optics.{name}: expected {expected}, got {getattr(self, name)!r}")

    @property
    def is_ideal(self) -> bool:
        """True when every part is off: ``apply_optics`` returns its input."""
        return not any(getattr(self, s) for s in SWITCHES)

    def to_dict(self) -> dict:
        """The fields, the defocus ones (``DEFOCUS_FIELDS``) only when defocus is on."""
        d = asdict(self)
        return d if self.defocus else {k: v for k, v in d.items() if k not in DEFOCUS_FIELDS}


def load_camera_optics(spec: str, *, width_px: int | None = None) -> OpticsConfig:
    """The optics of a camera file (a name in cameras/ or a .toml path): its ``[optics]`` table, checked
    against its ``[sensor]`` f_number and its ``[geometry]`` (cos^4 vignetting in one of the two only);
    a file without one has the ideal optics. ``width_px``: the image width when it overrides the file's
    (the field of view stays): the field stop's radius and edge, in pixels of the file's width, scale
    with it. The blur and the lateral colour do not (sigma in um of the sensor's pixel pitch; the
    magnification about the centre)."""
    path = camera_file(spec)
    data = read_toml(path, what="camera file")
    if "optics" not in data:
        return OpticsConfig()
    sensor, geometry = data.get("sensor"), data.get("geometry")
    f_number = sensor.get("f_number") if isinstance(sensor, dict) else None
    optics = load_optics(str(path), data["optics"], f_number=f_number)
    geometry = geometry if isinstance(geometry, dict) else {}
    if optics.vignetting and geometry.get("vignetting_cos4", CameraConfig.vignetting_cos4) is True:
        raise ConfigError(f"{path}: optics.vignetting: the geometry's vignetting_cos4 is on too (the fall-off would "
                          f"be applied twice): set geometry.vignetting_cos4 = false")
    native = geometry.get("width_px", CameraConfig.width_px)
    if width_px is not None and isinstance(native, int) and native > 0 and width_px != native:
        scale = width_px / native
        optics = replace(optics, field_stop_radius_px=optics.field_stop_radius_px * scale,
                         field_stop_edge_px=optics.field_stop_edge_px * scale)
    return optics


def load_optics(path: str, table: dict, *, f_number: float | None = None) -> OpticsConfig:
    """An ``[optics]`` table (of the file ``path``) -> OpticsConfig (fields left out keep their defaults).

    ``f_number``: the file's [sensor] f_number, which the optics' must equal (one lens, one
    f-number for radiometry and diffraction); ConfigError naming the file and field otherwise.
    """
    check_keys(table, source=path, section="optics", required=(), optional=[f.name for f in fields(OpticsConfig)])
    try:
        optics = OpticsConfig(**table)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    if f_number is not None and optics.blur and optics.f_number != f_number:
        raise ConfigError(f"{path}: optics.f_number: expected the sensor's f_number {f_number}, got {optics.f_number}")
    return optics


def band_centres_nm(filter_set: FilterSet) -> np.ndarray:
    """(C,) float64: each channel's response-weighted mean wavelength, nm (a symmetric band's centre_nm)."""
    t = np.asarray(filter_set.transmission, dtype=np.float64)
    wl = np.asarray(filter_set.wavelength_nm, dtype=np.float64)
    return np.trapezoid(t * wl, wl, axis=1) / np.trapezoid(t, wl, axis=1)


def psf_sigma_px(optics: OpticsConfig, wavelength_nm: np.ndarray, pixel_pitch_um: float) -> np.ndarray:
    """(C,) Gaussian PSF sigma, px: sqrt(sigma_diff^2 + sigma_aberr^2), sigma_diff = 0.42 lambda N / pitch
    (0.21 lambda / NA', NA' = 1 / (2 N)); 0 where blur is off."""
    wl_um = np.asarray(wavelength_nm, dtype=np.float64) * 1e-3
    if not optics.blur:
        return np.zeros_like(wl_um)
    diffraction_um = 0.21 * wl_um * 2.0 * optics.f_number
    return np.hypot(diffraction_um, optics.aberration_sigma_um) / pixel_pitch_um


def magnification(optics: OpticsConfig, wavelength_nm: np.ndarray) -> np.ndarray:
    """(C,) lateral magnification of each band relative to lambda_ref: 1 + k_lat (lambda - lambda_ref)."""
    wl = np.asarray(wavelength_nm, dtype=np.float64)
    if not optics.lateral_ca:
        return np.ones_like(wl)
    return 1.0 + optics.lateral_ca_per_nm * (wl - optics.lateral_ca_reference_nm)


def field_stop_transmission(optics: OpticsConfig, radius_px: np.ndarray) -> np.ndarray:
    """Field stop transmission at distance ``radius_px`` from the principal point (1 where off)."""
    r = np.asarray(radius_px, dtype=np.float64)
    if not optics.field_stop:
        return np.ones_like(r)
    r0, w = optics.field_stop_radius_px, optics.field_stop_edge_px
    if w == 0:
        return (r <= r0).astype(np.float64)
    x = np.clip((r - (r0 - w / 2)) / w, 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * x))


def relative_illumination(optics: OpticsConfig, radius_px: np.ndarray, focal_px: float) -> np.ndarray:
    """cos^n(atan(r / f_px)) = (1 + (r / f_px)^2)^(-n / 2) at distance ``radius_px`` (1 where off)."""
    r = np.asarray(radius_px, dtype=np.float64)
    if not optics.vignetting:
        return np.ones_like(r)
    return (1.0 + (r / focal_px) ** 2) ** (-optics.vignetting_exponent / 2)


def defocus_radius_px(optics: OpticsConfig, depth_mm: np.ndarray, wavelength_nm: float, focal_px: float,
                      pixel_pitch_um: float) -> np.ndarray:
    """Blur-disc radius, px, of surface points at camera depth ``depth_mm`` (any shape; NaN: no surface,
    radius 0) in a band at ``wavelength_nm``: A |1/z - V| (module docstring); 0 everywhere where defocus is off."""
    z = np.asarray(depth_mm, dtype=np.float64)
    if not optics.defocus:
        return np.zeros_like(z)
    pupil_times_focal_px_mm = focal_px ** 2 * pixel_pitch_um * 1e-3 / (2 * optics.f_number)
    radius = pupil_times_focal_px_mm * np.abs(1 / z - float(sharp_vergence_per_mm(optics, wavelength_nm)))
    return np.where(np.isfinite(radius), radius, 0.0)


def sharp_vergence_per_mm(optics: OpticsConfig, wavelength_nm) -> np.ndarray:
    """V = 1 / d_f + k_ax (lambda - lambda_ax), 1/mm: the vergence imaged sharp at each wavelength (axial colour)."""
    wl = np.asarray(wavelength_nm, dtype=np.float64)
    return 1 / optics.focus_distance_mm + optics.axial_ca_per_nm * (wl - optics.axial_ca_reference_nm)


def disc_levels(max_radius_px: float) -> tuple[np.ndarray, np.ndarray]:
    """The blur discs the defocus interpolates between: ((K,) radii, px, (K,) the variance per axis each
    adds to a pixel image, px^2), from the no-blur level (radius 0, variance 0) up to the first disc whose
    continuous variance r^2 / 4 reaches that of ``max_radius_px``. The variance of each ``disc_kernel``
    is measured: its pixel coverage (the disc convolved with the pixel) adds ~1/12 px^2 to r^2 / 4."""
    radii = [0.0]
    radius = DISC_FIRST_PX
    while radii[-1] < max_radius_px:
        radii.append(radius)
        radius = radius + DISC_STEP_PX if radius < DISC_LINEAR_UP_TO_PX else radius * DISC_RATIO
    variances = [0.0] + [_disc_variance_px2(r) for r in radii[1:]]
    return np.array(radii), np.array(variances)


def _disc_variance_px2(radius_px: float) -> float:
    """The variance per axis of ``disc_kernel(radius_px)``, px^2."""
    kernel = disc_kernel(radius_px).astype(np.float64)
    x = np.arange(kernel.shape[0]) - kernel.shape[0] // 2
    return float((kernel.sum(axis=0) * x ** 2).sum())


@lru_cache(maxsize=64)
def disc_kernel(radius_px: float) -> np.ndarray:
    """(2 n + 1, 2 n + 1) float32 uniform disc of ``radius_px`` (> 0) about the centre pixel's centre: each
    pixel's covered fraction (``DISC_SUBSAMPLES``^2 points per pixel), normalised to sum 1. Read-only."""
    half = int(math.ceil(radius_px + 0.5))
    offsets = (np.arange(DISC_SUBSAMPLES) + 0.5) / DISC_SUBSAMPLES - 0.5
    x = (np.arange(-half, half + 1)[:, None] + offsets[None, :]).ravel()  # subsample positions along one axis
    inside = (x[:, None] ** 2 + x[None, :] ** 2 <= radius_px ** 2).astype(np.float64)
    n = 2 * half + 1
    cover = inside.reshape(n, DISC_SUBSAMPLES, n, DISC_SUBSAMPLES).sum(axis=(1, 3))
    kernel = (cover / cover.sum()).astype(np.float32)
    kernel.setflags(write=False)
    return kernel


@dataclass(frozen=True, eq=False)
class DiscWeights:
    """One level of a defocus: its disc's radius, px, and its weight at each pixel of the region
    ``rows`` x ``cols`` (slices of the image) that holds every non-zero weight and the disc's reach."""

    radius_px: float
    rows: slice
    cols: slice
    weight: np.ndarray  # (len(rows), len(cols)) float32


def defocus_weights(radius_px: np.ndarray) -> list[DiscWeights]:
    """The levels of ``disc_levels`` a blur-disc radius map (H, W), px, mixes: level k's weight is the hat
    function about its variance v_k evaluated at R^2 / 4, so the weights sum to 1 at each pixel and a
    point's image gets the variance R^2 / 4 of its disc. Levels no pixel uses are left out."""
    h, w = radius_px.shape
    radii, variances = disc_levels(float(radius_px.max()))
    if len(radii) == 1:  # everything in focus
        return [DiscWeights(0.0, slice(0, h), slice(0, w), np.ones((h, w), dtype=np.float32))]
    target = (radius_px.astype(np.float64) ** 2 / 4).ravel()
    upper = np.clip(np.searchsorted(variances, target), 1, len(radii) - 1)  # target in [v[upper-1], v[upper]]
    fraction = np.clip((target - variances[upper - 1]) / (variances[upper] - variances[upper - 1]), 0, 1)
    fraction = fraction.astype(np.float32)
    if len(radii) == 2:  # every pixel between no blur and the first disc (sub-pixel defocus): two full maps
        weight = fraction.reshape(h, w)
        return [DiscWeights(0.0, slice(0, h), slice(0, w), 1 - weight),
                DiscWeights(float(radii[1]), slice(0, h), slice(0, w), weight)]
    order = np.argsort(upper, kind="stable")  # the pixels of each level's upper hat side, contiguous
    starts = np.searchsorted(upper[order], np.arange(len(radii) + 1))
    levels = []
    for k, radius in enumerate(radii):
        rising = order[starts[k]:starts[k + 1]]        # v[k-1] <= target <= v[k]: weight fraction
        falling = order[starts[k + 1]:starts[k + 2]] if k + 1 < len(radii) else order[:0]  # 1 - fraction
        pixels = np.concatenate([rising, falling])
        if pixels.size == 0:
            continue
        pad = disc_kernel(float(radius)).shape[0] // 2 if k > 0 else 0
        rows, cols = np.divmod(pixels, w)
        r = slice(max(int(rows.min()) - pad, 0), min(int(rows.max()) + pad + 1, h))
        c = slice(max(int(cols.min()) - pad, 0), min(int(cols.max()) + pad + 1, w))
        weight = np.zeros((r.stop - r.start, c.stop - c.start), dtype=np.float32)
        weight[rows - r.start, cols - c.start] = np.concatenate([fraction[rising], 1 - fraction[falling]])
        levels.append(DiscWeights(float(radius), r, c, weight))
    return levels


def defocus_plane(plane: np.ndarray, levels: list[DiscWeights]) -> np.ndarray:
    """(H, W) float32 band image -> the same with each pixel's light spread over its blur disc: the sum
    over the ``defocus_weights`` levels of disc_k * (w_k plane), each on its region (0 outside it)."""
    if len(levels) == 1 and levels[0].radius_px == 0:
        return plane
    out = np.zeros_like(plane)
    for level in levels:
        source = level.weight * plane[level.rows, level.cols]
        if level.radius_px > 0:
            source = cv2.filter2D(source, cv2.CV_32F, disc_kernel(level.radius_px), borderType=cv2.BORDER_CONSTANT)
        out[level.rows, level.cols] += source
    return out


def discrete_gaussian_kernel(sigma_px: float) -> np.ndarray:
    """(2 R + 1,) float64 discrete Gaussian e^-t I_n(t), t = sigma^2, truncated and renormalised to sum 1."""
    t = sigma_px ** 2
    radius = int(math.ceil(KERNEL_RADIUS_SIGMAS * sigma_px)) + 2
    kernel = special.ive(np.arange(-radius, radius + 1), t)  # ive = e^-t I_n(t) for t >= 0
    return kernel / kernel.sum()


def apply_optics(image: np.ndarray, optics: OpticsConfig, *, band_wavelength_nm: np.ndarray,
                 principal_point_px: tuple[float, float], focal_px: float, pixel_pitch_um: float,
                 depth_mm: np.ndarray | None = None) -> np.ndarray:
    """(H, W, C) float32 band images -> (H, W, C) float32 through the endoscope (module docstring).

    ``band_wavelength_nm``: (C,) each band's centre (``band_centres_nm``). ``principal_point_px``:
    (cx, cy), the centre of magnification, field stop and vignetting. ``focal_px``: the focal length,
    px (vignetting, defocus). ``depth_mm``: the camera depth of the surface seen at each pixel, (H, W)
    for every band or (C, H, W) one per band (NaN: none), needed for defocus. An ideal ``optics`` returns
    ``image`` itself; otherwise a new array (the input is not changed). Borders: the blur reflects the
    image at its edges (cv2 BORDER_REFLECT_101), the magnification fills with 0 where it samples outside.
    """
    if optics.is_ideal:
        return image
    image = np.asarray(image, dtype=np.float32)
    if image.ndim != 3 or image.shape[2] != len(band_wavelength_nm):
        raise ValueError(f"image: expected (H, W, {len(band_wavelength_nm)}), got {image.shape}")
    h, w, c = image.shape
    if optics.defocus:
        depth_mm = np.asarray(depth_mm if depth_mm is not None else np.empty(0))
        if depth_mm.shape not in ((h, w), (c, h, w)):
            raise ValueError(f"depth_mm: defocus needs the depth of each pixel, (H, W) = {(h, w)} or "
                             f"(C, H, W) = {(c, h, w)}, got {depth_mm.shape}")
    cx, cy = principal_point_px
    if not (optics.defocus or optics.blur or optics.lateral_ca):  # the field stop and vignetting only
        return image * _field_factor(optics, (h, w), (float(cx), float(cy)), float(focal_px))[..., None]
    out = np.empty_like(image)
    mags = magnification(optics, band_wavelength_nm)
    sigmas = psf_sigma_px(optics, band_wavelength_nm, pixel_pitch_um)
    sharp_vergence, weights = sharp_vergence_per_mm(optics, band_wavelength_nm), {}
    for band in range(c):
        plane = np.ascontiguousarray(image[..., band])
        if optics.defocus:
            key = (0 if depth_mm.ndim == 2 else band, float(sharp_vergence[band]))
            if key not in weights:  # bands of one depth map and focus share their weights
                depth = depth_mm if depth_mm.ndim == 2 else depth_mm[band]
                weights[key] = defocus_weights(defocus_radius_px(optics, depth, float(band_wavelength_nm[band]),
                                                                 focal_px, pixel_pitch_um))
            plane = defocus_plane(plane, weights[key])
        m = float(mags[band])
        if m != 1.0:  # out(p) = in(c + (p - c) / m) / m^2: the inverse map, sampled bilinearly
            inverse = np.array([[1 / m, 0.0, cx * (1 - 1 / m)], [0.0, 1 / m, cy * (1 - 1 / m)]])
            plane = cv2.warpAffine(plane, inverse, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
            plane *= np.float32(1 / (m * m))
        if sigmas[band] > 0:
            k = discrete_gaussian_kernel(float(sigmas[band])).astype(np.float32)
            plane = cv2.sepFilter2D(plane, cv2.CV_32F, k, k, borderType=cv2.BORDER_REFLECT_101)
        out[..., band] = plane
    if optics.field_stop or optics.vignetting:
        out *= _field_factor(optics, (h, w), (float(cx), float(cy)), float(focal_px))[..., None]
    return out


@lru_cache(maxsize=4)
def _field_factor(optics: OpticsConfig, shape_hw: tuple[int, int], principal_point_px: tuple[float, float],
                  focal_px: float) -> np.ndarray:
    """(H, W) float32, read-only: field stop transmission x relative illumination at each pixel centre (cached)."""
    v, u = np.mgrid[0:shape_hw[0], 0:shape_hw[1]]
    r = np.hypot(u - principal_point_px[0], v - principal_point_px[1])
    factor = (field_stop_transmission(optics, r) * relative_illumination(optics, r, focal_px)).astype(np.float32)
    factor.setflags(write=False)
    return factor
