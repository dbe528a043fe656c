"""The camera sensor after EMVA 1288: photo-electron rates -> raw digital numbers (DN).

The chain, for pixel p, channel c and exposure t (s):

    electron_filter_set   channel response x QE(lambda) x lambda / (h c): the renderer then
                          integrates photo-electron rates, e- s^-1 mm^-2 sr^-1, instead of radiance
    electron_rate         camera equation, pi L T / (4 N^2) x pixel area x vignetting -> e-/s per pixel
    expose                mean e- = rate (1 + PRNU_p) t + (D + DSNU_p) t;
                          e- = Poisson(mean) + N(0, sigma_d^2), clipped at the full well;
                          DN = round(K e- + black level) (half up), clipped to the ADC's range
    auto_exposure         the longest exposure that keeps every pixel (or each band) below saturation

Fixed-pattern noise (PRNU, DSNU) belongs to one physical sensor (``fpn_seed``) and is shared by all
channels, since one sensor takes every band; temporal noise comes from each exposure's ``seed``.
Named cameras live in ``cameras/NAME.toml``; this module reads their ``[sensor]`` table.
No Mitsuba here: numpy (and scipy.special) only. The bench method that measures K, sigma_d and D
back from frames is slsim.photon_transfer.

One concept: the sensor model (its configuration, the radiometry to electrons, the noise draws,
which are most of the code because they are made exact and fast, the ADC and auto-exposure).
"""
from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields, replace
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Callable, TypeVar

import numpy as np
from scipy import special

from slio.errors import InputError
from slio.filters import FilterSet
from slio.validate import ConfigError, as_float, as_int, check_keys
from slsim import spectra
from slsim.grid import WAVELENGTH_GRID_NM, on_grid, resample

if TYPE_CHECKING:
    from slsim.camera import CameraConfig
from slsim.camera import read_camera_table

PLANCK_J_S = 6.62607015e-34          # exact (SI 2019)
LIGHT_SPEED_M_S = 299_792_458.0      # exact
BIT_DEPTHS = (8, 10, 12, 14, 16)
POISSON_MAX_MEAN_E = 30.0            # shot noise is Poisson below this mean (e-), Gaussian (var = mean) above
TINY_MEAN_E = 0.01                   # Poisson below: by thinning (one proposal per ~100 draws)
INVERSION_MAX_MEAN_E = 3.0           # Poisson below: by CDF inversion; above, by Generator.poisson
SPARSE_MAX_FRACTION = 0.25           # a block with at most this fraction of pixels not surely below
                                     # TINY_MEAN_E: only those that got electrons are drawn (``_expose_block``;
                                     # sparse and full draws cost the same at ~0.25, 5-30 e- pixels lit)
BLOCK_ELEMENTS = 1 << 20             # per noise block (whole rows): one random stream each; big enough
                                     # that numpy calls outlast the GIL hand-over, so threads scale, and
                                     # that the ~100 numpy calls of a sparse block cost little
THREADS = min(8, os.cpu_count() or 1)  # numpy releases the GIL, so blocks run in parallel
PEAK_BLOCK_ELEMENTS = 1 << 16        # per auto-exposure block: small, so that few are read twice
_T = TypeVar("_T")


