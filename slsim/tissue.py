"""Tissue optics: absorption, scattering and surface gloss of the scene's materials, from cited data.

A tissue preset (a TOML file in ``tissues/``, or the user's own) gives, per wavelength (nm):

* absorption  mu_a(l) = B [S mu_a,HbO2(l) + (1 - S) mu_a,Hb(l)] + mu_a,bg + mu_a,extra(l)   (mm^-1)
  with whole-blood haemoglobin from Prahl's molar extinction (``spectra/haemoglobin_prahl.csv``):
  mu_a,Hb(l) = ln(10) e(l) 150 g/L / 64500 g/mol, blood volume fraction B and oxygen saturation S;
  mu_a,bg a wavelength-independent baseline absorber; mu_a,extra an optional tabulated absorber.
* reduced scattering  mu_s'(l) = a (l / 500 nm)^-b  (Jacques 2013), scattering mu_s = mu_s' / (1 - g),
  Henyey-Greenstein anisotropy g, refractive index n.
* a wet, glossy surface: specular reflectance F0 = ((n - 1) / (n + 1))^2 (Fresnel at normal incidence,
  held constant over angle: a MODELLED ASSUMPTION, good below ~60 deg incidence) with a GGX roughness.

The surface is modelled as an index-matched boundary plus that specular term (so a point-like
projector can light the medium through it, see ``slsim.render``). Its total diffuse reflectance
R_d(l) (thick slab, collimated normal incidence, matched boundary) is computed with Prahl's
adding-doubling (``iadpython``), the field's reference method for slab reflectance; the three
subsurface modes of a material use the same numbers (see ``lambertian_albedo``).
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata
from pathlib import Path

import numpy as np

from slio.errors import InputError
from slio.datafile import read_provenance
from slio.validate import ConfigError, as_float, check_keys, read_toml
from slsim.cache import cached_array
from slsim.grid import WAVELENGTH_MAX_NM, WAVELENGTH_MIN_NM
from slsim.spectra import HAEMOGLOBIN_FILE, load_table

TISSUES_DIR = Path(__file__).resolve().parents[1] / "tissues"
BLOOD_HAEMOGLOBIN_G_PER_L = 150.0     # whole blood (Prahl; Jacques 2013)
HAEMOGLOBIN_G_PER_MOL = 64500.0
SUBSURFACE_MODES = ("volumetric", "diffusion", "none")
#: A tabulated absorber must be sampled at least this finely; a larger step is a gap.
MAX_SPECTRUM_STEP_NM = 20.0
#: Optical thickness used for "thick" (semi-infinite) slabs in adding-doubling.
THICK_SLAB_OPTICAL_DEPTH = 1.0e4

_SCALAR_FIELDS = {  # field -> (minimum, maximum, strict minimum)
    "blood_volume_fraction": (0.0, 1.0, False),
    "oxygen_saturation": (0.0, 1.0, False),
    "background_absorption_per_mm": (0.0, None, False),
    "reduced_scattering_500nm_per_mm": (0.0, None, True),
    "scattering_power": (0.0, 4.0, False),
    "anisotropy": (0.0, 0.99, False),
    "refractive_index": (1.0, 2.0, False),
    "roughness": (0.001, 1.0, False),
}


def _scalars(table: dict, *, source: str, prefix: str) -> dict[str, float]:
    """The _SCALAR_FIELDS present in ``table``, each checked against its bounds (errors name ``prefix.field``)."""
    values = {}
    for field, (lo, hi, strict) in _SCALAR_FIELDS.items():
        if field in table:
            values[field] = as_float(table[field], source=source, field=f"{prefix}.{field}" if prefix else field,
                                     minimum=lo, maximum=hi, strict_min=strict)
    return values


@lru_cache(maxsize=1)
def haemoglobin_absorption_per_mm() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Whole-blood absorption (wavelength_nm (L,), mu_a HbO2 (L,), mu_a Hb (L,)) in mm^-1, Prahl's table."""
    table = load_table(HAEMOGLOBIN_FILE, ("wavelength_nm", "hbo2_per_cm_per_molar", "hb_per_cm_per_molar"))
    per_mm = math.log(10) * BLOOD_HAEMOGLOBIN_G_PER_L / HAEMOGLOBIN_G_PER_MOL / 10.0  # cm^-1 -> mm^-1
    return table.wavelength_nm.copy(), table.values[:, 0] * per_mm, table.values[:, 1] * per_mm


