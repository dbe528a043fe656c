"""The structured-light probe, from source to beams (paper Sections 1.2 and 2.1).

supercontinuum -> SF-11 prism (Sellmeier dispersion) -> focusing lens -> linear array of 127 fibres
-> each fibre's spectrum S_i(lambda) -> seeded random (or measured) distal rearrangement into a
hexagonal bundle (127 = centred hexagonal number of 6 rings around a centre fibre) -> GRIN lens ->
127 narrow beams leaving one projector centre.

Everything here is numpy and geometry in the projector's own frame (z = optical axis, x/y = image
axes of the bundle, mm); placing the projector in the scene is the rig's job (slsim.scene).

Units: wavelengths nm, lengths mm unless the name says um, powers W, spectra W/nm, intensity W/sr.
"""
from __future__ import annotations

import csv
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.special import erf

from slio.errors import InputError
from slio.validate import ConfigError, check_finite_fields, check_keys, read_toml, typed_fields
from slsim import spectra
from slsim.grid import WAVELENGTH_GRID_NM, WAVELENGTH_STEP_NM, integrate

N_FIBRES = 127
N_RINGS = 6  # 1 + 3 * 6 * 7 = 127 fibres in a centred hexagon
PROBES_DIR = Path(__file__).resolve().parents[1] / "probes"


@dataclass(frozen=True)
class ProjectorConfig:
    """Every physical parameter of the probe. Defaults reproduce the paper's device.

    Values the paper gives are marked (paper); the rest are modelled assumptions chosen to be
    consistent with it (12.5 mm ferrule, 1.9 mm probe, 420-750 nm, ~10 cm^2 ROI at 10 cm).
    """

    source_power_w: float = 4.0            # (paper) 4 W supercontinuum, 420-750 nm
    coupling_efficiency: float = 0.5       # modelled: lens + fibre Fresnel/NA losses, array to distal tip
    prism_apex_deg: float = 60.0           # modelled: equilateral SF-11 dispersing prism
    prism_incidence_deg: float = 63.58     # minimum deviation of SF-11 at 550 nm for a 60 deg apex
    lens_axis_wavelength_nm: float = 550.0  # wavelength whose deviated beam lies on the lens axis
    lens_focal_mm: float = 64.51           # spreads 420-750 nm over the 126 pitches of the array
    array_start_wavelength_nm: float = 420.0  # alignment: the wavelength focused on fibre 0's centre
    array_pitch_um: float = 80.0           # 127 x 80 um = 10.2 mm fits the 12.5 mm ferrule (paper)
    core_diameter_um: float = 50.0         # modelled multimode core
    focus_spot_um: float = 15.0            # 1/e^2 radius of the focused beam, ~2 lambda f / (pi D), D = 2 mm
    bundle_pitch_um: float = 80.0          # distal hexagon 13 x 80 um ~ 1.0 mm inside the 1.9 mm probe
    grin_focal_mm: float = 2.45            # angular pitch 80 um / 2.45 mm -> ~10 cm^2 ROI at 100 mm
    beam_blur: float = 1.3                 # beam support radius / geometric core-image radius (GRIN blur)
    permutation_seed: int = 2012           # seeds the distal rearrangement when no fibre map is given
    fibre_map_file: str | None = None      # CSV fibre_id,q,r: a measured distal map (axial hex coords)
    damaged_fibres: tuple[tuple[int, float], ...] = ()  # (fibre id, transmission 0..1): dim/missing spots
    #: fibre-to-fibre transmission spread (coupling at the array, bends, end faces): each fibre's power x a
    #: mean-one lognormal of this relative standard deviation (0: identical fibres), drawn from
    #: transmission_seed; on top of damaged_fibres. A modelled assumption (the paper's probe is not measured)
    transmission_spread: float = 0.0
    transmission_seed: int = 0
    #: pupil spherical aberration of the GRIN lens: beam i leaves from the optical axis at
    #: z_i = grin_pupil_aberration_mm * tan^2(theta_i) (theta_i its field angle), not from one centre,
    #: so the rays do not meet in one point (0: an ideal lens, the paper's inverse pinhole model). A
    #: modelled assumption (the paper's lens is not characterised); written in the record only when on
    grin_pupil_aberration_mm: float = 0.0

    def __post_init__(self) -> None:
        check_finite_fields(self, "projector")
        positive = ("source_power_w", "prism_apex_deg", "lens_focal_mm", "array_pitch_um",
                    "core_diameter_um", "focus_spot_um", "bundle_pitch_um", "grin_focal_mm", "beam_blur")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"projector.{name}: expected a positive number, got {getattr(self, name)}")
        if not 0 < self.coupling_efficiency <= 1:
            raise ConfigError(f"projector.coupling_efficiency: expected 0 < value <= 1, "
                              f"got {self.coupling_efficiency}")
        if isinstance(self.transmission_seed, bool) or not isinstance(self.transmission_seed, int) \
                or self.transmission_seed < 0:
            raise ConfigError(f"projector.transmission_seed: expected an integer >= 0, got {self.transmission_seed!r}")
        if not 0 <= self.transmission_spread <= 2:
            raise ConfigError(f"projector.transmission_spread: expected a relative standard deviation 0..2, "
                              f"got {self.transmission_spread}")
        if not abs(self.grin_pupil_aberration_mm) <= 20.0:
            raise ConfigError(f"projector.grin_pupil_aberration_mm: expected -20..20 mm (the beams' axial crossing "
                              f"shift per tan^2 of the field angle), got {self.grin_pupil_aberration_mm}")
        if self.core_diameter_um > self.array_pitch_um:
            raise ConfigError(f"projector.core_diameter_um: expected <= array_pitch_um "
                              f"({self.array_pitch_um}), got {self.core_diameter_um}")
        object.__setattr__(self, "damaged_fibres",
                           tuple((int(i), float(t)) for i, t in self.damaged_fibres))
        for fibre, transmission in self.damaged_fibres:
            if not 0 <= fibre < N_FIBRES:
                raise ConfigError(f"projector.damaged_fibres: fibre id must be 0..126, got {fibre}")
            if not 0 <= transmission <= 1:
                raise ConfigError(f"projector.damaged_fibres: transmission of fibre {fibre} must be "
                                  f"in 0..1, got {transmission}")

    def to_dict(self) -> dict:
        """JSON/TOML-friendly dict (round-trips through ``ProjectorConfig(**d)``)."""
        d = asdict(self)
        d["damaged_fibres"] = [list(p) for p in self.damaged_fibres]
        if d["fibre_map_file"] is None:
            del d["fibre_map_file"]
        if d["grin_pupil_aberration_mm"] == 0.0:  # records (and their digests) of ideal lenses stay as they were
            del d["grin_pupil_aberration_mm"]
        return d