@dataclass(frozen=True)
class SensorConfig:
    """Radiometry and noise of the camera (EMVA 1288 linear model). Defaults: cameras/icx204_endoscope.toml.

    Every value but the QE file name is a modelled assumption for a 2012-era interline CCD (see the
    TOML's provenance). Types are checked and ints become floats where a float is expected.
    """

    name: str = "icx204_endoscope"                     # the named camera (cameras/NAME.toml)
    quantum_efficiency: str = "qe_icx204_modelled.csv"  # QE(lambda) file in spectra/, e- per photon
    full_well_e: float = 12000.0        # saturation capacity of a pixel, e-
    read_noise_e: float = 12.0          # temporal dark noise, e- rms
    dark_current_e_per_s: float = 25.0  # mean dark current, e-/s
    dsnu_e_per_s: float = 8.0           # std of the per-pixel dark current (DSNU), e-/s
    prnu: float = 0.01                  # std of the per-pixel gain (PRNU), fraction
    system_gain_dn_per_e: float = 0.32  # K, DN per electron
    bit_depth: int = 12                 # ADC resolution, bits
    black_level_dn: float = 64.0        # offset added before the ADC, DN
    f_number: float = 5.6               # working f-number of endoscope + coupler
    optics_transmission: float = 0.4    # transmission of endoscope + coupler, fraction
    exposure_max_s: float = 0.033       # (paper) 30 fps: the longest exposure per frame
    fpn_seed: int = 204                 # which physical sensor: seeds the PRNU and DSNU patterns

    def __post_init__(self) -> None:
        def check(field: str, ok: bool, expected: str) -> None:
            if not ok:
                raise ConfigError(f"sensor.{field}: expected {expected}, got {getattr(self, field)!r}")

        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "str":
                check(f.name, isinstance(value, str) and value.strip() != "", "a non-empty string")
            elif f.type == "int":
                check(f.name, isinstance(value, int) and not isinstance(value, bool), "an integer")
            else:
                number = isinstance(value, (int, float)) and not isinstance(value, bool)
                check(f.name, number and math.isfinite(value), "a finite number")
                object.__setattr__(self, f.name, float(value))
        check("quantum_efficiency", self.quantum_efficiency.endswith(".csv")
              and (spectra.SPECTRA_DIR / self.quantum_efficiency).is_file(),
              f"a .csv file in {spectra.SPECTRA_DIR} (columns wavelength_nm,qe)")
        check("full_well_e", self.full_well_e > 0, "a number > 0")
        check("read_noise_e", self.read_noise_e >= 0, "a number >= 0")
        check("dark_current_e_per_s", self.dark_current_e_per_s >= 0, "a number >= 0")
        check("dsnu_e_per_s", self.dsnu_e_per_s >= 0 and (self.dsnu_e_per_s == 0 or self.dark_current_e_per_s > 0),
              "a number >= 0, and 0 when dark_current_e_per_s is 0")
        check("prnu", 0 <= self.prnu <= 0.1, "a fraction in [0, 0.1]")
        check("system_gain_dn_per_e", self.system_gain_dn_per_e > 0, "a number > 0")
        check("bit_depth", self.bit_depth in BIT_DEPTHS, f"one of {', '.join(map(str, BIT_DEPTHS))}")
        check("black_level_dn", 0 <= self.black_level_dn < self.dn_max, f"a number in [0, {self.dn_max})")
        check("f_number", self.f_number >= 0.5, "a number >= 0.5")
        check("optics_transmission", 0 < self.optics_transmission <= 1, "a number in (0, 1]")
        check("exposure_max_s", self.exposure_max_s > 0, "a number > 0")
        check("fpn_seed", self.fpn_seed >= 0, "an integer >= 0")

    @property
    def dn_max(self) -> int:
        """Largest raw value the ADC can write, 2^bit_depth - 1."""
        return 2 ** self.bit_depth - 1

    @property
    def saturation_dn(self) -> float:
        """Raw value of a saturated pixel: the full well's or the ADC's, whichever comes first."""
        full_well_dn = np.rint(self.system_gain_dn_per_e * self.full_well_e + self.black_level_dn)
        return min(float(self.dn_max), float(full_well_dn))

    @property
    def saturation_e(self) -> float:
        """Electrons at which the output saturates: the full well or the ADC's range, whichever is fewer."""
        return min(self.full_well_e, (self.dn_max - self.black_level_dn) / self.system_gain_dn_per_e)


def load_sensor(spec: str | Path) -> SensorConfig:
    """A camera name in cameras/ (e.g. "icx204_endoscope") or a path to a .toml -> its ``[sensor]`` table.

    Every field of SensorConfig is required; a missing, unknown (misspelt) or bad field raises a
    ConfigError naming the file and the field. Other tables of the file are not read here.
    """
    path, table = read_camera_table(str(spec), "sensor")
    source = str(path)
    check_keys(table, source=source, section="sensor", required=[f.name for f in fields(SensorConfig)])
    convert = {"float": as_float, "int": as_int}
    values = {f.name: convert[f.type](table[f.name], source=source, field=f"sensor.{f.name}")
              if f.type in convert else table[f.name] for f in fields(SensorConfig)}
    try:
        sensor = SensorConfig(**values)
        quantum_efficiency(sensor)  # a QE file that cannot be read is this field's error
    except InputError as exc:
        field = "" if str(exc).startswith("sensor.") else "sensor.quantum_efficiency: "
        raise ConfigError(f"{source}: {field}{exc}") from None
    return sensor


@lru_cache(maxsize=8)
def quantum_efficiency(sensor: SensorConfig) -> np.ndarray:
    """(L,) float64 QE on WAVELENGTH_GRID_NM, electrons per incident photon (linear between table rows);
    read-only, read once per sensor."""
    table = spectra.load_table(sensor.quantum_efficiency, ("wavelength_nm", "qe"))
    qe = resample(table.wavelength_nm, table.column("qe"))
    if np.any(qe < 0) or np.any(qe > 1):
        raise ConfigError(f"{spectra.SPECTRA_DIR / sensor.quantum_efficiency}: qe: expected electrons per photon in "
                          f"[0, 1], got {qe.min()}..{qe.max()}")
    qe.flags.writeable = False
    return qe