@dataclass(frozen=True)
class TissueOptics:
    """Optical properties of one tissue (see the module docstring for the formulas and units)."""

    name: str
    description: str = ""
    blood_volume_fraction: float = 0.0
    oxygen_saturation: float = 0.75
    background_absorption_per_mm: float = 0.0
    reduced_scattering_500nm_per_mm: float = 1.89   # Jacques 2013, average soft tissue: a = 18.9 cm^-1
    scattering_power: float = 1.286                 # Jacques 2013, average soft tissue: b = 1.286
    anisotropy: float = 0.9
    refractive_index: float = 1.4
    roughness: float = 0.1                          # GGX alpha of the wet surface
    extra_absorber_nm: tuple[float, ...] = ()       # optional tabulated absorber: wavelengths, nm ...
    extra_absorption_per_mm: tuple[float, ...] = ()  # ... and mu_a there, mm^-1
    source: str = ""

    def __post_init__(self):
        _scalars({f: getattr(self, f) for f in _SCALAR_FIELDS}, source=f"tissue {self.name!r}", prefix="")
        if self.extra_absorber_nm or self.extra_absorption_per_mm:
            check_spectrum(self.extra_absorber_nm, self.extra_absorption_per_mm, source=f"tissue {self.name!r}",
                           field="absorber")

    def with_parameters(self, **overrides) -> TissueOptics:
        """A copy with some fields changed (e.g. ``blood_volume_fraction=0.04``), validated."""
        unknown = set(overrides) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ConfigError(f"tissue {self.name!r}: unknown parameter(s) {sorted(unknown)}")
        return dataclasses.replace(self, **overrides)

    def absorption_per_mm(self, wavelength_nm) -> np.ndarray:
        """mu_a at ``wavelength_nm`` (any shape, nm), mm^-1."""
        wl = np.asarray(wavelength_nm, dtype=np.float64)
        grid, oxy, deoxy = haemoglobin_absorption_per_mm()
        s = self.oxygen_saturation
        blood = s * np.interp(wl, grid, oxy) + (1.0 - s) * np.interp(wl, grid, deoxy)
        mu_a = self.blood_volume_fraction * blood + self.background_absorption_per_mm
        if self.extra_absorber_nm:
            mu_a = mu_a + np.interp(wl, self.extra_absorber_nm, self.extra_absorption_per_mm)
        return mu_a

    def reduced_scattering_per_mm(self, wavelength_nm) -> np.ndarray:
        """mu_s' = a (lambda / 500 nm)^-b, mm^-1."""
        wl = np.asarray(wavelength_nm, dtype=np.float64)
        return self.reduced_scattering_500nm_per_mm * (wl / 500.0) ** -self.scattering_power

    def scattering_per_mm(self, wavelength_nm) -> np.ndarray:
        """mu_s = mu_s' / (1 - g), mm^-1 (the medium's scattering coefficient for the HG phase function)."""
        return self.reduced_scattering_per_mm(wavelength_nm) / (1.0 - self.anisotropy)

    @property
    def specular_reflectance(self) -> float:
        """F0 = ((n - 1) / (n + 1))^2 of the tissue-air surface."""
        return ((self.refractive_index - 1.0) / (self.refractive_index + 1.0)) ** 2

    def total_diffuse_reflectance(self, wavelength_nm) -> np.ndarray:
        """R_d of a thick slab, collimated normal incidence, index-matched boundary (adding-doubling)."""
        wl = np.atleast_1d(np.asarray(wavelength_nm, dtype=np.float64))
        mu_a, mu_s = self.absorption_per_mm(wl), self.scattering_per_mm(wl)
        albedo = mu_s / (mu_s + mu_a)
        return adding_doubling_reflectances(albedo, self.anisotropy).reshape(np.shape(wavelength_nm))

    def diffuse_reflectance_through_surface(self, wavelength_nm) -> np.ndarray:
        """Total diffuse reflectance through the F0 surface: (1 - F0)^2 R_d / (1 - F0 R_d).

        Light entering through the boundary (1 - F0) returns R_d; at the boundary (1 - F0) leaves and
        F0 is reflected back in, again and again.
        """
        r_d, f0 = self.total_diffuse_reflectance(wavelength_nm), self.specular_reflectance
        return (1.0 - f0) ** 2 * r_d / (1.0 - f0 * r_d)

    def lambertian_albedo(self, wavelength_nm) -> np.ndarray:
        """The diffuse albedo A that makes a Lambertian lobe (beside the F0 specular lobe) match the medium.

        A blend of weight F0 specular and (1 - F0) Lambertian reflects (1 - F0) A diffusely, hence
        A = ``diffuse_reflectance_through_surface`` / (1 - F0) = (1 - F0) R_d / (1 - F0 R_d).
        """
        return self.diffuse_reflectance_through_surface(wavelength_nm) / (1.0 - self.specular_reflectance)


