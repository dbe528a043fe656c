"""The Mitsuba 3 scene of a frame: the probe as one emitter plugin, materials and media, meshes,
the white light and the integrator (``build_scene``).

* ``ProjectorEmitter``: one delta-position emitter for the whole probe. For a direction it finds the
  nearest beam on the hexagonal tangent-plane lattice analytically (``BeamLattice``) and returns
  that fibre's spectrum times the beam profile (no 127-light selection variance).
* ``material_dicts``: a grey paint or a tissue in each subsurface mode as Mitsuba BSDF / medium dicts.
* the baseline emitter ``"spots"``: 127 built-in ``spot`` emitters.

Import this module only after ``slsim.backend.select_variant()`` (its classes derive from the
variant's Mitsuba types); the variant is chosen once per process. slsim's Mitsuba code lives here,
in slsim.render (the estimators) and in slsim.meters (reference measurements).
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from slio.validate import ConfigError
from slsim.grid import WAVELENGTH_BINS, WAVELENGTH_GRID_NM, WAVELENGTH_MAX_NM, WAVELENGTH_MIN_NM, WAVELENGTH_STEP_NM
from slsim.projector import N_RINGS, Projector
from slsim.scene import Rig, Scene
from slsim.settings import RenderSettings
from slsim.spectra import load_white_light
from slsim.tissue import Material, TissueOptics


# ------------------------------------------------------------------------------------------------
# The projector emitter
# ------------------------------------------------------------------------------------------------
_SQRT3_2 = float(np.sqrt(3) / 2)


def lerp_table(table: mi.Float, row: mi.UInt32, wavelength: mi.Float, active: mi.Bool) -> mi.Float:
    """Linear interpolation of grid-tabulated rows (row * L + j) at ``wavelength`` nm; 0 off the grid."""
    pos = (wavelength - WAVELENGTH_MIN_NM) / WAVELENGTH_STEP_NM
    active = active & (pos >= 0) & (pos <= WAVELENGTH_BINS)
    j = mi.UInt32(dr.clip(dr.floor(pos), 0, WAVELENGTH_BINS - 1))
    frac = pos - mi.Float(j)
    base = row * (WAVELENGTH_BINS + 1) + j
    lo = dr.gather(mi.Float, table, base, active)
    hi = dr.gather(mi.Float, table, base + 1, active)
    return dr.select(active, dr.fma(frac, hi - lo, lo), 0.0)


class BeamLattice:
    """The probe's beams as drjit data: pose, hexagonal tangent-plane lattice and fibre spectra."""

    def __init__(self, projector: Projector, rig: Rig):
        R = rig.rotation
        self.centre = mi.Point3f(*(float(v) for v in rig.centre_mm))
        self.axes = [mi.Vector3f(*(float(v) for v in R[:, k])) for k in range(3)]
        self.pitch = float(projector.angular_pitch)
        self.inv_support2 = float(1.0 / projector.support_radius**2)
        self.inv_norm = float(1.0 / projector.profile_norm)
        self.lattice = mi.Int32(projector.lattice_table)
        # pupil aberration: each beam leaves from the axis at its own z (Projector.beam_origin_z_mm)
        self.origin_z = None if projector.is_central else mi.Float(projector.beam_origin_z_mm.astype(np.float32))
        powered = np.where(projector.fibre_power_w > 0, np.arange(len(projector.fibre_power_w)), -1)
        self.powered = mi.Int32(powered.astype(np.int32))
        self.spectra = mi.Float(projector.fibre_spectra_w_per_nm.astype(np.float32).ravel())

    def _lattice_point(self, tx: mi.Float, ty: mi.Float, active: mi.Bool):
        """Tangent-plane point -> (q, r, active): the nearest lattice point by cube rounding of axial
        coordinates (as projector.xy_to_nearest_axial), active where it lies inside the hexagon."""
        r_f = ty / (self.pitch * _SQRT3_2)
        q_f = tx / self.pitch - 0.5 * r_f
        s_f = -q_f - r_f
        q, r, s = dr.round(q_f), dr.round(r_f), dr.round(s_f)
        dq, dr_, ds = dr.abs(q - q_f), dr.abs(r - r_f), dr.abs(s - s_f)
        fix_q = (dq > dr_) & (dq > ds)
        fix_r = ~fix_q & (dr_ > ds)
        q = dr.select(fix_q, -r - s, q)
        r = dr.select(fix_r, -q - s, r)
        return q, r, active & (dr.abs(q) <= N_RINGS) & (dr.abs(r) <= N_RINGS) & (dr.abs(q + r) <= N_RINGS)

    @staticmethod
    def _index(q: mi.Float, r: mi.Float) -> mi.UInt32:
        """Index of lattice point (q, r) in ``lattice`` (Projector.lattice_table)."""
        return mi.UInt32(q + N_RINGS) + (2 * N_RINGS + 1) * mi.UInt32(r + N_RINGS)

    def nearest_beam(self, direction: mi.Vector3f, active: mi.Bool, within_support: bool = True):
        """World direction from the beam origin (``origin_for``; any length) -> (fibre id, rho^2, valid).

        The nearest point of the hexagonal tangent-plane lattice by cube rounding of axial
        coordinates; rho is the offset from that beam's axis over the support radius. valid: a
        powered fibre is nearest and, with ``within_support``, the direction lies inside its beam.
        """
        lx, ly, lz = (dr.dot(direction, a) for a in self.axes)
        active = active & (lz > 1e-6 * dr.norm(direction))
        tx, ty = lx / lz, ly / lz
        q, r, active = self._lattice_point(tx, ty, active)
        fibre = dr.gather(mi.Int32, self.lattice, self._index(q, r), active)
        active &= fibre >= 0
        fibre = dr.gather(mi.Int32, self.powered, mi.UInt32(dr.select(active, fibre, 0)), active)
        active &= fibre >= 0
        ox = tx - self.pitch * (q + 0.5 * r)
        oy = ty - self.pitch * _SQRT3_2 * r
        rho2 = (ox * ox + oy * oy) * self.inv_support2
        return fibre, rho2, (active & (rho2 < 1.0)) if within_support else active

    def origin_for(self, p: mi.Point3f, active: mi.Bool) -> mi.Point3f:
        """Where the light reaching world points ``p`` leaves the probe: the projector centre, or with
        pupil aberration the origin of the beam nearest ``p`` seen from the origin of the beam nearest
        it seen from the centre (the first two of Projector.beam_of_points' three lookups;
        ``nearest_beam`` of ``p`` minus this origin is the third)."""
        if self.origin_z is None:
            return self.centre
        lx, ly, lz = (dr.dot(mi.Vector3f(p - self.centre), a) for a in self.axes)
        z0 = mi.Float(0.0)
        for _ in range(2):
            depth = lz - z0
            ok = active & (depth > 1e-6 * dr.abs(lz) + 1e-6)
            q, r, ok = self._lattice_point(lx / depth, ly / depth, ok)
            fibre = dr.gather(mi.Int32, self.lattice, self._index(q, r), ok)
            ok &= fibre >= 0
            z0 = dr.select(ok, dr.gather(mi.Float, self.origin_z, mi.UInt32(dr.select(ok, fibre, 0)), ok), 0.0)
        return self.centre + self.axes[2] * z0

    def intensity(self, direction: mi.Vector3f, wavelengths: mi.Spectrum, active: mi.Bool) -> mi.Spectrum:
        """I(d, lambda) in W/(sr nm) for unit world directions leaving the beam origin (``origin_for``).

        I = S_i(lambda) f(rho) / (norm cos^3 theta), as ``Projector.intensity_w_per_sr_nm``.
        """
        fibre, rho2, active = self.nearest_beam(direction, active)
        cos_theta = dr.dot(direction, self.axes[2])
        profile = dr.square(1.0 - rho2) * self.inv_norm / (cos_theta * cos_theta * cos_theta)
        row = mi.UInt32(dr.select(active, fibre, 0))
        values = [lerp_table(self.spectra, row, wavelengths[k], active) for k in range(4)]
        return mi.Spectrum(*values) * dr.select(active, profile, 0.0)