def electron_filter_set(filter_set: FilterSet, sensor: SensorConfig) -> FilterSet:
    """The channel responses times QE(lambda) lambda / (h c): transmission in e- per J.

    Rendering with it integrates photo-electron rates (e- s^-1 mm^-2 sr^-1) instead of radiance
    (W mm^-2 sr^-1). Same channel names; spec e.g. "ms8+qe:icx204_endoscope". A set of camera
    sensitivities (``kind == "sensitivity"``, e.g. "rgb") already contains the silicon's spectral
    QE, so it is scaled by the sensor's peak QE only.
    """
    filter_set = on_grid(filter_set)
    photon_energy_j = PLANCK_J_S * LIGHT_SPEED_M_S / (WAVELENGTH_GRID_NM * 1e-9)
    qe = quantum_efficiency(sensor)
    factor = (qe.max() if filter_set.kind == "sensitivity" else qe) / photon_energy_j
    return replace(filter_set, spec=f"{filter_set.spec}+qe:{sensor.name}", transmission=filter_set.transmission * factor)


def electron_rate(image: np.ndarray, camera: CameraConfig, sensor: SensorConfig) -> np.ndarray:
    """(H, W, C) or (H, W) image rendered with the electron filter set -> mean e-/s per pixel, float32.

    Camera equation for a distant object: irradiance E = pi L T / (4 N^2) (L in e- s^-1 mm^-2 sr^-1,
    T = optics_transmission, N = f_number), times the pixel area (mm^2) and the relative
    illumination ``camera.relative_illumination()`` (vignetting, (H, W)).
    """
    image = np.asarray(image, dtype=np.float32)
    if image.ndim not in (2, 3) or image.shape[:2] != (camera.height_px, camera.width_px):
        raise ValueError(f"image: expected shape ({camera.height_px}, {camera.width_px}[, C]), got {image.shape}")
    factor = _rate_factor(camera, sensor, image.shape[2:])
    rate = np.empty(image.shape, dtype=np.float32)
    rows = _row_blocks(image.shape)
    _each_block(len(rows), lambda i, _: np.multiply(image[rows[i]], factor[rows[i]], out=rate[rows[i]]))
    return rate


@lru_cache(maxsize=2)
def _rate_factor(camera: CameraConfig, sensor: SensorConfig, channels: tuple[int, ...]) -> np.ndarray:
    """(H, W, *channels) float32, read-only: etendue (mm^2 sr) x relative illumination, as ``electron_rate`` uses it.

    Repeated over the channels once (cached), so that a frame's product has no broadcast, 2x faster.
    """
    pixel_area_mm2 = (camera.pixel_pitch_um * 1e-3) ** 2
    etendue_mm2_sr = np.pi * sensor.optics_transmission / (4 * sensor.f_number ** 2) * pixel_area_mm2
    factor = np.asarray(camera.relative_illumination(), dtype=np.float32) * np.float32(etendue_mm2_sr)
    factor = np.ascontiguousarray(np.broadcast_to(factor.reshape(factor.shape + (1,) * len(channels)),
                                                  factor.shape + channels))
    factor.setflags(write=False)
    return factor