def probe_file(spec: str | Path) -> Path:
    """A named probe ("paper" -> probes/paper.toml) or a path to a .toml file."""
    spec = str(spec)
    path = Path(spec) if spec.endswith(".toml") else PROBES_DIR / f"{spec}.toml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in PROBES_DIR.glob("*.toml")))
        raise ConfigError(f"{path}: probe file not found (named probes: {known})")
    return path


def load_probe(spec: str | Path) -> ProjectorConfig:
    """A named probe ("paper" -> probes/paper.toml) or a probe TOML file -> its ProjectorConfig.

    The file's ``[probe]`` table holds any ProjectorConfig field (the others keep their defaults);
    ``damaged_fibres`` is a list of [fibre id, transmission] pairs and ``fibre_map_file`` (a measured
    distal map) is relative to the probe file. Errors name the file and the field.
    """
    path = probe_file(spec)
    source = str(path)
    data = read_toml(path, what="probe file")
    check_keys(data, source=source, section="", required=("probe",), optional=("name", "description", "provenance"))
    table = dict(data["probe"])
    damaged = table.pop("damaged_fibres", None)
    values = typed_fields(ProjectorConfig, table, source=source, section="probe", skip=("damaged_fibres",))
    if damaged is not None:
        values["damaged_fibres"] = _damaged_fibres(damaged, source)
    if values.get("fibre_map_file") is not None:
        values["fibre_map_file"] = str((path.parent / values["fibre_map_file"]).resolve())
    try:
        return ProjectorConfig(**values)
    except InputError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _damaged_fibres(value, source: str) -> tuple[tuple[int, float], ...]:
    ok = isinstance(value, list) and all(
        isinstance(p, list) and len(p) == 2 and isinstance(p[0], int) and not isinstance(p[0], bool)
        and isinstance(p[1], (int, float)) and not isinstance(p[1], bool) for p in value)
    if not ok:
        raise ConfigError(f"{source}: probe.damaged_fibres: expected a list of [fibre id, transmission] pairs, "
                          f"got {value!r}")
    return tuple((int(i), float(t)) for i, t in value)