class ProjectorEmitter(mi.Emitter):
    """The probe as one Mitsuba emitter: 127 narrow beams from the projector centre (with pupil
    aberration each from its own point on the axis, BeamLattice.origin_for)."""

    def __init__(self, props: mi.Properties, projector: Projector | None = None, rig: Rig | None = None):
        super().__init__(props)
        self.m_flags = mi.EmitterFlags.DeltaPosition
        self.beams = BeamLattice(projector or Projector(), rig or Rig())

    def sample_direction(self, it, sample, active=True):
        ds = dr.zeros(mi.DirectionSample3f)
        origin = self.beams.origin_for(it.p, mi.Bool(active))
        to_emitter = mi.Vector3f(origin - it.p)
        dist2 = dr.squared_norm(to_emitter)
        ds.dist = dr.sqrt(dist2)
        ds.d = to_emitter / ds.dist
        ds.p = origin
        ds.time = it.time
        ds.pdf = 1.0
        ds.delta = True
        ds.emitter = mi.EmitterPtr(self)
        weight = self.beams.intensity(-ds.d, it.wavelengths, mi.Bool(active)) / dist2
        return ds, weight

    def pdf_direction(self, it, ds, active=True):
        return mi.Float(0.0)

    def eval(self, si, active=True):
        return mi.Spectrum(0.0)  # a delta light cannot be hit

    def sample_ray(self, time, sample1, sample2, sample3, active=True):
        raise NotImplementedError("ProjectorEmitter supports camera-side integrators (path, volpath) only")

    def to_string(self):
        return "ProjectorEmitter[127 beams]"