def adding_doubling_reflectances(albedo: np.ndarray, anisotropy: float) -> np.ndarray:
    """(N,) thick-slab R_d of single-scattering albedos (rounded to 7 digits) and one anisotropy g.

    Adding-doubling costs ~10 ms a value; a tissue needs one per fibre and per material-grid
    wavelength, for every frame. So each set of values is kept on disk (slsim.cache, keyed by the
    rounded albedos, g and iadpython's version) and in the process: a frame of a known tissue and
    probe computes none.
    """
    rounded = tuple(round(float(a), 7) for a in np.ravel(albedo))
    key = hashlib.sha256(repr((rounded, float(anisotropy), _iadpython_version())).encode()).hexdigest()[:32]
    return cached_array(f"reflectance-v1/{key}.npy",
                        lambda: np.array([_adding_doubling_reflectance(a, anisotropy) for a in rounded]),
                        shape=(len(rounded),))


@lru_cache(maxsize=1)
def _iadpython_version() -> str:
    return metadata.version("iadpython")


@lru_cache(maxsize=4096)
def _adding_doubling_reflectance(albedo: float, anisotropy: float) -> float:
    import iadpython

    sample = iadpython.Sample(a=albedo, b=THICK_SLAB_OPTICAL_DEPTH, g=anisotropy, n=1.0, n_above=1.0,
                              n_below=1.0, quad_pts=16)
    return float(sample.rt()[0])


def check_spectrum(wavelength_nm, values, *, source: str, field: str) -> tuple[np.ndarray, np.ndarray]:
    """Validate a tabulated optical-property spectrum: it must cover the rendered range without gaps.

    Raises ConfigError naming ``source: field`` for: unequal lengths, non-increasing wavelengths,
    a step over MAX_SPECTRUM_STEP_NM (a gap), not covering 380-780 nm (a medium's spectrum must cover
    the film's whole range), or a negative / non-finite value.
    """
    try:
        wl = np.asarray(wavelength_nm, dtype=np.float64)
        v = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{source}: {field}: expected lists of numbers ({exc})") from exc
    if wl.ndim != 1 or wl.shape != v.shape or wl.size < 2:
        raise ConfigError(f"{source}: {field}: expected wavelength_nm and values of the same length >= 2, "
                          f"got {wl.size} and {v.size}")
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        i = int(np.flatnonzero(~np.isfinite(v) | (v < 0))[0])
        raise ConfigError(f"{source}: {field}: expected finite values >= 0, got {v[i]!r} at {wl[i]:g} nm")
    steps = np.diff(wl)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0))
        raise ConfigError(f"{source}: {field}.wavelength_nm: expected increasing wavelengths, got "
                          f"{wl[i + 1]:g} after {wl[i]:g}")
    if np.any(steps > MAX_SPECTRUM_STEP_NM):
        i = int(np.argmax(steps > MAX_SPECTRUM_STEP_NM))
        raise ConfigError(f"{source}: {field}.wavelength_nm: gap from {wl[i]:g} to {wl[i + 1]:g} nm "
                          f"(expected steps <= {MAX_SPECTRUM_STEP_NM:g} nm)")
    if wl[0] > WAVELENGTH_MIN_NM or wl[-1] < WAVELENGTH_MAX_NM:
        raise ConfigError(f"{source}: {field}.wavelength_nm: expected to cover the rendered range "
                          f"{WAVELENGTH_MIN_NM:g}-{WAVELENGTH_MAX_NM:g} nm, got {wl[0]:g}-{wl[-1]:g} nm")
    return wl, v