def hexagon_slots(n_rings: int = N_RINGS) -> np.ndarray:
    """(127, 2) int axial coordinates (q, r) of a centred hexagon, ordered ring by ring, then by angle."""
    slots = [(q, r) for q in range(-n_rings, n_rings + 1) for r in range(-n_rings, n_rings + 1)
             if max(abs(q), abs(r), abs(q + r)) <= n_rings]
    xy = axial_to_xy(np.array(slots), 1.0)
    ring = np.array([max(abs(q), abs(r), abs(q + r)) for q, r in slots])
    order = np.lexsort((np.round(np.arctan2(xy[:, 1], xy[:, 0]), 9), ring))
    return np.array(slots)[order]


def axial_to_xy(qr: np.ndarray, pitch: float) -> np.ndarray:
    """Axial hex coordinates (N, 2) -> Cartesian (N, 2) for a lattice of nearest-neighbour spacing ``pitch``."""
    q, r = qr[..., 0], qr[..., 1]
    return np.stack([pitch * (q + 0.5 * r), pitch * (np.sqrt(3) / 2) * r], axis=-1)


def xy_to_nearest_axial(xy: np.ndarray, pitch: float) -> np.ndarray:
    """Cartesian (N, 2) -> axial (N, 2) int of the nearest lattice point (cube rounding)."""
    r_f = xy[..., 1] / (pitch * np.sqrt(3) / 2)
    q_f = xy[..., 0] / pitch - 0.5 * r_f
    s_f = -q_f - r_f
    q, r, s = np.round(q_f), np.round(r_f), np.round(s_f)
    dq, dr, ds = np.abs(q - q_f), np.abs(r - r_f), np.abs(s - s_f)
    fix_q = (dq > dr) & (dq > ds)
    fix_r = ~fix_q & (dr > ds)
    q = np.where(fix_q, -r - s, q)
    r = np.where(fix_r, -q - s, r)
    return np.stack([q, r], axis=-1).astype(np.int64)


def beam_profile(rho: np.ndarray) -> np.ndarray:
    """Relative beam intensity vs rho = angular offset / support radius: (1 - rho^2)^2 inside rho < 1.

    Modelled assumption: the GRIN lens images each multimode core (a flat disc) with some blur; a
    biweight kernel is smooth, peaks at the beam axis and has compact support, so beams never overlap.
    Its integral over the tangent plane is pi R^2 / 3 (see ``Projector.profile_norm``).
    """
    rho = np.asarray(rho, dtype=np.float64)
    return np.where(rho < 1.0, (1.0 - rho**2) ** 2, 0.0)


def load_fibre_map(path: str | Path) -> np.ndarray:
    """Read a measured distal map CSV (columns fibre_id,q,r) -> (127, 2) int axial slot per fibre."""
    path = Path(path)
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read fibre map ({exc.strerror})") from exc
    if not rows or set(rows[0]) != {"fibre_id", "q", "r"}:
        got = sorted(rows[0]) if rows else []
        raise ConfigError(f"{path}: columns: expected fibre_id,q,r, got {','.join(got)}")
    slots = np.full((N_FIBRES, 2), 10**6, dtype=np.int64)
    for line, row in enumerate(rows, start=2):
        try:
            fibre, q, r = int(row["fibre_id"]), int(row["q"]), int(row["r"])
        except ValueError as exc:
            raise ConfigError(f"{path}: line {line}: expected integers, got {row}") from exc
        if not 0 <= fibre < N_FIBRES:
            raise ConfigError(f"{path}: line {line}: fibre_id: expected 0..126, got {fibre}")
        slots[fibre] = (q, r)
    valid = {tuple(s) for s in hexagon_slots()}
    used = [tuple(s) for s in slots]
    if set(used) != valid or len(set(used)) != N_FIBRES:
        raise ConfigError(f"{path}: expected each of the 127 hexagon slots (|q|,|r|,|q+r| <= 6) "
                          f"exactly once, one row per fibre 0..126")
    return slots