@lru_cache(maxsize=4)
def fixed_patterns(sensor: SensorConfig, shape_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The sensor's fixed-pattern noise: (prnu_map (H, W), dsnu_map_e_per_s (H, W)), float32, read-only.

    Pixel gain = 1 + prnu_map, prnu_map ~ N(0, prnu). Pixel dark current = dark_current + dsnu_map,
    drawn from a gamma distribution with that mean and std dsnu_e_per_s (non-negative and skewed
    to hot pixels, like real dark current), so dsnu_map has mean 0. Seeded by ``fpn_seed`` only:
    the same sensor and shape give the same pattern (cached).
    """
    rng = np.random.default_rng(sensor.fpn_seed)
    shape = tuple(int(n) for n in shape_hw)
    prnu_map = (sensor.prnu * rng.standard_normal(shape)).astype(np.float32)
    mean, std = sensor.dark_current_e_per_s, sensor.dsnu_e_per_s
    dsnu_map = (rng.gamma((mean / std) ** 2, std ** 2 / mean, shape) - mean if std > 0
                else np.zeros(shape)).astype(np.float32)
    for a in (prnu_map, dsnu_map):
        a.setflags(write=False)
    return prnu_map, dsnu_map


def expose(rate_e_per_s: np.ndarray, sensor: SensorConfig, exposure_s: float | np.ndarray, *,
           seed: int) -> np.ndarray:
    """Mean photo-electron rates (H, W) or (H, W, C), e-/s, >= 0 -> raw frame, uint16 DN, same shape.

    ``exposure_s``: one exposure, or (C,) exposures, one per channel (a filter wheel's bands).

    Signal and dark electrons, mean = rate (1 + prnu_map) t + (dark_current + dsnu_map) t, get shot
    noise: exact Poisson where the mean is below POISSON_MAX_MEAN_E (30 e-; see ``_poisson_counts``),
    Gaussian with variance = mean above (the Poisson skewness is <= 0.18 there). Read noise
    N(0, read_noise_e) is added, the sum clipped at the full well, and DN = K e + black level rounded
    (half up) and clipped to [0, 2^bit_depth - 1]. Temporal noise comes from ``seed``, one independent
    random stream per block of rows (~BLOCK_ELEMENTS values), so a frame depends on the seed and shape
    alone (not on THREADS); frames of different seeds are independent. Pixels without electrons (an
    SL frame's dark background) cost a table look-up each (``_expose_block``).
    """
    rate = np.ascontiguousarray(rate_e_per_s, dtype=np.float32)
    if rate.ndim not in (2, 3):
        raise ValueError(f"rate_e_per_s: expected shape (H, W) or (H, W, C), got {rate.shape}")
    t = np.asarray(exposure_s, dtype=np.float32)
    if not np.all(t > 0) or t.ndim > 1 or (t.ndim == 1 and (rate.ndim != 3 or len(t) != rate.shape[2])):
        raise ValueError(f"exposure_s: expected a number > 0 or one per channel, got {exposure_s}")
    prnu_map, dsnu_map = fixed_patterns(sensor, rate.shape[:2])
    gain, dark = 1 + prnu_map, np.float32(sensor.dark_current_e_per_s) + dsnu_map  # (H, W): 1, e-/s
    if rate.ndim == 3:
        gain, dark = gain[..., None], dark[..., None]
    t_row = np.tile(np.broadcast_to(t, rate.shape[2:]), rate.shape[1])  # (W [C],) s: one per row element
    out = np.empty(rate.shape, dtype=np.uint16)
    rows = _row_blocks(rate.shape)
    streams = np.random.SeedSequence(seed).spawn(len(rows))

    def block(i: int, scratch: _Scratch) -> None:
        r = rows[i]
        _expose_block(rate[r], gain[r], dark[r], t_row, sensor, np.random.default_rng(streams[i]), out[r], scratch)

    _each_block(len(rows), block)
    return out


def _row_blocks(shape: tuple[int, ...], elements: int = BLOCK_ELEMENTS) -> list[slice]:
    """Row slices of an (H, ...) array of ``shape``, ~``elements`` values each (whole rows)."""
    block_rows = max(1, elements // max(1, math.prod(shape[1:])))
    return [slice(r, r + block_rows) for r in range(0, shape[0], block_rows)]


def _each_block(n_blocks: int, work: Callable[[int, _Scratch], _T]) -> list[_T]:
    """[work(i, scratch) for i in range(n_blocks)] on min(THREADS, n_blocks) threads, each with its own scratch.

    A thread takes the next block when done with one, so one slowed by other jobs on the machine takes
    fewer. Scratches are kept between calls (up to THREADS of them, in ``_IDLE_SCRATCH``; ~40 MB each
    once a frame was drawn in full): fresh work arrays would cost page faults on every frame.
    """
    results: list = [None] * n_blocks
    todo = iter(range(n_blocks))  # shared: next() on it is atomic, so each block goes to one thread
    workers = max(1, min(THREADS, n_blocks))

    def run(_: int) -> None:
        try:
            scratch = _IDLE_SCRATCH.pop()                     # atomic: each scratch to one thread
        except IndexError:
            scratch = _Scratch()
        for i in todo:
            results[i] = work(i, scratch)
        if len(_IDLE_SCRATCH) < THREADS:
            _IDLE_SCRATCH.append(scratch)

    with ThreadPoolExecutor(max_workers=workers) as pool:
        list(pool.map(run, range(workers)))
    return results


class _Scratch:
    """One thread's work arrays, reused block after block and call after call: fresh ones cost page faults."""

    def __init__(self) -> None:
        self._arrays: dict[str, np.ndarray] = {}

    def __call__(self, name: str, shape: tuple[int, ...], dtype: type = np.float32) -> np.ndarray:
        n = math.prod(shape)
        a = self._arrays.get(name)
        if a is None or a.size < n or a.dtype != dtype:
            a = self._arrays[name] = np.empty(n, dtype=dtype)
        return a[:n].reshape(shape)


_IDLE_SCRATCH: list[_Scratch] = []


def _expose_block(rate: np.ndarray, gain: np.ndarray, dark: np.ndarray, t_row: np.ndarray, sensor: SensorConfig,
                  rng: np.random.Generator, out: np.ndarray, scratch: _Scratch) -> None:
    """One block of rows of ``expose``, float32, in place in ``scratch``; writes ``out`` (uint16 DN).

    ``gain`` (1 + PRNU) and ``dark`` (e-/s) are per pixel, ``t_row`` (s) one per element of a row.
    Faint pixels are those whose rate is below a bound that keeps the mean under TINY_MEAN_E for the
    block's largest gain and dark current. Where at most SPARSE_MAX_FRACTION of the block is not faint
    (the dark background of an auto-exposed SL frame), every pixel gets the DN of no electron
    (``_no_electron_dn``) and only those that got electrons, the rest and the few ``_rare_counts``
    among the faint, are drawn again: means are computed there only. Elsewhere every pixel is drawn.
    """
    rate_flat, gain_flat, dark_flat, out = rate.reshape(-1), gain.reshape(-1), dark.reshape(-1), out.reshape(-1)
    channels = rate.size // gain.size

    def mean_at(index: np.ndarray) -> np.ndarray:  # mean electrons of flat indices, as computed below
        pixel = index // channels                             # (take: faster than fancy indexing)
        return (rate_flat.take(index) * gain_flat.take(pixel) + dark_flat.take(pixel)) * t_row.take(
            index - pixel * channels)

    bound = (np.float32(TINY_MEAN_E) / t_row - dark.max()) / gain.max()  # (row,) e-/s
    faint = None if bound.max() <= 0 else np.less(rate.reshape(-1, t_row.size), bound, out=scratch(
        "faint", (rate.size // t_row.size, t_row.size), np.bool_)).reshape(-1)
    if faint is None or rate.size - np.count_nonzero(faint) > SPARSE_MAX_FRACTION * rate.size:
        mean = np.multiply(rate, gain, out=scratch("mean", rate.shape))
        mean += dark
        mean = mean.reshape(-1, t_row.size)
        mean *= t_row                                         # mean electrons
        out[...] = _dn(_electrons(mean.reshape(-1), sensor, rng, scratch), sensor)
        return
    _no_electron_dn(sensor, rng, out, scratch)
    index, counts = _rare_counts(faint, mean_at, rng)         # the faint pixels that got electrons
    e = counts.astype(np.float32)
    e += np.float32(sensor.read_noise_e) * _standard_normal(e.shape, rng, scratch)
    out[index] = _dn(e, sensor)
    lit = np.flatnonzero(np.logical_not(faint, out=faint))
    out[lit] = _dn(_electrons(mean_at(lit), sensor, rng, scratch), sensor)


def _electrons(mean: np.ndarray, sensor: SensorConfig, rng: np.random.Generator, scratch: _Scratch) -> np.ndarray:
    """Mean electrons (float32, contiguous) -> electrons with shot and read noise, float32 (in ``scratch``)."""
    shape = mean.shape
    poisson = np.less(mean, POISSON_MAX_MEAN_E, out=scratch("poisson", shape, np.bool_))
    z = _standard_normal(shape, rng, scratch)
    read = np.float32(sensor.read_noise_e)
    e = scratch("e", shape)
    if not poisson.all():                                     # Gaussian regime: shot + read noise, one normal
        np.add(mean, read * read, out=e)
        np.sqrt(e, out=e)
        e *= z
        e += mean
    if poisson.any():                                         # Poisson regime: counts + read noise
        counts = _poisson_counts(mean, poisson, rng, scratch)
        z *= read
        np.add(counts, z, out=e, where=poisson)
    return e


def _dn(e: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """Electrons (float32, overwritten) -> K e + black level + 1/2 clipped to [0, saturation_dn + 1/2], float32.

    Its cast to uint16 (truncation) is the DN: K e + black level rounded half up, clipped at the
    full well or the ADC's range. Rounding is monotonic, so clipping DN at saturation_dn is clipping
    e- at the full well.
    """
    e *= np.float32(sensor.system_gain_dn_per_e)
    e += np.float32(sensor.black_level_dn + 0.5)
    return np.clip(e, 0, np.float32(sensor.saturation_dn + 0.5), out=e)


@lru_cache(maxsize=4)
def _no_electron_table(sensor: SensorConfig) -> tuple[np.ndarray, int, np.ndarray]:
    """Inversion table of the DN of a pixel without electrons: (table (2^16,) uint16, sentinel, thresholds (n,) uint64).

    That DN is K N(0, read_noise_e^2) + black level, rounded half up and clipped to [0, saturation_dn]:
    for a uniform 32-bit integer u, DN = #{k : thresholds[k] <= u}, thresholds[k] = round(2^32 P(DN <= k)),
    exact to 2^-32 in probability. ``table[u >> 16]`` is that DN where all 2^16 values of u with
    those high bits give the same DN, and ``sentinel`` (a value no such entry has) where they do not
    (one entry per threshold at most: ~40 of the 65536 for the default sensor).
    """
    k = np.arange(int(sensor.saturation_dn) + 1)
    scale = sensor.system_gain_dn_per_e * sensor.read_noise_e   # DN rms
    if scale > 0:
        cdf = special.ndtr((k + 0.5 - sensor.black_level_dn) / scale)
    else:
        cdf = (k >= math.floor(sensor.black_level_dn + 0.5)).astype(np.float64)
    cdf[-1] = 1.0                                             # clipped at saturation_dn
    thresholds = np.rint(cdf * 2.0 ** 32).astype(np.uint64)
    high = np.arange(1 << 16, dtype=np.uint64) << np.uint64(16)
    first, last = (np.searchsorted(thresholds, u, side="right") for u in (high, high + np.uint64(0xFFFF)))
    determinate = first == last
    sentinel = int(np.flatnonzero(np.bincount(first[determinate], minlength=1 << 16) == 0)[0])
    return np.where(determinate, first, sentinel).astype(np.uint16), sentinel, thresholds


def _no_electron_dn(sensor: SensorConfig, rng: np.random.Generator, out: np.ndarray, scratch: _Scratch) -> None:
    """Writes the DN of pixels without electrons (read noise, black level, ADC) to ``out`` (uint16, 1-D).

    16 random bits per pixel index ``_no_electron_table``; the few that hit an entry straddling a
    threshold get 16 more bits and are inverted by ``np.searchsorted``.
    """
    table, sentinel, thresholds = _no_electron_table(sensor)
    high = rng.bit_generator.random_raw(-(-out.size // 4)).view(np.uint16)[:out.size]
    step = 1 << 15                                            # np.take wants intp: cast a chunk at a time
    for start in range(0, out.size, step):
        chunk = slice(start, start + step)
        index = scratch("index", high[chunk].shape, np.intp)
        np.copyto(index, high[chunk])
        np.take(table, index, out=out[chunk], mode="clip")
    straddling = np.flatnonzero(np.equal(out, sentinel, out=scratch("straddling", out.shape, np.bool_)))
    u = (high[straddling].astype(np.uint64) << np.uint64(16)) + rng.integers(0, 1 << 16, straddling.size,
                                                                          dtype=np.uint64)
    out[straddling] = np.searchsorted(thresholds, u, side="right")


def _standard_normal(shape: tuple[int, ...], rng: np.random.Generator, scratch: _Scratch) -> np.ndarray:
    """N(0, 1) float32 samples by Box-Muller: ~3x faster than Generator.standard_normal in float32."""
    n = math.prod(shape)
    half = (n + 1) // 2
    radius = rng.random(dtype=np.float32, out=scratch("radius", (half,)))
    np.subtract(np.float32(1), radius, out=radius)           # (0, 1]: the log is finite
    np.log(radius, out=radius)
    radius *= np.float32(-2)
    np.sqrt(radius, out=radius)
    angle = rng.random(dtype=np.float32, out=scratch("angle", (half,)))
    angle *= np.float32(2 * np.pi)
    z = scratch("z", (2 * half,))
    np.cos(angle, out=z[:half])
    np.sin(angle, out=z[half:])
    z[:half] *= radius
    z[half:] *= radius
    return z[:n].reshape(shape)


def _poisson_counts(mean: np.ndarray, poisson: np.ndarray, rng: np.random.Generator, scratch: _Scratch) -> np.ndarray:
    """Exact Poisson draws of ``mean`` (float32, contiguous) where ``poisson``: uint16 counts, 0 elsewhere.

    Means below TINY_MEAN_E (the dark background of an auto-exposed SL frame: exposures of
    microseconds) by thinning, ``_rare_counts``; below INVERSION_MAX_MEAN_E by CDF inversion, over
    the whole block when they are many (dark frames at the frame time), else over those draws only;
    the rest (3-30 e-: a few spot-edge pixels) by Generator.poisson.
    """
    shape, flat = mean.shape, mean.reshape(-1)
    counts = scratch("counts", shape, np.uint16)
    counts.fill(0)
    flat_counts = counts.reshape(-1)
    tiny = np.less(mean, TINY_MEAN_E, out=scratch("tiny", shape, np.bool_))
    if tiny.any():
        index, rare = _rare_counts(tiny.reshape(-1), flat.__getitem__, rng)
        flat_counts[index] = rare
    inverted = np.less(mean, INVERSION_MAX_MEAN_E, out=scratch("inverted", shape, np.bool_))
    moderate = np.count_nonzero(poisson) - np.count_nonzero(inverted)
    np.logical_xor(inverted, tiny, out=inverted)              # TINY_MEAN_E <= mean < INVERSION_MAX_MEAN_E
    n = np.count_nonzero(inverted)
    if 8 * n > inverted.size:
        counts += _poisson_inversion(mean, inverted, rng, scratch)
    elif n:
        index = np.flatnonzero(inverted)
        flat_counts[index] = _poisson_inversion(flat[index], None, rng, scratch)
    if moderate:
        index = np.flatnonzero(poisson & (mean >= INVERSION_MAX_MEAN_E))
        flat_counts[index] = rng.poisson(flat[index])
    return counts


def _rare_counts(where: np.ndarray, mean_at: Callable[[np.ndarray], np.ndarray],
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Poisson draws where ``where`` (flat, bool; means < TINY_MEAN_E): (flat indices, counts) of those > 0.

    ``mean_at(indices)``: the means there (float32), asked for at the ~1 % of ``where`` proposed only.
    Thinning: every index is proposed with probability q = 1 - exp(-TINY_MEAN_E), the largest
    P(X > 0) among them (independently: geometric gaps between proposals, so they come sorted and
    ``mean_at`` reads memory in order), and a proposal kept with probability P(X > 0) / q: each
    index is kept with probability P(X > 0), independently. A kept draw's count is
    1 + Poisson(mean - t), t the first event of the Poisson process on [0, mean] given one
    (CDF (1 - e^-t) / (1 - e^-mean), inverted): exact, at ~0.3 ns per draw.
    """
    q = -math.expm1(-TINY_MEAN_E)
    expected = where.size * q
    proposed = np.cumsum(rng.geometric(q, size=int(expected + 6 * math.sqrt(expected)) + 16)) - 1
    while proposed[-1] < where.size - 1:                      # rarely: more gaps, until past the end
        proposed = np.concatenate([proposed, proposed[-1] + np.cumsum(rng.geometric(q, size=proposed.size))])
    proposed = proposed[:np.searchsorted(proposed, where.size)]
    proposed = proposed[where[proposed]]
    lam = mean_at(proposed).astype(np.float64)
    hit = -np.expm1(-lam)                                     # P(X > 0)
    kept = rng.random(proposed.size) * q < hit
    index, lam, hit = proposed[kept], lam[kept], hit[kept]
    first = -np.log1p(-rng.random(index.size) * hit)
    return index, 1 + rng.poisson(np.maximum(lam - first, 0.0))  # >= 0 up to rounding


def _poisson_inversion(mean: np.ndarray, where: np.ndarray | None, rng: np.random.Generator,
                       scratch: _Scratch) -> np.ndarray:
    """Poisson counts of ``mean`` (float32, contiguous, < INVERSION_MAX_MEAN_E) where ``where``
    (None: everywhere), 0 elsewhere.

    Inversion: X = #{k >= 0 : F(k) < u}, u uniform, the CDF F built term by term in float32
    (p_k = p_{k-1} mean / k). While more than 1/8 of the draws are still searching (at most ~5
    steps for means < 3), every draw takes the step; then only those left. ~3-8 ns per draw, 2.5-3x
    less than Generator.poisson, for the dark background that fills most of an SL frame. A search
    also ends where the float32 CDF stops growing (its rounding limit just below 1; a draw in
    that ~1e-7 gap keeps the count reached): probabilities exact to ~1e-7. Returns uint16.
    """
    shape = mean.shape
    u = rng.random(dtype=np.float32, out=scratch("u", shape))
    if where is not None:
        u *= where                                            # u = 0: no search, count 0
    p = np.negative(mean, out=scratch("p", shape))
    np.exp(p, out=p)                                          # P(X = 0)
    cdf = scratch("cdf", shape)
    cdf[...] = p
    above = np.greater(u, cdf, out=scratch("above", shape, np.bool_))  # X > k, k = 0
    counts = scratch("inversion_counts", shape, np.uint16)
    counts[...] = above
    k = 0
    while 8 * np.count_nonzero(above) > above.size:          # dense phase: many draws still searching
        k += 1
        p *= mean
        p *= np.float32(1 / k)
        cdf += p
        np.greater(u, cdf, out=above)
        counts += above
    left = np.flatnonzero(above)                              # sparse phase: the few left
    lam, u, p, cdf = mean.ravel()[left], u.ravel()[left], p.ravel()[left], cdf.ravel()[left]
    extra = np.zeros(left.size, dtype=np.uint16)
    searching = np.ones(left.size, dtype=np.bool_)
    while True:
        k += 1
        p *= lam * np.float32(1 / k)
        grown = cdf + p
        searching &= (u > grown) & (grown > cdf)              # X > k, unless the CDF stopped growing
        if not searching.any():
            break
        extra += searching
        cdf = grown
    counts.reshape(-1)[left] += extra
    return counts


def auto_exposure(rate_e_per_s: np.ndarray, sensor: SensorConfig, *, target_fraction: float = 0.8,
                  per_channel: bool = False) -> float | np.ndarray:
    """Exposure (s) that puts the brightest pixel at ``target_fraction`` of saturation, <= exposure_max_s.

    Saturation: the full well or the ADC's range, whichever comes first (``saturation_e``).
    Brightest pixel, robustly: the brightest pair of 4-neighbours (same channel) read at its
    dimmer pixel, max over neighbours p, q of min(x_p, x_q). A lone outlier (a Monte Carlo
    firefly, a hot pixel) is ignored; a spot's peak is read as its brightest neighbour (a few %
    low for spots a few pixels wide). The mean dark current is added. For (H, W, C), one exposure
    for all channels, or with ``per_channel`` a (C,) array: a filter wheel's per-band exposures.
    """
    if not 0 < target_fraction <= 1:
        raise ValueError(f"target_fraction: expected a number in (0, 1], got {target_fraction}")
    rate = np.ascontiguousarray(rate_e_per_s, dtype=np.float32)
    if per_channel and rate.ndim != 3:
        raise ValueError(f"per_channel: expected an (H, W, C) rate, got shape {rate.shape}")
    peak = _neighbour_peaks(rate if rate.ndim == 3 else rate[..., None]) + sensor.dark_current_e_per_s
    if not per_channel:
        peak = np.array([peak.max()])
    with np.errstate(divide="ignore"):
        exposure = np.where(peak > 0, np.minimum(sensor.exposure_max_s, target_fraction * sensor.saturation_e / peak),
                            sensor.exposure_max_s)
    return exposure if per_channel else float(exposure[0])


def _neighbour_peaks(x: np.ndarray) -> np.ndarray:
    """(H, W, C) e-/s, C-contiguous -> (C,) float64: max over pairs of 4-neighbours of the dimmer one (0: no pairs).

    In blocks of a few rows, on THREADS threads: (rows, W C) views pair rows r, r + 1 and elements
    j, j + C (horizontal neighbours), reduced over rows first (a fast axis-0 reduction), then over W.
    A block's brightest pixel per channel bounds its pairs (those of its rows with the next row and
    within them): after the blocks holding each channel's brightest pixel, only blocks whose bound
    beats what those found are read again (a quarter of them for the benchmark's SL frame).
    """
    h, w, c = x.shape
    flat = x.reshape(h, w * c)
    rows = _row_blocks(flat.shape, PEAK_BLOCK_ELEMENTS)
    bounds = _max_over_width(np.array([flat[r].max(axis=0) for r in rows]), c)  # (blocks, C)

    def block(i: int, scratch: _Scratch) -> list[np.ndarray]:
        r, below = rows[i], slice(rows[i].start, min(rows[i].stop, h - 1))  # below: rows with one under them
        pairs = [(flat[below], flat[below.start + 1:below.stop + 1]), (flat[r, c:], flat[r, :-c])]
        return [_max_over_width(np.minimum(a, b, out=scratch("pairs", a.shape)).max(axis=0), c)
                for a, b in pairs if a.size]

    def peaks_of(blocks: list[int]) -> list[np.ndarray]:
        return [p for block_peaks in _each_block(len(blocks), lambda j, s: block(blocks[j], s)) for p in block_peaks]

    brightest = sorted(set(np.argmax(bounds, axis=0).tolist()))
    peaks = peaks_of(brightest)
    if not peaks:
        return np.zeros(c)
    found = np.max(peaks, axis=0)
    peaks += peaks_of([i for i in range(len(rows)) if i not in brightest and np.any(bounds[i] > found)])
    return np.max(peaks, axis=0).astype(np.float64)


def _max_over_width(a: np.ndarray, c: int) -> np.ndarray:
    """(..., W C) -> (..., C): max over W, by halving the row (long maxima, not W reductions of C values)."""
    while a.shape[-1] > c:
        k = (a.shape[-1] // c + 1) // 2 * c                  # first and last ceil(W / 2) pixels: all of them
        a = np.maximum(a[..., :k], a[..., a.shape[-1] - k:])
    return a
