"""Mitsuba 3 spectral rendering of the probe's spot pattern: the estimators (``render_image``).

The scene they render is slsim.mitsuba_scene's (the probe's emitter plugin, materials, lights).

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
from slsim.diffusion import SIN_REFRACTED_NODES, beam_profiles, oblique_table
from slsim.grid import WAVELENGTH_BINS, WAVELENGTH_GRID_NM, WAVELENGTH_MIN_NM, WAVELENGTH_STEP_NM, on_grid
from slsim.mitsuba_scene import BeamLattice, build_scene, lerp_table
from slsim.projector import Projector
from slsim.scene import Scene
from slsim.settings import RenderSettings


_DEFENSIVE_ROW = 127  # row of the defensive distribution in the sampling tables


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

    Oblique incidence (``oblique``, the default: RenderSettings.oblique_incidence): a beam arriving at
    alpha_i from the normal refracts to sin alpha_t = sin alpha_i / n, and its diffuse light leaves
    displaced along the refracted beam's in-surface direction t (oblique-incidence reflectometry:
    Wang & Jacques, Appl. Opt. 34, 2362 (1995); Lin et al., Appl. Opt. 36, 136 (1997)): over all exit
    directions the centroid moves by S(alpha_t) ~ sin(alpha_t) / (mu_s' + 0.35 mu_a). Where it appears
    to move depends on where it is seen from: by reciprocity (the response from entry direction w_i at
    0 to exit w_o at x equals that from -w_o at x to -w_i at 0) and translation invariance, light seen
    back along the beam (a viewer beside the source, as this probe's camera nearly is) is symmetric
    about the entry point. So the profile seen along a viewing ray is centred at
    p_j + S_j(alpha_t) t_j - S_j(beta_t) w, where beta_t is the viewing ray's own refracted angle and w
    its in-surface direction: the shift of the light going in minus that of the light coming out
    (retro: no shift; along the normal: S(alpha_t)). Against the walk resolved by exit direction
    (incidence 60 deg, red mucosa) this is within 0.05 mm from the retro to 15 deg past the normal,
    and overestimates grazing forward views (0.16 mm at 45 deg past). The profile is also elongated
    along t by s_j (evaluated at sqrt((v.t / s_j)^2 + |v|^2 - (v.t)^2), v = x - centre, divided by
    s_j: unit integral). S_j and s_j from the same Henyey-Greenstein walk as the profiles, launched
    along the refracted beam (slsim.diffusion.oblique_table). MODELLED ASSUMPTIONS: the boundary
    transmits 1 - F0 at every angle (as the specular lobe reflects F0); the footprint stays the area-
    preserving disc; the elongation is the incoming side's alone. Without it the profile is isotropic
    about p_j (frames of record version 1).

    Each beam's profile is zero beyond its support r_max (slsim.diffusion.beam_profiles), so a hit
    sums only the beams whose support reaches it: a uniform grid of cells (``BeamGrid``) lists, per
    cell, the beams whose support reaches the cell (a few of the 127), in ascending beam order, and
    each hit loops over its cell's list. A beam left out contributes exactly 0 (the sum of the
    others in the same order is the same float), so the radiance is bit for bit the all-beams sum.
    """

    def __init__(self, mscene: mi.Scene, scene: Scene, projector: Projector, filter_set: FilterSet, *,
                 oblique: bool = True):
        origins, directions = projector.beam_axes(scene.rig.centre_mm, scene.rig.rotation)
        rays = mi.Ray3f(mi.Point3f(*(origins[:, k].astype(np.float32) for k in range(3))),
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
        self.oblique = oblique
        reach = r_max
        if oblique:
            normal = np.asarray(si.n, dtype=np.float64).T[beams] if len(beams) else np.zeros((0, 3))
            incoming = directions[beams]
            normal *= np.where(np.einsum("ij,ij->i", normal, incoming) > 0, -1.0, 1.0)[:, None]  # towards the probe
            # the in-surface part, |.| = sin alpha_i
            along = incoming - np.einsum("ij,ij->i", incoming, normal)[:, None] * normal
            sin_i = np.linalg.norm(along, axis=1)
            along_unit = np.divide(along, sin_i[:, None], out=np.zeros_like(along), where=sin_i[:, None] > 1e-9)
            n_tissue = np.array([tissue_of[shape_index[j]].refractive_index for j in beams])
            tables = np.array([oblique_table(a, gg) for a, gg in zip(albedo, g, strict=True)]).reshape(
                -1, len(SIN_REFRACTED_NODES), 2)
            shift_nodes_mm = tables[:, :, 0] / mu_t[:, None]  # (B, K) S_j at each sin(refracted) node
            sin_t = np.clip(sin_i / n_tissue, 0.0, SIN_REFRACTED_NODES[-1])
            shift_in_mm = np.array([np.interp(s_, SIN_REFRACTED_NODES, row) for s_, row
                                    in zip(sin_t, shift_nodes_mm, strict=True)]).reshape(-1)
            stretch = np.exp([np.interp(s_, SIN_REFRACTED_NODES, row) for s_, row
                              in zip(sin_t, tables[:, :, 1], strict=True)]).reshape(-1)
            hits = hits + shift_in_mm[:, None] * along_unit  # the centres seen along the normal
            reach = r_max * np.maximum(stretch, 1.0) + shift_nodes_mm.max(axis=1, initial=0.0)  # + the view's shift
            self.beam_along = [mi.Float(along_unit[:, k].astype(np.float32)) for k in range(3)]
            self.inv_stretch = mi.Float((1.0 / stretch).astype(np.float32))
            self.shift_nodes = mi.Float(shift_nodes_mm.astype(np.float32).ravel())
            inv_n = np.zeros(len(scene.shapes))
            for i, t in enumerate(tissue_of):
                inv_n[i] = 0.0 if t is None else 1.0 / t.refractive_index
            self.inv_n_of_shape = mi.Float(inv_n.astype(np.float32))
        self.entry = [mi.Float(hits[:, k].astype(np.float32)) for k in range(3)]
        self.beam_shape = mi.Int32(shape_index[beams].astype(np.int32))
        self.inv_step = mi.Float(((table.shape[1] - 1) / r_max).astype(np.float32))
        self.table = mi.Float(table.astype(np.float32).ravel())
        self.weight = mi.Float(weight.astype(np.float32).ravel())
        self.shapes = [(mi.ShapePtr(m), i) for i, m in meshes.items() if tissue_of[i] is not None]
        self.grid = BeamGrid(hits, reach)

    def radiance(self, si: mi.SurfaceInteraction3f) -> list[mi.Float]:
        """Per-channel subsurface radiance (W/(mm^2 sr)) at the hits ``si`` (0 off diffusion tissue)."""
        lane_shape = mi.Int32(-1)
        for ptr, index in self.shapes:
            lane_shape = dr.select(si.is_valid() & (si.shape == ptr), index, lane_shape)
        C, S = self.n_channels, self.n_samples
        first, end = self.grid.range_at(si.p)
        if self.oblique:  # the viewing ray's in-surface direction w and its refracted angle's node
            ray = -si.to_world(si.wi)
            view_along = ray - dr.dot(ray, si.n) * si.n
            sin_view = dr.norm(view_along)
            view_along = view_along * dr.select(sin_view > 1e-6, dr.rcp(sin_view), 0.0)
            K = len(SIN_REFRACTED_NODES)
            inv_n = dr.gather(mi.Float, self.inv_n_of_shape, mi.UInt32(dr.maximum(lane_shape, 0)))
            node = dr.clip(sin_view * inv_n / float(SIN_REFRACTED_NODES[1]), 0.0, K - 1.0)
            k_view = mi.UInt32(dr.clip(dr.floor(node), 0, K - 2))
            f_view = node - mi.Float(k_view)

        def cond(i, *acc):
            return i < end

        def body(i, *acc):
            j = dr.gather(mi.UInt32, self.grid.beams, i, i < end)
            same = (dr.gather(mi.Int32, self.beam_shape, j) == lane_shape) & (lane_shape >= 0)
            offset = si.p - mi.Point3f(*(dr.gather(mi.Float, e, j) for e in self.entry))
            if self.oblique:  # the view's shift, and the stretch along the refracted beam (class docstring)
                lo = dr.gather(mi.Float, self.shift_nodes, j * K + k_view, same)
                hi = dr.gather(mi.Float, self.shift_nodes, j * K + k_view + 1, same)
                offset = offset + dr.fma(f_view, hi - lo, lo) * view_along
                inv_s = dr.gather(mi.Float, self.inv_stretch, j)
                along = dr.dot(offset, mi.Vector3f(*(dr.gather(mi.Float, e, j) for e in self.beam_along)))
                d = dr.sqrt(dr.maximum(dr.squared_norm(offset) - along * along, 0.0) + dr.square(along * inv_s))
            else:
                d = dr.norm(offset)
            x = d * dr.gather(mi.Float, self.inv_step, j)
            k = mi.UInt32(dr.clip(dr.floor(x), 0, S - 2))
            inside = same & (x < S - 1)
            base = j * S + k
            lo = dr.gather(mi.Float, self.table, base, inside)
            hi = dr.gather(mi.Float, self.table, base + 1, inside)
            profile = dr.select(inside, dr.fma(x - mi.Float(k), hi - lo, lo), 0.0)
            if self.oblique:
                profile = profile * inv_s
            return (i + 1, *(a + profile * dr.gather(mi.Float, self.weight, j * C + c, inside)
                             for c, a in enumerate(acc)))

        state = dr.while_loop((first, *(dr.zeros(mi.Float, dr.width(si.p)) for _ in range(C))), cond, body)
        return list(state[1:])


class BeamGrid:
    """Which beams' diffusion support reaches a point: a uniform grid over the beams' entry points.

    entry_mm : (B, 3) entry points; reach_mm : (B,) support radii. Cells are cubes of the largest
    reach (so a beam reaches at most 3 x 3 x 3 cells), at most MAX_CELLS_PER_AXIS per axis; cell c
    lists, ascending, every beam whose support (its reach widened by REACH_MARGIN, against float32
    distances) touches the cell: ``beams[start[c]:start[c + 1]]``.
    """

    MAX_CELLS_PER_AXIS = 64
    REACH_MARGIN = (1e-3, 1e-3)  # relative, mm: conservative against float32 rounding of d and r_max

    def __init__(self, entry_mm: np.ndarray, reach_mm: np.ndarray):
        reach = np.asarray(reach_mm, dtype=np.float64) * (1 + self.REACH_MARGIN[0]) + self.REACH_MARGIN[1]
        entry = np.asarray(entry_mm, dtype=np.float64).reshape(-1, 3)
        if not len(entry):
            entry, reach = np.zeros((0, 3)), np.zeros(0)
        far = float(reach.max(initial=1.0))
        lo = entry.min(axis=0, initial=0.0) - far
        hi = entry.max(axis=0, initial=0.0) + far
        cell = max(far, float(np.max(hi - lo)) / self.MAX_CELLS_PER_AXIS)
        dims = np.maximum(np.ceil((hi - lo) / cell).astype(np.int64), 1)
        lists: list[list[int]] = [[] for _ in range(int(np.prod(dims)))]
        for j, (p, r) in enumerate(zip(entry, reach, strict=True)):
            first = np.clip(np.floor((p - r - lo) / cell).astype(np.int64), 0, dims - 1)
            last = np.clip(np.floor((p + r - lo) / cell).astype(np.int64), 0, dims - 1)
            for cz in range(first[2], last[2] + 1):
                for cy in range(first[1], last[1] + 1):
                    for cx in range(first[0], last[0] + 1):
                        box_lo = lo + cell * np.array([cx, cy, cz])
                        gap = np.maximum(np.maximum(box_lo - p, p - (box_lo + cell)), 0.0)
                        if np.linalg.norm(gap) <= r:
                            lists[(cz * dims[1] + cy) * dims[0] + cx].append(j)
        start = np.concatenate([[0], np.cumsum([len(c) for c in lists])]).astype(np.uint32)
        self.n_listed = int(start[-1])
        self.origin = [float(v) for v in lo]
        self.cell_mm, self.dims = cell, [int(v) for v in dims]
        self.start = mi.UInt32(start)
        self.beams = mi.UInt32(np.array([j for c in lists for j in c] or [0], dtype=np.uint32))

    def range_at(self, p: mi.Point3f) -> tuple[mi.UInt32, mi.UInt32]:
        """Per lane, [first, end) of its cell's beam list in ``beams`` (empty outside the grid)."""
        index = [mi.Int32(dr.floor((p[k] - self.origin[k]) / self.cell_mm)) for k in range(3)]
        inside = (index[0] >= 0) & (index[1] >= 0) & (index[2] >= 0)
        for k in range(3):
            inside &= index[k] < self.dims[k]
        cell = mi.UInt32((index[2] * self.dims[1] + index[1]) * self.dims[0] + index[0])
        first = dr.gather(mi.UInt32, self.start, cell, inside)
        end = dr.gather(mi.UInt32, self.start, cell + 1, inside)
        return first, end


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
        self.diffusion = (DiffusionTerm(mscene, scene, projector, filter_set, oblique=settings.oblique_incidence)
                          if self.sl_on and any(s.material.tissue is not None and s.material.subsurface == "diffusion"
                                                for s in scene.shapes) else None)
        mass, cdf = sampling_tables(projector, filter_set)
        self.mass = mi.Float(mass.astype(np.float32).ravel())
        self.cdf = mi.Float(cdf.astype(np.float32).ravel())
        self.filters = mi.Float(filter_set.transmission.astype(np.float32).ravel())
        self.n_channels = filter_set.n_channels
        self.integrator = mscene.integrator()

    def _row_pdf(self, row: mi.UInt32, wavelength: mi.Float) -> mi.Float:
        j = mi.UInt32(dr.clip(dr.floor((wavelength - WAVELENGTH_MIN_NM) / WAVELENGTH_STEP_NM), 0, WAVELENGTH_BINS - 1))
        return dr.gather(mi.Float, self.mass, row * WAVELENGTH_BINS + j) / WAVELENGTH_STEP_NM

    def _sample_row(self, row: mi.UInt32, u: mi.Float) -> mi.Float:
        """Inverse-CDF sample of row ``row`` for uniform ``u`` (binary search over the bins)."""
        base = row * (WAVELENGTH_BINS + 1)
        j = mi.UInt32(0)
        step = 1 << int(np.ceil(np.log2(WAVELENGTH_BINS)) - 1)
        while step >= 1:
            cand = j + step
            ok = (cand < WAVELENGTH_BINS) & (dr.gather(mi.Float, self.cdf, base + cand, cand < WAVELENGTH_BINS) <= u)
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
        fibre, rho2, lit = self.beams.nearest_beam(mi.Vector3f(si.p - self.beams.origin_for(si.p, si.is_valid())),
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
                total += weights[i] * lerp_table(self.filters, mi.UInt32(c), wavelengths[i], True)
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