@dataclass(frozen=True)
class Projector:
    """The probe built from a ProjectorConfig: per-fibre spectra and beam geometry (projector frame)."""

    config: ProjectorConfig = field(default_factory=ProjectorConfig)

    # --- prism and linear array ---------------------------------------------------------------
    def deviation_rad(self, wavelength_nm: np.ndarray) -> np.ndarray:
        """Total deviation of the prism for a fixed incidence angle (rad), (N,) -> (N,)."""
        n = spectra.load_sf11_sellmeier().n(np.asarray(wavelength_nm, dtype=np.float64))
        apex = np.radians(self.config.prism_apex_deg)
        incidence = np.radians(self.config.prism_incidence_deg)
        inside = apex - np.arcsin(np.sin(incidence) / n)
        return incidence - apex + np.arcsin(n * np.sin(inside))

    def array_position_mm(self, wavelength_nm: np.ndarray) -> np.ndarray:
        """Where the lens focuses each wavelength along the array, mm, relative to fibre 0's centre."""
        axis = self.deviation_rad(np.array([self.config.lens_axis_wavelength_nm]))[0]
        x = self.config.lens_focal_mm * np.tan(axis - self.deviation_rad(wavelength_nm))
        x0 = self.config.lens_focal_mm * np.tan(
            axis - self.deviation_rad(np.array([self.config.array_start_wavelength_nm]))[0])
        return x - x0

    def fibre_array_position_mm(self) -> np.ndarray:
        """(127,) centre of each fibre core along the linear array, mm (fibre 0 at 0)."""
        return np.arange(N_FIBRES) * self.config.array_pitch_um * 1e-3

    @cached_property
    def source_spectrum_w_per_nm(self) -> np.ndarray:
        """(L,) supercontinuum power density on the grid, W/nm, scaled to ``source_power_w`` in total."""
        sd = spectra.load_supercontinuum()
        density = np.interp(WAVELENGTH_GRID_NM, sd.wavelength_nm, sd.column("relative_power"), left=0.0, right=0.0)
        return density * self.config.source_power_w / integrate(density)

    @cached_property
    def transmission(self) -> np.ndarray:
        """(127,) per-fibre transmission (1 = intact, 0 = broken: a missing spot): the spread's
        lognormal factors (``transmission_spread``: ln-sigma^2 = ln(1 + spread^2), mean one), times
        the damaged fibres' values."""
        t = np.ones(N_FIBRES)
        if self.config.transmission_spread > 0:
            sigma_ln = np.sqrt(np.log1p(self.config.transmission_spread ** 2))
            z = np.random.default_rng(self.config.transmission_seed).standard_normal(N_FIBRES)
            t = np.exp(sigma_ln * z - 0.5 * sigma_ln ** 2)
        for fibre, value in self.config.damaged_fibres:
            t[fibre] = value
        return t

    @cached_property
    def fibre_spectra_w_per_nm(self) -> np.ndarray:
        """(127, L) spectrum S_i(lambda) leaving each fibre, W/nm on the grid.

        The focused spot of each wavelength (Gaussian, sigma = focus_spot/2) overlaps the fibre's core
        (1-D aperture of width core_diameter: a modelled simplification of the disc) at an offset set
        by the prism's dispersion, so a band's width is ~ core / (dx/dlambda): narrower in the blue.
        """
        return (self.source_spectrum_w_per_nm[None, :] * self._acceptance
                * self.config.coupling_efficiency * self.transmission[:, None])

    @cached_property
    def _acceptance(self) -> np.ndarray:
        """(127, L) fraction of each wavelength's focused spot that enters each fibre's core."""
        c = self.config
        offset_mm = self.array_position_mm(WAVELENGTH_GRID_NM)[None, :] - self.fibre_array_position_mm()[:, None]
        half_core, sigma = c.core_diameter_um * 5e-4, c.focus_spot_um * 5e-4
        s2 = np.sqrt(2.0) * sigma
        return 0.5 * (erf((half_core - offset_mm) / s2) + erf((half_core + offset_mm) / s2))

    @cached_property
    def fibre_power_w(self) -> np.ndarray:
        """(127,) optical power leaving each fibre, W."""
        return integrate(self.fibre_spectra_w_per_nm)

    @cached_property
    def centre_wavelength_nm(self) -> np.ndarray:
        """(127,) wavelength focused on each core's centre (the band centre), nm."""
        grid = np.linspace(WAVELENGTH_GRID_NM[0], WAVELENGTH_GRID_NM[-1], 40001)
        return np.interp(self.fibre_array_position_mm(), self.array_position_mm(grid), grid)

    @cached_property
    def bandwidth_nm(self) -> np.ndarray:
        """(127,) full width at half maximum of each fibre's band, nm, measured on S_i(lambda) / source."""
        shape = self._acceptance  # S_i / source, up to constants: independent of a (broken) fibre's transmission
        widths = np.empty(N_FIBRES)
        for i, row in enumerate(shape):
            above = np.nonzero(row >= 0.5 * row.max())[0]
            lo, hi = above[0], above[-1]
            # linear interpolation of the two half-maximum crossings
            x_lo = lo - (row[lo] - 0.5 * row.max()) / (row[lo] - row[lo - 1])
            x_hi = hi + (row[hi] - 0.5 * row.max()) / (row[hi] - row[hi + 1])
            widths[i] = (x_hi - x_lo) * WAVELENGTH_STEP_NM
        return widths

    # --- distal bundle and GRIN lens --------------------------------------------------------------
    @cached_property
    def distal_slot(self) -> np.ndarray:
        """(127, 2) int axial hex slot (q, r) of each fibre at the distal end."""
        if self.config.fibre_map_file:
            return load_fibre_map(self.config.fibre_map_file)
        rng = np.random.default_rng(self.config.permutation_seed)
        return hexagon_slots()[rng.permutation(N_FIBRES)]

    @property
    def angular_pitch(self) -> float:
        """Spacing of neighbouring beams on the projector's tangent plane (tan of angle)."""
        return self.config.bundle_pitch_um / (1e3 * self.config.grin_focal_mm)

    @property
    def support_radius(self) -> float:
        """Radius of each beam on the tangent plane (tan of angle); beams are disjoint by construction."""
        radius = self.config.beam_blur * 0.5 * self.config.core_diameter_um / (1e3 * self.config.grin_focal_mm)
        if radius >= 0.5 * self.angular_pitch:
            raise ConfigError(
                f"projector.beam_blur: beams overlap (support radius {radius:.4g} >= half pitch "
                f"{0.5 * self.angular_pitch:.4g}); reduce beam_blur or core_diameter_um")
        return radius

    @property
    def profile_norm(self) -> float:
        """Integral of ``beam_profile`` over the tangent plane: pi R^2 / 3."""
        return np.pi * self.support_radius**2 / 3.0

    @cached_property
    def lattice_axial(self) -> np.ndarray:
        """(127, 2) int axial coordinates of each beam on the tangent-plane lattice (GRIN inverts the image)."""
        return -self.distal_slot

    @cached_property
    def beam_tangent(self) -> np.ndarray:
        """(127, 2) beam axis as tangent-plane coordinates (x/z, y/z) in the projector frame."""
        return axial_to_xy(self.lattice_axial, self.angular_pitch)

    @cached_property
    def beam_direction(self) -> np.ndarray:
        """(127, 3) unit beam axis directions in the projector frame (z = optical axis)."""
        d = np.column_stack([self.beam_tangent, np.ones(N_FIBRES)])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    @property
    def is_central(self) -> bool:
        """True when every beam leaves from the projector centre (no pupil aberration)."""
        return self.config.grin_pupil_aberration_mm == 0.0

    @cached_property
    def beam_origin_z_mm(self) -> np.ndarray:
        """(127,) where each beam axis crosses the optical axis, z in the projector frame, mm:
        ``grin_pupil_aberration_mm`` x tan^2(field angle) (all 0 for an ideal lens)."""
        return self.config.grin_pupil_aberration_mm * np.sum(self.beam_tangent ** 2, axis=1)

    def beam_axes(self, centre_mm: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The 127 beam axes placed by a rig (projector centre (3,), camera-from-projector rotation
        (3, 3)): (origins (127, 3) mm, unit directions (127, 3)), in the rig's frame."""
        origin_local = np.zeros((N_FIBRES, 3))
        origin_local[:, 2] = self.beam_origin_z_mm
        return np.asarray(centre_mm, float) + origin_local @ np.asarray(rotation).T, self.beam_direction @ rotation.T

    def beam_of_points(self, local_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points in the projector frame (N, 3), mm -> (fibre id (N,) int, -1 for none; rho (N,) =
        angular offset from that fibre's axis, seen from its origin, / support radius).

        With pupil aberration the nearest beam seen from the centre is looked up, then the lookup is
        repeated from that beam's origin (its crossing of the axis), and once more from the origin of
        the beam found then, which gives the fibre and rho: exact wherever the last two lookups agree
        (the second moves a point by the few-um difference of neighbouring beams' origins, so they
        differ only in the dark gap between beams). The render's BeamLattice.origin_for does the same.
        Points behind the origin get no beam.
        """
        local_mm = np.asarray(local_mm, dtype=np.float64)
        depth = local_mm[:, 2]
        fibre, rho = self.nearest_beam(local_mm[:, :2] / np.where(depth > 0, depth, 1.0)[:, None])
        if not self.is_central:
            for _ in range(2):
                depth = local_mm[:, 2] - np.where(fibre >= 0, self.beam_origin_z_mm[np.maximum(fibre, 0)], 0.0)
                fibre, rho = self.nearest_beam(local_mm[:, :2] / np.where(depth > 0, depth, 1.0)[:, None])
        return np.where(depth > 0, fibre, -1), rho

    @cached_property
    def lattice_table(self) -> np.ndarray:
        """(13 * 13,) int32: fibre id at lattice point (q + 6) + 13 (r + 6), -1 where there is none."""
        table = np.full((2 * N_RINGS + 1) ** 2, -1, dtype=np.int32)
        q, r = self.lattice_axial[:, 0] + N_RINGS, self.lattice_axial[:, 1] + N_RINGS
        table[q + (2 * N_RINGS + 1) * r] = np.arange(N_FIBRES)
        return table

    def nearest_beam(self, tangent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tangent-plane points (N, 2) -> (fibre id (N,) int, -1 for none; rho (N,) = offset / support radius)."""
        axial = xy_to_nearest_axial(tangent, self.angular_pitch)
        inside = np.all(np.abs(axial) <= N_RINGS, axis=-1) & (np.abs(axial.sum(-1)) <= N_RINGS)
        index = np.clip(axial + N_RINGS, 0, 2 * N_RINGS)
        fibre = np.where(inside, self.lattice_table[index[..., 0] + (2 * N_RINGS + 1) * index[..., 1]], -1)
        rho = np.linalg.norm(tangent - axial_to_xy(axial, self.angular_pitch), axis=-1) / self.support_radius
        return fibre, rho

    def beam_weight_per_sr(self, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) unit directions (projector frame) -> (fibre id (N,), -1: none; weight (N,) 1/sr).

        I(d, lambda) = weight(d) S_i(lambda) with weight = f(rho) / (norm cos^3 theta): the cos^3
        converts tangent-plane area to solid angle, so each beam carries exactly its fibre's power.
        Directions from the beam's origin: the centre of a central probe (``is_central``); with pupil
        aberration, from the origin ``beam_of_points`` finds.
        """
        direction = np.asarray(direction, dtype=np.float64)
        cos_theta = direction[:, 2]
        forward = cos_theta > 0
        safe_cos = np.where(forward, cos_theta, 1.0)
        fibre, rho = self.nearest_beam(direction[:, :2] / safe_cos[:, None])
        weight = np.where(forward & (fibre >= 0), beam_profile(rho) / (self.profile_norm * safe_cos**3), 0.0)
        return np.where(weight > 0, fibre, -1), weight

    def intensity_w_per_sr_nm(self, direction: np.ndarray) -> np.ndarray:
        """Radiant intensity per nm, (N, 3) unit directions (projector frame) -> (N, L) W/(sr nm)."""
        fibre, weight = self.beam_weight_per_sr(direction)
        return weight[:, None] * self.fibre_spectra_w_per_nm[np.maximum(fibre, 0)]
