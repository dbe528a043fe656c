"""Mitsuba 3 spectral rendering of the probe's spot pattern (all Mitsuba code of slsim lives here).

* ``ProjectorEmitter``: one delta-position emitter for the whole probe. For a direction it finds the
  nearest beam on the hexagonal tangent-plane lattice analytically and returns that fibre's
  spectrum times the beam profile (no 127-light selection variance).
* Spectral estimator ``"fibre"`` (default): each camera ray is intersected with the scene first;
  if its primary hit lies inside a beam, 3 of its 4 wavelengths are drawn from that fibre's
  spectrum and 1 from a defensive density (projector emission + film sensitivity), weighted by
  the mixture pdf (balance heuristic); each channel is estimated as L(lambda) F_c(lambda) /
  p(lambda). Unbiased for any scene; noise drops by orders of magnitude because paths land inside
  the 0.5-5 nm fibre bands. Rays are generated here (OpenCV pinhole with Brown-Conrady
  distortion), and ``integrator.sample`` of Mitsuba's ``path`` integrator does the transport.
* Estimator ``"film"``: Mitsuba's own ``specfilm`` wavelength sampling through ``mi.render`` (the
  baseline), and emitter ``"spots"``: 127 built-in ``spot`` emitters (the other baseline).

Import this module only after ``slsim.backend.select_variant()`` (its classes derive from the
variant's Mitsuba types); the variant is chosen once per process.

Output: (H, W, C) float32 linear band-integrated radiance, sum_lambda L(lambda) F_c(lambda) dlambda,
in W / (mm^2 sr), channels in filter-set (band) order.
"""
from __future__ import annotations

from dataclasses import replace

import drjit as dr
import mitsuba as mi
import numpy as np

from slio.filters import FilterSet
from slio.progress import Progress
from slio.validate import ConfigError
from slsim.camera import UNDISTORT_ITERATIONS, CameraConfig
from slsim.diffusion import beam_profiles
from slsim.grid import WAVELENGTH_GRID_NM, WAVELENGTH_MAX_NM, WAVELENGTH_MIN_NM, WAVELENGTH_STEP_NM, on_grid
from slsim.projector import N_RINGS, Projector
from slsim.scene import Rig, Scene
from slsim.settings import RenderSettings
from slsim.spectra import load_white_light
from slsim.tissue import Material, TissueOptics

_N_BINS = WAVELENGTH_GRID_NM.size - 1
_DEFENSIVE_ROW = 127  # row of the defensive distribution in the sampling tables
_SQRT3_2 = float(np.sqrt(3) / 2)