def tissue_from_dict(data: dict, *, source: str) -> TissueOptics:
    """Build a TissueOptics from a parsed preset file (``[provenance]``, ``[tissue]``, optional ``[absorber]``)."""
    check_keys(data, source=source, section="", required=("tissue",), optional=("provenance", "absorber"))
    table = data["tissue"]
    check_keys(table, source=source, section="tissue", required=("name",),
               optional=("description", *_SCALAR_FIELDS))
    values = _scalars(table, source=source, prefix="tissue")
    if "absorber" in data:
        absorber = data["absorber"]
        check_keys(absorber, source=source, section="absorber", required=("wavelength_nm", "absorption_per_mm"))
        wl, mu = check_spectrum(absorber["wavelength_nm"], absorber["absorption_per_mm"], source=source,
                                field="absorber")
        values["extra_absorber_nm"], values["extra_absorption_per_mm"] = tuple(wl), tuple(mu)
    prov = data.get("provenance", {})
    return TissueOptics(name=str(table["name"]), description=str(table.get("description", "")),
                        source=str(prov.get("source", source)), **values)


def preset_names() -> list[str]:
    """Names of the shipped presets (files in ``tissues/``)."""
    return sorted(p.stem for p in TISSUES_DIR.glob("*.toml"))


def load_tissue(name_or_path: str | Path) -> TissueOptics:
    """A shipped preset by name (``"bowel_mucosa_porcine"``) or a user preset TOML file."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = TISSUES_DIR / f"{name_or_path}.toml"
        if not path.is_file():
            raise ConfigError(f"tissue preset {str(name_or_path)!r}: unknown (shipped presets: "
                              f"{', '.join(preset_names())}; or give a .toml file)")
    data = read_toml(path, what="tissue preset file")
    if path.parent == TISSUES_DIR:
        read_provenance(path)  # shipped presets must say where their numbers come from
    return tissue_from_dict(data, source=str(path))


@dataclass(frozen=True)
class Material:
    """What a shape is made of: a grey Lambertian paint (``albedo``) or a tissue with a subsurface mode.

    subsurface: ``volumetric`` (a homogeneous medium inside the shape, Mitsuba volpath: the reference),
    ``diffusion`` (the medium's radial profile applied to each beam's footprint: fast), or ``none``
    (Lambertian with the tissue's total diffuse albedo). Tissues also reflect specularly (F0, GGX).
    """

    albedo: float | None = None
    tissue: TissueOptics | None = None
    subsurface: str = "diffusion"

    def __post_init__(self):
        if (self.albedo is None) == (self.tissue is None):
            raise ConfigError("material: expected either a grey albedo or a tissue, not both or neither")
        if self.subsurface not in SUBSURFACE_MODES:
            raise ConfigError(f"material.subsurface: expected one of {', '.join(SUBSURFACE_MODES)}, "
                              f"got {self.subsurface!r}")

    @property
    def needs_medium(self) -> bool:
        """True when the shape must be a closed (watertight) volume holding a medium."""
        return self.tissue is not None and self.subsurface == "volumetric"


def material_from_value(value, *, source: str, field: str) -> Material:
    """A scene's ``material``: a preset name / TOML path, or a table ``{preset, subsurface, <overrides>}``."""
    if isinstance(value, str):
        value = {"preset": value}
    if not isinstance(value, dict):
        raise ConfigError(f"{source}: {field}: expected a preset name or a table, got {value!r}")
    check_keys(value, source=source, section=field, required=("preset",), optional=("subsurface", *_SCALAR_FIELDS))
    try:
        tissue = load_tissue(value["preset"])
    except InputError as exc:
        raise ConfigError(f"{source}: {field}.preset: {exc}") from exc
    overrides = _scalars(value, source=source, prefix=field)
    subsurface = value.get("subsurface", "diffusion")
    if subsurface not in SUBSURFACE_MODES:
        raise ConfigError(f"{source}: {field}.subsurface: expected one of {', '.join(SUBSURFACE_MODES)}, "
                          f"got {subsurface!r}")
    return Material(tissue=tissue.with_parameters(**overrides), subsurface=subsurface)
