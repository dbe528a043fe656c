"""Measurements with Mitsuba's volumetric path tracer: the physical reference the faster tissue
models are validated against (tests and benchmarks/subsurface.py), independent of the frame renderer.

``thick_slab_reflectance``: a thick slab's total diffuse reflectance under collimated normal
incidence (compared with adding-doubling); ``spot_energy_fraction``: the share of a pencil beam's
diffuse exitance within a radius (compared with the diffusion profiles). Import after
``slsim.backend.select_variant()``.
"""
from __future__ import annotations

import mitsuba as mi
import numpy as np

from slsim.mitsuba_scene import depth_for_albedo, material_dicts, single_scattering_albedo
from slsim.tissue import Material, TissueOptics


def _meter_film(wavelength_nm: float) -> dict:
    """A 1 x 1 spectral film responding in +-0.05 nm around ``wavelength_nm`` (monochromatic paths)."""
    band = f"{wavelength_nm - 0.05:g},{wavelength_nm:g},{wavelength_nm + 0.05:g}"
    return {"type": "specfilm", "width": 1, "height": 1, "rfilter": {"type": "box"},
            "c0": {"type": "irregular", "wavelengths": band, "values": "1,1,1"}}


def thick_slab_reflectance(tissue: TissueOptics, wavelength_nm: float, *, samples: int = 1 << 16,
                           boundary: str = "matched", seed: int = 0) -> float:
    """Total reflectance of a thick slab of ``tissue`` in ``volumetric`` mode, collimated normal incidence.

    A directional light of unit irradiance falls on a 10 m wide, 1 m thick box holding the
    tissue's medium; an irradiance meter facing the slab (transparent to the light) measures the
    exitance in a +-0.05 nm band around ``wavelength_nm`` (monochromatic paths, see
    _FibreEstimator), divided by that of a white Lambertian slab.
    boundary "matched": a pure index-matched (null) boundary, the case adding-doubling with n = 1
    computes; "material": the volumetric material's own boundary (with its F0 specular term).
    """
    if boundary not in ("matched", "material"):
        raise ValueError(f"boundary: expected 'matched' or 'material', got {boundary!r}")

    def meter_reading(bsdf: dict, medium: dict | None, depth: int) -> float:
        slab = {"type": "cube", "bsdf": bsdf,
                "to_world": mi.ScalarTransform4f().translate([0, 0, -500]).scale([5000, 5000, 500])}
        if medium is not None:
            slab["interior"] = medium
        scene = mi.load_dict({
            "type": "scene", "integrator": {"type": "volpath", "max_depth": depth, "rr_depth": depth},
            "light": {"type": "directional", "direction": [0, 0, -1], "irradiance": 1.0},
            "slab": slab,
            "meter": {"type": "rectangle", "bsdf": {"type": "null"},
                      "to_world": mi.ScalarTransform4f().translate([0, 0, 1]).scale([10, 10, 1]).rotate([1, 0, 0], 180),
                      "sensor": {"type": "irradiancemeter", "film": _meter_film(wavelength_nm),
                                 "sampler": {"type": "independent", "sample_count": 1}}}})
        return float(np.asarray(mi.render(scene, spp=samples, seed=seed)).ravel()[0])

    material = Material(tissue=tissue, subsurface="volumetric")
    bsdf, medium = material_dicts(material)
    if boundary == "matched":
        bsdf = {"type": "null"}
    depth = depth_for_albedo(float(single_scattering_albedo(tissue, wavelength_nm)))
    white = meter_reading({"type": "diffuse", "reflectance": {"type": "uniform", "value": 1.0}}, None, 4)
    return meter_reading(bsdf, medium, depth) / white


def spot_energy_fraction(tissue: TissueOptics, wavelength_nm: float, radius_mm: float, *, samples: int = 1 << 13,
                         seed: int = 0) -> float:
    """Fraction of a normally incident pencil beam's power that leaves a thick slab of ``tissue`` within
    ``radius_mm`` of the entry point, ``volumetric`` mode, index-matched boundary.

    Measured the reciprocal way, which a point-like beam cannot be (a camera path must find the
    beam's 0.1 mm footprint by chance): by reciprocity, the radiance leaving the entry point along the
    normal, under a Lambertian emitter of unit radiance covering the disc of ``radius_mm`` (laid just
    above the surface), equals that fraction. A radiance meter just inside the surface looks down the
    normal; next-event estimation to the area light does the rest. The scene is built in units of the
    mean free path (the medium's ``scale`` = 1 / mu_t): in millimetres, the 1e-3 mm offsets beside a
    slab metres wide were below float32 resolution and spread the measured profile several-fold.
    """
    mu_a, mu_s = float(tissue.absorption_per_mm(wavelength_nm)), float(tissue.scattering_per_mm(wavelength_nm))
    mfp_mm = 1.0 / (mu_a + mu_s)
    depth = depth_for_albedo(mu_s / (mu_a + mu_s))
    _, medium = material_dicts(Material(tissue=tissue, subsurface="volumetric"))
    medium["scale"] = mfp_mm  # sigma_t = 1 per unit length at this wavelength
    radius = min(radius_mm / mfp_mm, 2e3)  # a slab 5e3 mfp wide and 2e3 deep: semi-infinite to the light

    def meter_scene(disc_radius: float, *, inside: bool) -> mi.Scene:
        d = {"type": "scene", "integrator": {"type": "volpath", "max_depth": depth, "rr_depth": depth},
             "light": {"type": "disk", "emitter": {"type": "area", "radiance": 1.0},
                       "bsdf": {"type": "diffuse", "reflectance": 0.0},
                       "to_world": mi.ScalarTransform4f().translate([0, 0, 1e-2]).scale([disc_radius, disc_radius, 1])
                       .rotate([1, 0, 0], 180)},
             "meter": {"type": "radiancemeter", "origin": [0, 0, -1e-2], "direction": [0, 0, -1 if inside else 1],
                       "film": _meter_film(wavelength_nm),
                       "sampler": {"type": "independent", "sample_count": 1}}}
        if inside:
            d["tissue"] = medium
            d["slab"] = {"type": "cube", "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "tissue"},
                         "to_world": mi.ScalarTransform4f().translate([0, 0, -1e3]).scale([2.5e3, 2.5e3, 1e3])}
            d["meter"]["medium"] = {"type": "ref", "id": "tissue"}
        return mi.load_dict(d)

    reading = float(np.asarray(mi.render(meter_scene(radius, inside=True), spp=samples, seed=seed)).ravel()[0])
    # calibration: the same meter looking up at the emitter, no slab
    white = float(np.asarray(mi.render(meter_scene(1.0, inside=False), spp=16)).ravel()[0])
    return reading / white