# ------------------------------------------------------------------------------------------------
# The projector emitter
# ------------------------------------------------------------------------------------------------
def _lerp_table(table: mi.Float, row: mi.UInt32, wavelength: mi.Float, active: mi.Bool) -> mi.Float:
    """Linear interpolation of grid-tabulated rows (row * L + j) at ``wavelength`` nm; 0 off the grid."""
    pos = (wavelength - WAVELENGTH_MIN_NM) / WAVELENGTH_STEP_NM
    active = active & (pos >= 0) & (pos <= _N_BINS)
    j = mi.UInt32(dr.clip(dr.floor(pos), 0, _N_BINS - 1))
    frac = pos - mi.Float(j)
    base = row * (_N_BINS + 1) + j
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
        powered = np.where(projector.fibre_power_w > 0, np.arange(len(projector.fibre_power_w)), -1)
        self.powered = mi.Int32(powered.astype(np.int32))
        self.spectra = mi.Float(projector.fibre_spectra_w_per_nm.astype(np.float32).ravel())

    def nearest_beam(self, direction: mi.Vector3f, active: mi.Bool, within_support: bool = True):
        """World direction from the projector centre (any length) -> (fibre id, rho^2, valid).

        The nearest point of the hexagonal tangent-plane lattice by cube rounding of axial
        coordinates; rho is the offset from that beam's axis over the support radius. valid: a
        powered fibre is nearest and, with ``within_support``, the direction lies inside its beam.
        """
        lx, ly, lz = (dr.dot(direction, a) for a in self.axes)
        active = active & (lz > 1e-6 * dr.norm(direction))
        tx, ty = lx / lz, ly / lz
        r_f = ty / (self.pitch * _SQRT3_2)
        q_f = tx / self.pitch - 0.5 * r_f
        s_f = -q_f - r_f
        q, r, s = dr.round(q_f), dr.round(r_f), dr.round(s_f)
        dq, dr_, ds = dr.abs(q - q_f), dr.abs(r - r_f), dr.abs(s - s_f)
        fix_q = (dq > dr_) & (dq > ds)
        fix_r = ~fix_q & (dr_ > ds)
        q = dr.select(fix_q, -r - s, q)
        r = dr.select(fix_r, -q - s, r)
        active &= (dr.abs(q) <= N_RINGS) & (dr.abs(r) <= N_RINGS) & (dr.abs(q + r) <= N_RINGS)
        index = mi.UInt32(q + N_RINGS) + (2 * N_RINGS + 1) * mi.UInt32(r + N_RINGS)
        fibre = dr.gather(mi.Int32, self.lattice, index, active)
        active &= fibre >= 0
        fibre = dr.gather(mi.Int32, self.powered, mi.UInt32(dr.select(active, fibre, 0)), active)
        active &= fibre >= 0
        ox = tx - self.pitch * (q + 0.5 * r)
        oy = ty - self.pitch * _SQRT3_2 * r
        rho2 = (ox * ox + oy * oy) * self.inv_support2
        return fibre, rho2, (active & (rho2 < 1.0)) if within_support else active

    def intensity(self, direction: mi.Vector3f, wavelengths: mi.Spectrum, active: mi.Bool) -> mi.Spectrum:
        """I(d, lambda) in W/(sr nm) for unit world directions leaving the projector centre.

        I = S_i(lambda) f(rho) / (norm cos^3 theta), as ``Projector.intensity_w_per_sr_nm``.
        """
        fibre, rho2, active = self.nearest_beam(direction, active)
        cos_theta = dr.dot(direction, self.axes[2])
        profile = dr.square(1.0 - rho2) * self.inv_norm / (cos_theta * cos_theta * cos_theta)
        row = mi.UInt32(dr.select(active, fibre, 0))
        values = [_lerp_table(self.spectra, row, wavelengths[k], active) for k in range(4)]
        return mi.Spectrum(*values) * dr.select(active, profile, 0.0)


class ProjectorEmitter(mi.Emitter):
    """The probe as one Mitsuba emitter: a point at the projector centre with 127 narrow beams."""

    def __init__(self, props: mi.Properties, projector: Projector | None = None, rig: Rig | None = None):
        super().__init__(props)
        self.m_flags = mi.EmitterFlags.DeltaPosition
        self.beams = BeamLattice(projector or Projector(), rig or Rig())

    def sample_direction(self, it, sample, active=True):
        ds = dr.zeros(mi.DirectionSample3f)
        to_emitter = mi.Vector3f(self.beams.centre - it.p)
        dist2 = dr.squared_norm(to_emitter)
        ds.dist = dr.sqrt(dist2)
        ds.d = to_emitter / ds.dist
        ds.p = self.beams.centre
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
_MATERIAL_GRID_NM = np.arange(WAVELENGTH_MIN_NM, WAVELENGTH_MAX_NM + 1e-9, 5.0)
#: Media: path length cap chosen so that the largest single-scattering albedo a gives a^depth < this.
_VOLUMETRIC_TRUNCATION = 1e-3
#: The endoscope's white light: a point source beside the lens (camera frame, mm).
WHITE_LIGHT_POSITION_MM = (0.0, -3.0, 0.0)