def register_plugins() -> None:
    """Register ``slsim_projector`` (default probe and rig) with Mitsuba; idempotent."""
    mi.register_emitter("slsim_projector", lambda props: ProjectorEmitter(props))


# ------------------------------------------------------------------------------------------------
# Scene assembly: materials, media, lights
# ------------------------------------------------------------------------------------------------
#: Media and albedo spectra are tabulated on this grid; it covers the film's whole range (volpath
#: returns NaN for a wavelength outside a medium's spectrum).
MATERIAL_GRID_NM = np.arange(WAVELENGTH_MIN_NM, WAVELENGTH_MAX_NM + 1e-9, 5.0)


#: Media: path length cap chosen so that the largest single-scattering albedo a gives a^depth < this.
_VOLUMETRIC_TRUNCATION = 1e-3


#: The endoscope's white light: a point source beside the lens (camera frame, mm).
WHITE_LIGHT_POSITION_MM = (0.0, -3.0, 0.0)


def _irregular(values: np.ndarray) -> dict:
    return {"type": "irregular", "wavelengths": ",".join(f"{w:g}" for w in MATERIAL_GRID_NM),
            "values": ",".join(f"{v:.7g}" for v in values)}


def _specular_lobe(tissue: TissueOptics, weight: float = 1.0) -> dict:
    """The wet surface's GGX reflection, scaled by ``weight`` (a mirror-white conductor lobe)."""
    return {"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha": tissue.roughness,
            "specular_reflectance": {"type": "uniform", "value": weight}}


def material_dicts(material: Material, *, broad_light: bool = False) -> tuple[dict, dict | None]:
    """Mitsuba BSDF dict and interior medium dict (or None) of a material.

    grey: two-sided Lambertian. Tissue, ``none``: F0 specular + (1 - F0) Lambertian with
    ``lambertian_albedo``; ``diffusion``: the F0 specular lobe only (the estimator adds the
    subsurface light of the projector's beams), or, with ``broad_light`` (the white light alone),
    as ``none``: under broad illumination the radial profile integrates out to the same albedo;
    ``volumetric``: an index-matched (null) boundary blended with the F0 specular
    lobe, and a homogeneous medium (mu_t in mm^-1, single-scattering albedo, HG phase) inside.
    """
    if material.tissue is None:
        return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "uniform",
                                                                                "value": material.albedo}}}, None
    tissue = material.tissue
    f0 = tissue.specular_reflectance
    if material.subsurface == "none" or (material.subsurface == "diffusion" and broad_light):
        diffuse = {"type": "diffuse", "reflectance": _irregular(tissue.lambertian_albedo(MATERIAL_GRID_NM))}
        return {"type": "twosided", "bsdf": {"type": "blendbsdf", "weight": f0, "bsdf_0": diffuse,
                                             "bsdf_1": _specular_lobe(tissue)}}, None
    if material.subsurface == "diffusion" and not broad_light:
        return {"type": "twosided", "bsdf": _specular_lobe(tissue, f0)}, None
    mu_a, mu_s = tissue.absorption_per_mm(MATERIAL_GRID_NM), tissue.scattering_per_mm(MATERIAL_GRID_NM)
    medium = {"type": "homogeneous", "sigma_t": _irregular(mu_a + mu_s), "albedo": _irregular(mu_s / (mu_a + mu_s)),
              "phase": {"type": "hg", "g": tissue.anisotropy}}
    return {"type": "blendbsdf", "weight": f0, "bsdf_0": {"type": "null"}, "bsdf_1": _specular_lobe(tissue)}, medium


def volumetric_max_depth(scene: Scene, settings: RenderSettings) -> int:
    """Path vertex cap for media: ``settings.volumetric_max_depth`` or the depth at which the most
    scattering medium's albedo^depth falls below _VOLUMETRIC_TRUNCATION. Russian roulette is off: with
    the throughput weighted by the albedo the cap already ends the paths, and one run with volpath's
    roulette (2^16 paths, albedo 0.99, g 0.9) read a thick slab 5 % low (not re-examined)."""
    if settings.volumetric_max_depth is not None:
        return settings.volumetric_max_depth
    return depth_for_albedo(max(float(np.max(single_scattering_albedo(s.material.tissue, MATERIAL_GRID_NM)))
                                 for s in scene.shapes if s.material.needs_medium))


def single_scattering_albedo(tissue: TissueOptics, wavelength_nm) -> np.ndarray:
    mu_s = tissue.scattering_per_mm(wavelength_nm)
    return mu_s / (mu_s + tissue.absorption_per_mm(wavelength_nm))


