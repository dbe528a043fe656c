"""Ground truth by exact ray casting on the scene meshes, independent of the renderer.

Per fibre: where its beam axis hits the scene (from the beam's origin: the projector centre, or
with the GRIN lens's pupil aberration a point on the axis of its own), where that point projects in
the image and whether the camera sees it. Per pixel (through the pixel centre): depth, normal and
the fibre whose beam lights it directly. Plus the true calibration of camera and projector. Ray casting is trimesh
(Embree through embreex when installed); hit points of beam axes are refined in float64.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from slio.calibration import simulated_calibration
from slsim.camera import CameraConfig
from slsim.projector import N_FIBRES, Projector
from slsim.scene import Scene

#: Spot status values, in the order of the ``status`` codes.
SPOT_STATUS = ("visible", "occluded", "outside_image", "missed")
_OCCLUSION_TOLERANCE_MM = 0.05  # float32 ray casting of ~100 mm distances is good to ~1e-3 mm


@dataclass(frozen=True, eq=False)
class SpotTruth:
    """One row per fibre (127): all arrays are indexed by fibre id."""

    centre_wavelength_nm: np.ndarray  # (127,)
    bandwidth_nm: np.ndarray          # (127,) FWHM
    power_w: np.ndarray               # (127,) power leaving the fibre (0 for a broken fibre)
    hit_mm: np.ndarray                # (127, 3) beam-axis hit point, camera frame; NaN if it missed
    uv_px: np.ndarray                 # (127, 2) projected hit point (OpenCV pixels); NaN if missed
    status: np.ndarray                # (127,) int index into SPOT_STATUS
    incidence_deg: np.ndarray         # (127,) angle between the beam and the surface normal
    range_mm: np.ndarray              # (127,) beam origin (the projector centre for an ideal lens) to hit point

    def table(self) -> dict[str, np.ndarray]:
        """Column name -> (127,) array, the layout written to spots.csv."""
        return {
            "fibre_id": np.arange(N_FIBRES), "centre_wavelength_nm": self.centre_wavelength_nm,
            "bandwidth_nm": self.bandwidth_nm, "power_w": self.power_w,
            "x_mm": self.hit_mm[:, 0], "y_mm": self.hit_mm[:, 1], "z_mm": self.hit_mm[:, 2],
            "u_px": self.uv_px[:, 0], "v_px": self.uv_px[:, 1],
            "status": np.array(SPOT_STATUS)[self.status], "incidence_deg": self.incidence_deg,
            "range_mm": self.range_mm,
        }


@dataclass(frozen=True, eq=False)
class PixelTruth:
    depth_mm: np.ndarray   # (H, W) float32, z of the surface seen through the pixel centre; NaN: none
    normal: np.ndarray     # (H, W, 3) float32 unit normal facing the camera; 0 where no surface
    label: np.ndarray      # (H, W) int16 fibre lighting the pixel's surface point directly; -1: none


#: the range (mm from each beam's origin) at which the central model of a probe with pupil aberration
#: points each ray through its beam: the paper's working distance (~10 cm)
CENTRAL_MODEL_RANGE_MM = 100.0


def central_model(origins_mm: np.ndarray, directions: np.ndarray,
                  range_mm: float = CENTRAL_MODEL_RANGE_MM) -> tuple[np.ndarray, np.ndarray]:
    """The inverse pinhole model (the paper's, Section 2.1) of beams that do not meet in one point:
    the point nearest all axes (least squares: sum_i (I - d_i d_i^T) (c - o_i) = 0) and, from it, the
    unit direction to each axis' point at ``range_mm``. (origins (N, 3), unit directions (N, 3)) ->
    (centre (3,), directions (N, 3)); an approximation of what a perfect board calibration at the
    working distance finds, since such a model cannot hold every ray exactly."""
    normal_plane = np.eye(3)[None] - directions[:, :, None] * directions[:, None, :]  # (N, 3, 3)
    centre = np.linalg.solve(normal_plane.sum(axis=0), np.einsum("nij,nj->i", normal_plane, origins_mm))
    towards = origins_mm + range_mm * directions - centre
    return centre, towards / np.linalg.norm(towards, axis=1, keepdims=True)


def true_calibration(camera: CameraConfig, projector: Projector, scene: Scene) -> dict:
    """The calibration a perfect calibration procedure would find (camera frame, mm): the frame's
    ``calibration`` (slio.calibration). The paper's projector model has all rays through one
    centre: a probe with pupil aberration gets its ``central_model``, which no longer holds every
    ray exactly (manual decoding then has a model error, as the paper's real calibration had)."""
    R = scene.rig.rotation
    if projector.is_central:
        centre, directions = scene.rig.centre_mm, projector.beam_direction @ R.T  # (127, 3) unit, camera frame
    else:
        centre, directions = central_model(*projector.beam_axes(scene.rig.centre_mm, R))
    return simulated_calibration(image_size_px=(camera.width_px, camera.height_px), K=camera.K,
                                 distortion=camera.distortion,  # OpenCV order k1 k2 p1 p2 k3
                                 projector_centre_mm=centre, projector_rotation=R, ray_direction=directions,
                                 centre_wavelength_nm=projector.centre_wavelength_nm)


def _first_hits(mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray):
    """First intersection of each ray: (triangle index (N,) int, -1 for none; location (N, 3))."""
    locations, ray_index, tri_index = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    tri = np.full(len(origins), -1, dtype=np.int64)
    loc = np.full((len(origins), 3), np.nan)
    tri[ray_index] = tri_index
    loc[ray_index] = locations
    return tri, loc


def _unoccluded(mesh: trimesh.Trimesh, origin: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) bool: the segment from ``origin`` to each point meets no surface before the point."""
    delta = points - origin
    distance = np.linalg.norm(delta, axis=1)
    ok = np.isfinite(distance) & (distance > 0)
    result = np.zeros(len(points), dtype=bool)
    tri, loc = _first_hits(mesh, np.broadcast_to(origin, (ok.sum(), 3)), delta[ok] / distance[ok, None])
    first = np.where(tri >= 0, np.linalg.norm(loc - origin, axis=1), np.inf)
    result[ok] = first >= distance[ok] - _OCCLUSION_TOLERANCE_MM
    return result


def spot_truth(scene: Scene, camera: CameraConfig, projector: Projector,
               mesh: trimesh.Trimesh | None = None) -> SpotTruth:
    """Trace each fibre's beam axis from its origin (the projector centre, or with pupil aberration its
    own point on the axis: Projector.beam_axes) into the scene."""
    mesh = scene.combined_mesh() if mesh is None else mesh
    origins, directions = projector.beam_axes(scene.rig.centre_mm, scene.rig.rotation)
    tri, _ = _first_hits(mesh, origins, directions)
    hit = np.full((N_FIBRES, 3), np.nan)
    incidence = np.full(N_FIBRES, np.nan)
    hits = tri >= 0
    # exact float64 intersection with the plane of the hit triangle
    normal = mesh.face_normals[tri[hits]]
    vertex = mesh.vertices[mesh.faces[tri[hits], 0]]
    t = np.einsum("ij,ij->i", vertex - origins[hits], normal) / np.einsum("ij,ij->i", directions[hits], normal)
    hit[hits] = origins[hits] + t[:, None] * directions[hits]
    incidence[hits] = np.degrees(np.arccos(np.abs(np.einsum("ij,ij->i", directions[hits], normal))))
    uv = np.full((N_FIBRES, 2), np.nan)
    uv[hits] = camera.project(hit[hits])
    status = np.full(N_FIBRES, SPOT_STATUS.index("missed"))
    seen = np.zeros(N_FIBRES, dtype=bool)
    seen[hits] = _unoccluded(mesh, np.zeros(3), hit[hits])
    inside = np.zeros(N_FIBRES, dtype=bool)
    inside[hits] = camera.in_image(np.nan_to_num(uv[hits], nan=-1e9))
    status[hits] = SPOT_STATUS.index("occluded")
    status[hits & seen] = SPOT_STATUS.index("outside_image")
    status[hits & seen & inside] = SPOT_STATUS.index("visible")
    return SpotTruth(centre_wavelength_nm=projector.centre_wavelength_nm, bandwidth_nm=projector.bandwidth_nm,
                     power_w=projector.fibre_power_w, hit_mm=hit, uv_px=uv, status=status,
                     incidence_deg=incidence, range_mm=np.linalg.norm(hit - origins, axis=1))


def pixel_truth(scene: Scene, camera: CameraConfig, projector: Projector,
                mesh: trimesh.Trimesh | None = None) -> PixelTruth:
    """Depth, normal and direct-illumination label through every pixel centre."""
    mesh = scene.combined_mesh() if mesh is None else mesh
    H, W = camera.height_px, camera.width_px
    rays = camera.pixel_centre_rays()
    tri, loc = _first_hits(mesh, np.zeros_like(rays), rays)
    hits = tri >= 0
    depth = np.where(hits, loc[:, 2], np.nan)
    normal = np.zeros((H * W, 3))
    n = mesh.face_normals[tri[hits]]
    normal[hits] = n * np.where(np.einsum("ij,ij->i", n, rays[hits]) > 0, -1.0, 1.0)[:, None]
    label = np.full(H * W, -1, dtype=np.int16)
    centre, R = scene.rig.centre_mm, scene.rig.rotation
    lit = np.zeros(H * W, dtype=bool)
    lit[hits] = _unoccluded(mesh, centre, loc[hits])
    # the beam of each lit point; its shadow ray is cast from the projector centre (the beam origins lie
    # within grin_pupil_aberration_mm x tan^2(theta) <~ 0.3 mm of it along the axis)
    fibre, rho = projector.beam_of_points((loc[lit] - centre) @ R)  # projector frame
    powered = (fibre >= 0) & (rho < 1.0)
    powered[powered] &= projector.fibre_power_w[fibre[powered]] > 0
    label[np.flatnonzero(lit)[powered]] = fibre[powered]
    return PixelTruth(depth_mm=depth.reshape(H, W).astype(np.float32),
                      normal=normal.reshape(H, W, 3).astype(np.float32), label=label.reshape(H, W))