def _irregular(values: np.ndarray) -> dict:
    return {"type": "irregular", "wavelengths": ",".join(f"{w:g}" for w in _MATERIAL_GRID_NM),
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
        diffuse = {"type": "diffuse", "reflectance": _irregular(tissue.lambertian_albedo(_MATERIAL_GRID_NM))}
        return {"type": "twosided", "bsdf": {"type": "blendbsdf", "weight": f0, "bsdf_0": diffuse,
                                             "bsdf_1": _specular_lobe(tissue)}}, None
    if material.subsurface == "diffusion" and not broad_light:
        return {"type": "twosided", "bsdf": _specular_lobe(tissue, f0)}, None
    mu_a, mu_s = tissue.absorption_per_mm(_MATERIAL_GRID_NM), tissue.scattering_per_mm(_MATERIAL_GRID_NM)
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
    return _depth_for_albedo(max(float(np.max(_single_scattering_albedo(s.material.tissue, _MATERIAL_GRID_NM)))
                                 for s in scene.shapes if s.material.needs_medium))


def _single_scattering_albedo(tissue: TissueOptics, wavelength_nm) -> np.ndarray:
    mu_s = tissue.scattering_per_mm(wavelength_nm)
    return mu_s / (mu_s + tissue.absorption_per_mm(wavelength_nm))


def _depth_for_albedo(albedo: float) -> int:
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
    density = np.interp(_MATERIAL_GRID_NM, sd.wavelength_nm, sd.column("relative_power"))
    density = density / np.trapezoid(density, _MATERIAL_GRID_NM) * settings.white_light_power_w / (4 * np.pi)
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
        else:
            d.update(_spot_emitters(projector, scene.rig))
    if settings.illumination != "sl":
        d["white_light"] = white_light(settings)
    if sensor is not None:
        d["sensor"] = sensor
    return mi.load_dict(d), keep_alive


# ------------------------------------------------------------------------------------------------
# The diffusion mode: each beam's footprint spread by the tissue's radial profile
# ------------------------------------------------------------------------------------------------
class DiffusionTerm:
    """Subsurface radiance of diffusion-mode tissue at camera-ray hits, summed over the beams.

    Beam j enters its tissue at p_j (its axis' first hit, on a diffusion-mode shape) with power
    spectrum S_j. Each fibre is narrow-band (0.5-5 nm), so its spread is evaluated at its centre
    wavelength l_j: radiance at a point x of the same shape (Lambertian exit, W/(mm^2 sr)) in
    channel c is  L_c(x) = sum_j  R_tot(l_j) P_j(|x - p_j|) Phi_jc / pi,  with Phi_jc =
    int S_j F_c dl (W), R_tot = (1 - F0)^2 R_d / (1 - F0 R_d) the total diffuse reflectance through
    the specular boundary (slsim.tissue) and P_j the unit-integral radial profile convolved with the
    beam's footprint (slsim.diffusion). Distances are Euclidean (as in dipole BSSRDF rendering);
    light entering one shape leaves only that shape; a footprint cut by an edge or a shadow is
    treated as whole; diffuse light does not light other surfaces (MODELLED ASSUMPTIONS).
    """

    def __init__(self, mscene: mi.Scene, scene: Scene, projector: Projector, filter_set: FilterSet):
        R = scene.rig.rotation
        directions = projector.beam_direction @ R.T
        origin = scene.rig.centre_mm
        rays = mi.Ray3f(mi.Point3f(*(np.full(len(directions), float(v), np.float32) for v in origin)),
                        mi.Vector3f(*(directions[:, k].astype(np.float32) for k in range(3))))
        si = mscene.ray_intersect(rays)
        meshes = {int(m.id()[5:]): m for m in mscene.shapes()}  # build_scene's keys are "shapeNN"
        shape_index = np.full(len(directions), -1)
        for i, m in meshes.items():
            shape_index[np.asarray(si.is_valid() & (si.shape == mi.ShapePtr(m)), dtype=bool)] = i
        distance = np.asarray(si.t, dtype=np.float64)
        cos_incidence = np.abs(np.einsum("kb,bk->b", np.asarray(si.n, dtype=np.float64), directions))
        tissue_of = [s.material.tissue if s.material.tissue is not None and s.material.subsurface == "diffusion"
                     else None for s in scene.shapes]
        use = np.array([i >= 0 and tissue_of[i] is not None and projector.fibre_power_w[j] > 0
                        for j, i in enumerate(shape_index)], dtype=bool)
        beams = np.flatnonzero(use)
        wl = projector.centre_wavelength_nm[beams]
        albedo, mu_t, g, r_tot = (np.empty(len(beams)) for _ in range(4))
        for k, j in enumerate(beams):
            t = tissue_of[shape_index[j]]
            mu_a, mu_s = t.absorption_per_mm(wl[k]), t.scattering_per_mm(wl[k])
            albedo[k], mu_t[k], g[k] = mu_s / (mu_s + mu_a), mu_s + mu_a, t.anisotropy
            r_tot[k] = t.diffuse_reflectance_through_surface(wl[k])
        footprint = (projector.support_radius * distance[beams]
                     / np.sqrt(np.maximum(cos_incidence[beams], 0.05)))  # area-preserving disc radius
        r_max, table = beam_profiles(albedo=albedo, anisotropy=g, extinction_per_mm=mu_t,
                                     footprint_radius_mm=footprint)
        band = np.trapezoid(projector.fibre_spectra_w_per_nm[beams][:, None, :] * filter_set.transmission[None],
                            WAVELENGTH_GRID_NM, axis=-1)  # (B, C) W per channel
        weight = r_tot[:, None] * band / np.pi
        hits = np.asarray(si.p, dtype=np.float64).T[beams] if len(beams) else np.zeros((0, 3))
        self.n_beams, self.n_channels, self.n_samples = len(beams), filter_set.n_channels, table.shape[1]
        self.entry = [mi.Float(hits[:, k].astype(np.float32)) for k in range(3)]
        self.beam_shape = mi.Int32(shape_index[beams].astype(np.int32))
        self.inv_step = mi.Float(((table.shape[1] - 1) / r_max).astype(np.float32))
        self.table = mi.Float(table.astype(np.float32).ravel())
        self.weight = mi.Float(weight.astype(np.float32).ravel())
        self.shapes = [(mi.ShapePtr(m), i) for i, m in meshes.items() if tissue_of[i] is not None]

    def radiance(self, si: mi.SurfaceInteraction3f) -> list[mi.Float]:
        """Per-channel subsurface radiance (W/(mm^2 sr)) at the hits ``si`` (0 off diffusion tissue)."""
        lane_shape = mi.Int32(-1)
        for ptr, index in self.shapes:
            lane_shape = dr.select(si.is_valid() & (si.shape == ptr), index, lane_shape)
        n, C, S = self.n_beams, self.n_channels, self.n_samples

        def cond(j, *acc):
            return j < n

        def body(j, *acc):
            same = (dr.gather(mi.Int32, self.beam_shape, j) == lane_shape) & (lane_shape >= 0)
            d = dr.norm(si.p - mi.Point3f(*(dr.gather(mi.Float, e, j) for e in self.entry)))
            x = d * dr.gather(mi.Float, self.inv_step, j)
            k = mi.UInt32(dr.clip(dr.floor(x), 0, S - 2))
            inside = same & (x < S - 1)
            base = j * S + k
            lo = dr.gather(mi.Float, self.table, base, inside)
            hi = dr.gather(mi.Float, self.table, base + 1, inside)
            profile = dr.select(inside, dr.fma(x - mi.Float(k), hi - lo, lo), 0.0)
            return (j + 1, *(a + profile * dr.gather(mi.Float, self.weight, j * C + c, inside)
                             for c, a in enumerate(acc)))

        state = dr.while_loop((dr.zeros(mi.UInt32, dr.width(si.p)), *(dr.zeros(mi.Float, dr.width(si.p))
                                                                      for _ in range(C))), cond, body)
        return list(state[1:])


# ------------------------------------------------------------------------------------------------
# The fibre-guided spectral estimator
# ------------------------------------------------------------------------------------------------
def _cumulative(mass: np.ndarray) -> np.ndarray:
    """(R, NB) bin masses -> (R, NB + 1) normalised CDFs (exactly 0 and 1 at the ends)."""
    cdf = np.concatenate([np.zeros((mass.shape[0], 1)), np.cumsum(mass, axis=1)], axis=1)
    cdf /= np.where(cdf[:, -1:] > 0, cdf[:, -1:], 1.0)
    cdf[:, -1] = np.where(cdf[:, -1] > 0, 1.0, 0.0)
    return cdf


def sampling_tables(projector: Projector, filter_set: FilterSet) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-constant wavelength pdfs on the grid's bins: (128, NB) masses and (128, NB+1) CDFs.

    Rows 0..126: each fibre's spectrum. Row 127, the defensive density: half the projector's total
    emission, half the film's summed sensitivity, so every wavelength that can carry signal has p > 0.
    """
    def bin_mass(values: np.ndarray) -> np.ndarray:
        return 0.5 * (values[..., 1:] + values[..., :-1]) * WAVELENGTH_STEP_NM

    fibre_mass = bin_mass(projector.fibre_spectra_w_per_nm)
    emission = fibre_mass.sum(axis=0)
    film = bin_mass(filter_set.transmission.sum(axis=0))
    defensive = 0.5 * emission / emission.sum() + 0.5 * film / film.sum()
    mass = np.vstack([fibre_mass / np.maximum(fibre_mass.sum(axis=1, keepdims=True), 1e-300), defensive])
    return mass, _cumulative(mass)


def _undistort(camera: CameraConfig, xd: mi.Float, yd: mi.Float) -> tuple[mi.Float, mi.Float]:
    """Normalised distorted -> undistorted coordinates: the fixed-point inverse of CameraConfig.undistort."""
    if not camera.has_distortion:
        return xd, yd
    k1, k2, p1, p2, k3 = camera.distortion
    x, y = mi.Float(xd), mi.Float(yd)
    for _ in range(UNDISTORT_ITERATIONS):
        r2 = x * x + y * y
        inv_s = 1.0 / (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))
        x, y = ((xd - 2 * p1 * x * y - p2 * (r2 + 2 * x * x)) * inv_s,
                (yd - p1 * (r2 + 2 * y * y) - 2 * p2 * x * y) * inv_s)
    return x, y


def _lattice_generator(n: int) -> int:
    """Generator of a rank-1 lattice with n points: the integer near n / golden ratio, coprime to n."""
    g = max(1, round(n / 1.6180339887))
    while np.gcd(g, n) != 1:
        g += 1
    return g


class _FibreEstimator:
    """The fibre-guided spectral estimator, run pass by pass over blocks of image rows.

    Each camera ray is first intersected with the scene; if its primary hit lies inside a beam,
    4 - defensive_wavelengths of its 4 wavelengths are drawn from that beam's fibre spectrum and
    the rest from the defensive density (all 4 elsewhere). Conditional on the ray the mixture pdf p
    is known, so L F_c / p is unbiased for every pixel and channel.
    """

    def __init__(self, mscene, camera, filter_set, projector, scene, settings):
        self.mscene, self.camera, self.settings = mscene, camera, settings
        self.beams = BeamLattice(projector, scene.rig)
        self.sl_on = settings.illumination != "white"
        self.has_media = any(s.material.needs_medium for s in scene.shapes)
        self.diffusion = (DiffusionTerm(mscene, scene, projector, filter_set)
                          if self.sl_on and any(s.material.tissue is not None and s.material.subsurface == "diffusion"
                                                for s in scene.shapes) else None)
        mass, cdf = sampling_tables(projector, filter_set)
        self.mass = mi.Float(mass.astype(np.float32).ravel())
        self.cdf = mi.Float(cdf.astype(np.float32).ravel())
        self.filters = mi.Float(filter_set.transmission.astype(np.float32).ravel())
        self.n_channels = filter_set.n_channels
        self.integrator = mscene.integrator()

    def _row_pdf(self, row: mi.UInt32, wavelength: mi.Float) -> mi.Float:
        j = mi.UInt32(dr.clip(dr.floor((wavelength - WAVELENGTH_MIN_NM) / WAVELENGTH_STEP_NM), 0, _N_BINS - 1))
        return dr.gather(mi.Float, self.mass, row * _N_BINS + j) / WAVELENGTH_STEP_NM

    def _sample_row(self, row: mi.UInt32, u: mi.Float) -> mi.Float:
        """Inverse-CDF sample of row ``row`` for uniform ``u`` (binary search over the bins)."""
        base = row * (_N_BINS + 1)
        j = mi.UInt32(0)
        step = 1 << int(np.ceil(np.log2(_N_BINS)) - 1)
        while step >= 1:
            cand = j + step
            ok = (cand < _N_BINS) & (dr.gather(mi.Float, self.cdf, base + cand, cand < _N_BINS) <= u)
            j = dr.select(ok, cand, j)
            step //= 2
        lo = dr.gather(mi.Float, self.cdf, base + j)
        hi = dr.gather(mi.Float, self.cdf, base + j + 1)
        t = dr.clip((u - lo) / dr.maximum(hi - lo, 1e-30), 0.0, 1.0)
        return WAVELENGTH_MIN_NM + WAVELENGTH_STEP_NM * (mi.Float(j) + t)

    def _camera_rays(self, rows: slice, sampler) -> tuple[mi.UInt32, mi.Vector3f]:
        """Per-lane pixel index (within the block) and unit ray direction, jittered rank-1 lattice."""
        W, spp = self.camera.width_px, self.settings.spp
        idx = dr.arange(mi.UInt32, (rows.stop - rows.start) * W * spp)
        pix = idx // spp
        k = idx - pix * spp
        kg = k * _lattice_generator(spp)
        jitter = sampler.next_2d()
        sx = (mi.Float(k) + jitter.x) / spp               # stratified in x ...
        sy = (mi.Float(kg - (kg // spp) * spp) + jitter.y) / spp  # ... and in y
        K = self.camera.K
        u_px = mi.Float(pix - (pix // W) * W) + sx - 0.5  # OpenCV convention: pixel centres at integers
        v_px = mi.Float(pix // W + rows.start) + sy - 0.5
        x, y = _undistort(self.camera, (u_px - K[0, 2]) / K[0, 0], (v_px - K[1, 2]) / K[1, 1])
        return pix, dr.normalize(mi.Vector3f(x, y, 1.0))

    def render_rows(self, rows: slice, pass_index: int) -> np.ndarray:
        """(rows, W, C) float32 estimate for a block of image rows."""
        s = self.settings
        lanes = (rows.stop - rows.start) * self.camera.width_px * s.spp
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed((s.seed * 7919 + pass_index) % 2**32, lanes)
        _, direction = self._camera_rays(rows, sampler)
        origin = mi.Point3f(0.0, 0.0, 0.0)
        si = self.mscene.ray_intersect(mi.Ray3f(origin, direction))
        # the fibre whose beam lights the primary hit; inside a medium's shape light also arrives from
        # beside the beam, so there the nearest beam counts (its neighbours are left to the defensive part)
        fibre, rho2, lit = self.beams.nearest_beam(mi.Vector3f(si.p - self.beams.centre),
                                                   si.is_valid() & self.sl_on, within_support=False)
        lit &= (rho2 < 1.0) | (si.is_medium_transition() if self.has_media else False)
        # deterministic mixture (Veach's balance heuristic with fixed counts): of the 4 wavelengths,
        # n_fibre come from the lighting fibre's spectrum and the rest from the defensive density;
        # every sample is weighted by the mixture pdf, so the in-band count does not fluctuate
        n_fibre = 4 - s.defensive_wavelengths
        share = dr.select(lit, n_fibre / 4.0, 0.0)
        r_fibre = mi.UInt32(dr.select(lit, fibre, _DEFENSIVE_ROW))
        u_fibre, u_defensive = sampler.next_1d(), sampler.next_1d()

        def draw(from_fibre: mi.Bool, u: mi.Float) -> tuple[mi.Float, mi.Float]:
            """A wavelength from the fibre's or the defensive row, and its mixture pdf."""
            lam = self._sample_row(dr.select(from_fibre, r_fibre, mi.UInt32(_DEFENSIVE_ROW)),
                                   dr.clip(u, 0.0, 0.99999994))
            return lam, share * self._row_pdf(r_fibre, lam) + (1.0 - share) * self._row_pdf(
                mi.UInt32(_DEFENSIVE_ROW), lam)

        if self.has_media:
            # one wavelength per path (one-sample mixture): volpath weights the other wavelengths of a
            # chromatic medium by ratios of free-flight pdfs, whose products over the hundreds of
            # collisions in tissue are heavy-tailed enough to make a finite sample read low
            lam, pdf = draw(lit & (u_defensive < share), u_fibre)
            wavelengths, pdfs = [lam] * 4, [pdf] * 4
        else:
            wavelengths, pdfs = [], []
            for i in range(4):
                from_fibre = lit & (i < n_fibre)
                # stratified within each group of wavelengths
                u = dr.select(from_fibre, (u_fibre + i) / n_fibre if n_fibre else u_fibre,
                              (u_defensive + dr.select(lit, i - n_fibre, i)) / dr.select(lit, 4 - n_fibre, 4))
                lam, pdf = draw(from_fibre, dr.select(u >= 1.0, u - 1.0, u))
                wavelengths.append(lam)
                pdfs.append(pdf)
        ray = mi.RayDifferential3f(mi.Ray3f(origin, direction, 0.0, mi.Spectrum(*wavelengths)))
        L, _, _ = self.integrator.sample(self.mscene, sampler, ray, None, True)
        weights = [dr.select(pdfs[i] > 0, L[i] / pdfs[i], 0.0) for i in range(4)]
        # the subsurface light of diffusion-mode tissue is deterministic given the hit: it enters each
        # channel's total 4 times because totals are averaged over the 4 wavelengths below
        subsurface = self.diffusion.radiance(si) if self.diffusion is not None else None
        totals = []
        for c in range(self.n_channels):
            total = mi.Float(0.0) if subsurface is None else 4.0 * subsurface[c]
            for i in range(4):
                total += weights[i] * _lerp_table(self.filters, mi.UInt32(c), wavelengths[i], True)
            totals.append(total)
        dr.eval(*totals)  # one kernel for the paths and every channel, before the per-pixel reductions
        channels = [dr.block_sum(total, s.spp) * (0.25 / s.spp) for total in totals]
        dr.eval(*channels)
        image = np.stack([np.asarray(ch, dtype=np.float32) for ch in channels], axis=-1)
        return image.reshape(rows.stop - rows.start, self.camera.width_px, self.n_channels)


def _film_sensor(camera: CameraConfig, filter_set: FilterSet, settings: RenderSettings) -> dict:
    """Mitsuba perspective sensor + specfilm equivalent to ``camera`` (for the film estimator)."""
    if camera.has_distortion:
        raise ConfigError(f"camera.distortion: the 'film' estimator renders a plain pinhole, got {camera.distortion}")
    if any(camera.principal_offset_px):
        raise ConfigError("camera.principal_offset_px: the 'film' estimator supports a centred principal "
                          f"point only, got {camera.principal_offset_px}")
    grid = WAVELENGTH_GRID_NM[::10]
    film = {"type": "specfilm", "width": camera.width_px, "height": camera.height_px,
            "component_format": "float32", "rfilter": {"type": "box"}}
    for c in range(filter_set.n_channels):  # keys sort in band order: c00, c01, ...
        film[f"c{c:02d}"] = {"type": "irregular", "wavelengths": ",".join(f"{w:.1f}" for w in grid),
                             "values": ",".join(f"{v:.6g}" for v in filter_set.transmission[c, ::10])}
    return {"type": "perspective", "fov_axis": "x", "fov": camera.hfov_deg,
            "to_world": mi.ScalarTransform4f().scale([-1.0, -1.0, 1.0]),  # Mitsuba x-left/y-up -> OpenCV
            "sampler": {"type": "independent", "sample_count": settings.spp}, "film": film}


def render_image(scene: Scene, camera: CameraConfig, filter_set: FilterSet, projector: Projector,
                 settings: RenderSettings, progress: Progress | None = None) -> np.ndarray:
    """Render the SL image: (H, W, C) float32 band-integrated radiance, W/(mm^2 sr).

    ``settings.illumination`` "sl+white" renders the two lights as two passes and adds them (the
    white light needs the broad-light form of diffusion-mode materials, see ``material_dicts``).
    """
    if not mi.variant():
        raise RuntimeError("no Mitsuba variant is set: call slsim.backend.select_variant() first")
    filter_set = on_grid(filter_set)
    progress = progress or (lambda fraction, message: None)
    if settings.illumination == "sl+white":
        sl = render_image(scene, camera, filter_set, projector, replace(settings, illumination="sl"),
                          lambda fraction, message: progress(0.5 * fraction, f"SL: {message}"))
        white = render_image(scene, camera, filter_set, projector,
                             replace(settings, illumination="white", seed=(settings.seed + 7777) % 2**31),
                             lambda fraction, message: progress(0.5 + 0.5 * fraction, f"white light: {message}"))
        return sl + white
    if settings.spectral_sampling == "film":
        mscene, keep = build_scene(scene, projector, settings, _film_sensor(camera, filter_set, settings))
        progress(0.0, "rendering (film wavelength sampling)")
        image = np.asarray(mi.render(mscene, spp=settings.spp, seed=settings.seed), dtype=np.float32)
        progress(1.0, "rendered")
        del keep
        return image[..., :filter_set.n_channels]
    if not mi.variant().startswith(("llvm", "cuda")):
        raise ConfigError(f"render.spectral_sampling: 'fibre' needs a JIT variant (llvm/cuda), got "
                          f"{mi.variant()!r}; install karellen-llvm-core or use spectral_sampling='film'")
    mscene, keep = build_scene(scene, projector, settings)
    estimator = _FibreEstimator(mscene, camera, filter_set, projector, scene, settings)
    H, W = camera.height_px, camera.width_px
    rows_per_pass = max(1, min(H, settings.max_lanes_per_pass // (W * settings.spp)))
    blocks = [slice(r, min(H, r + rows_per_pass)) for r in range(0, H, rows_per_pass)]
    image = np.empty((H, W, filter_set.n_channels), dtype=np.float32)
    for i, rows in enumerate(blocks):
        progress(i / len(blocks), f"rendering rows {rows.start}-{rows.stop - 1} of {H}")
        image[rows] = estimator.render_rows(rows, i)
    progress(1.0, "rendered")
    del keep
    return image



# ------------------------------------------------------------------------------------------------
# Validation: a thick slab's total diffuse reflectance (compared with adding-doubling by the tests)
# ------------------------------------------------------------------------------------------------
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
    depth = _depth_for_albedo(float(_single_scattering_albedo(tissue, wavelength_nm)))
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
    depth = _depth_for_albedo(mu_s / (mu_a + mu_s))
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