def depth_for_albedo(albedo: float) -> int:
    """Path vertex cap at which albedo^depth < _VOLUMETRIC_TRUNCATION (64 .. 200 000)."""
    return int(np.clip(np.ceil(np.log(_VOLUMETRIC_TRUNCATION) / np.log(albedo)), 64, 200_000))


def _mitsuba_mesh(name: str, mesh, material: Material, smooth: bool, broad_light: bool) -> mi.Mesh:
    bsdf, medium = material_dicts(material, broad_light=broad_light)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    if medium is not None:
        props["interior"] = mi.load_dict(medium)
    m = mi.Mesh(name, len(mesh.vertices), len(mesh.faces), props=props, has_vertex_normals=smooth)
    params = mi.traverse(m)
    params["vertex_positions"] = mi.Float(np.asarray(mesh.vertices, dtype=np.float32).ravel())
    params["faces"] = mi.UInt32(np.asarray(mesh.faces, dtype=np.uint32).ravel())
    if smooth:
        params["vertex_normals"] = mi.Float(np.asarray(mesh.vertex_normals, dtype=np.float32).ravel())
    params.update()
    return m


def white_light(settings: RenderSettings) -> dict:
    """The endoscope light: an isotropic point source, I(lambda) = P s(lambda) / (4 pi int s), W/(sr nm)."""
    sd = load_white_light()
    density = np.interp(MATERIAL_GRID_NM, sd.wavelength_nm, sd.column("relative_power"))
    density = density / np.trapezoid(density, MATERIAL_GRID_NM) * settings.white_light_power_w / (4 * np.pi)
    return {"type": "point", "position": list(WHITE_LIGHT_POSITION_MM), "intensity": _irregular(density)}


def _spot_emitters(projector: Projector, rig: Rig) -> dict:
    """The baseline: 127 built-in ``spot`` emitters with the same axes, spectra and beam size."""
    emitters = {}
    directions = projector.beam_direction @ rig.rotation.T
    cutoff = float(np.degrees(np.arctan(projector.support_radius)))
    keep = np.flatnonzero(projector.fibre_spectra_w_per_nm.max(axis=0) > 0)
    grid = WAVELENGTH_GRID_NM[keep[0]:keep[-1] + 1:10]  # 1 nm is ample for the baseline
    for i, d in enumerate(directions):
        if projector.fibre_power_w[i] <= 0:
            continue
        values = np.interp(grid, WAVELENGTH_GRID_NM, projector.fibre_spectra_w_per_nm[i]) / projector.profile_norm
        up = [0.0, 1.0, 0.0] if abs(d[1]) < 0.9 else [1.0, 0.0, 0.0]
        emitters[f"spot{i:03d}"] = {
            "type": "spot", "cutoff_angle": cutoff, "beam_width": 0.5 * cutoff,
            "to_world": mi.ScalarTransform4f().look_at(origin=rig.centre_mm.tolist(),
                                                       target=(rig.centre_mm + d).tolist(), up=up),
            "intensity": {"type": "irregular", "wavelengths": ",".join(f"{w:.2f}" for w in grid),
                          "values": ",".join(f"{v:.6g}" for v in values)},
        }
    return emitters


def build_scene(scene: Scene, projector: Projector, settings: RenderSettings,
                sensor: dict | None = None) -> tuple[mi.Scene, list]:
    """The Mitsuba scene: meshes, lights, integrator (path; volpath with media). Returns (scene, keep-alive)."""
    keep_alive = []
    if any(s.material.needs_medium for s in scene.shapes):
        depth = volumetric_max_depth(scene, settings)
        integrator = {"type": "volpath", "max_depth": depth, "rr_depth": depth}
    else:
        integrator = {"type": "path", "max_depth": settings.max_depth}
    d = {"type": "scene", "integrator": integrator}
    for i, shape in enumerate(scene.shapes):  # keys name the shapes: DiffusionTerm reads them back
        d[f"shape{i:02d}"] = _mitsuba_mesh(shape.name, shape.mesh, shape.material, shape.smooth,
                                           broad_light=settings.illumination == "white")
    if settings.illumination != "white":
        if settings.emitter == "projector":
            emitter = ProjectorEmitter(mi.Properties(), projector, scene.rig)
            keep_alive.append(emitter)
            d["projector"] = emitter
        elif projector.is_central:
            d.update(_spot_emitters(projector, scene.rig))
        else:
            raise ConfigError(f"render.emitter = {settings.emitter!r}: the 127 spot emitters all sit at the "
                              f"projector centre; a probe with grin_pupil_aberration_mm needs emitter = 'projector'")
    if settings.illumination != "sl":
        d["white_light"] = white_light(settings)
    if sensor is not None:
        d["sensor"] = sensor
    return mi.load_dict(d), keep_alive
