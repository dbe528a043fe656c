"""3-D reconstruction from identified spots (the paper's last step): triangulation, rejection,
point cloud, surface mesh, and the surface error against a frame's truth mesh.

Triangulation (``Calibration.triangulate``): the camera ray of the undistorted spot centroid and
the ray of its fibre; the point is the midpoint of their shortest connecting segment and the
segment's length (ray-ray distance, mm) is the point's residual. A spot is rejected (step 5 of the
paper's decoder: "remove incorrect spot-ray correspondences according to the calibration") when
it has no fibre, its fibre has no ray in the calibration, its residual exceeds
``max_residual_mm``, or the point lies behind the camera or the projector (range <=
``min_range_mm``) or the two rays are parallel.

Outputs (``write_reconstruction``, a directory written atomically):

``points.ply``   ASCII PLY, camera frame mm: vertex x y z (double), fibre_id (int), residual_mm (float)
``points.csv``   spot, fibre_id, u_px, v_px, x_mm, y_mm, z_mm, residual_mm (the kept points)
``mesh.ply``     (optional) the same vertices and the triangles of ``surface_mesh``
``reconstruct.json``  counts, residual statistics and, with a truth mesh, the surface error

``surface_mesh`` interpolates a surface over the points: a Delaunay triangulation of their image
positions (the camera sees a depth map, so the image plane is the natural parameterisation), with
triangles dropped whose longest 3-D edge exceeds ``max_edge_factor`` x the median edge length
(triangles across depth discontinuities or across holes of missing spots).
"""
from __future__ import annotations

import csv
import io as _io
import json
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import Delaunay, QhullError

from slrecon.decode import decode_frame
from slio.atomic import write_dir_atomic
from slio.errors import InputError
from slio.jsonable import json_ready
from slrecon.geometry import Calibration
from slrecon.inputs import FrameData, FrameFormatError, read_frame
from slrecon.outputs import DecodeDirError, DecodeDirectory
from slrecon.reference import DEFAULT_PLANE_Z_MM

__all__ = ["ReconstructOptions", "Reconstruction", "SurfaceErrorStats", "REJECT_REASONS", "triangulate_spots",
           "surface_mesh", "ply_text", "points_csv", "load_mesh", "surface_distances", "surface_error",
           "surface_error_of", "check_decode_of", "reconstruct_frame", "write_reconstruction", "is_reconstruction_dir"]

#: Why a spot gave no point (``Reconstruction.rejected_reason`` values).
REJECT_REASONS = ("no_fibre", "unknown_fibre", "residual", "behind")


@dataclass(frozen=True)
class ReconstructOptions:
    """max_residual_mm : largest ray-ray distance of a kept point. 0.5 mm is ~4.5 px at the 100 mm
    working distance of the 1024 x 768, 60 deg camera (f ~ 887 px), i.e. the decoder's epipolar
    tolerance (4 px): a correct spot with a good calibration is ~0.01-0.05 mm off, a spot given a
    neighbouring fibre (~3 mm away on the surface) is mostly far beyond it. min_range_mm : a point
    must be at least this far in front of both the camera and the projector centre.
    mesh_max_edge_factor : ``surface_mesh``'s edge limit (None: keep every triangle)."""

    max_residual_mm: float = 0.5
    min_range_mm: float = 1.0
    mesh_max_edge_factor: float | None = 3.0

    def __post_init__(self):
        if not self.max_residual_mm > 0:
            raise InputError(f"ReconstructOptions.max_residual_mm: expected > 0, got {self.max_residual_mm}")
        if not self.min_range_mm >= 0:
            raise InputError(f"ReconstructOptions.min_range_mm: expected >= 0, got {self.min_range_mm}")
        if self.mesh_max_edge_factor is not None and not self.mesh_max_edge_factor > 1:
            raise InputError(f"ReconstructOptions.mesh_max_edge_factor: expected > 1, got {self.mesh_max_edge_factor}")


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """Kept points (N): points_mm (N, 3) camera frame, fibre_id (N,), residual_mm (N,), uv_px (N, 2),
    spot_index (N,) into the input spots. Rejected spots (R): rejected_index (R,), rejected_reason (R,)
    str (REJECT_REASONS), rejected_residual_mm (R,) (NaN where no triangulation was possible)."""

    points_mm: np.ndarray
    fibre_id: np.ndarray
    residual_mm: np.ndarray
    uv_px: np.ndarray
    spot_index: np.ndarray
    rejected_index: np.ndarray
    rejected_reason: np.ndarray
    rejected_residual_mm: np.ndarray
    options: ReconstructOptions

    @property
    def n_points(self) -> int:
        return len(self.points_mm)

    def counts(self) -> dict[str, int]:
        """{"n_spots", "n_points", "rejected_<reason>" for each reason}."""
        out = {"n_spots": self.n_points + len(self.rejected_index), "n_points": self.n_points}
        out.update({f"rejected_{r}": int(np.sum(self.rejected_reason == r)) for r in REJECT_REASONS})
        return out


@dataclass(frozen=True)
class SurfaceErrorStats:
    """Statistics of the point-to-surface distances of n points, mm: mean, std, median, rms, max (a
    record of ``surface_error``, not an exception)."""

    n: int
    mean_mm: float
    std_mm: float
    median_mm: float
    rms_mm: float
    max_mm: float


def triangulate_spots(calibration: Calibration, uv_px, fibre_id, *,
                      options: ReconstructOptions | None = None) -> Reconstruction:
    """Triangulate identified spots: uv_px (M, 2) distorted centroids, fibre_id (M,) (-1: none).
    Returns the kept points and the rejected spots with their reasons (module docstring)."""
    opts = options or ReconstructOptions()
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    fid = np.asarray(fibre_id, dtype=np.int64).reshape(-1)
    if len(uv) != len(fid):
        raise ValueError(f"triangulate_spots: uv_px has {len(uv)} spots but fibre_id {len(fid)}")
    row = calibration.ray_index(fid)
    row[fid < 0] = -1
    finite = np.all(np.isfinite(uv), axis=1)
    p, gap, s_cam, t_proj = calibration.triangulate(uv, np.where(finite, row, -1), return_ranges=True)
    reason = np.full(len(uv), "", dtype=object)
    reason[(fid < 0) | ~finite] = "no_fibre"
    reason[(reason == "") & (row < 0)] = "unknown_fibre"
    tri = reason == ""
    with np.errstate(invalid="ignore"):
        behind = ~((s_cam > opts.min_range_mm) & (t_proj > opts.min_range_mm) & np.isfinite(gap))
        reason[tri & behind] = "behind"
        reason[(reason == "") & (gap > opts.max_residual_mm)] = "residual"
    keep = reason == ""
    rej = np.flatnonzero(~keep)
    return Reconstruction(points_mm=p[keep], fibre_id=fid[keep], residual_mm=gap[keep], uv_px=uv[keep],
                          spot_index=np.flatnonzero(keep), rejected_index=rej,
                          rejected_reason=reason[rej].astype(str), rejected_residual_mm=gap[rej], options=opts)


def surface_mesh(points_mm, uv_px, *, max_edge_factor: float | None = 3.0) -> np.ndarray:
    """Triangles (T, 3) int over points_mm (N, 3): Delaunay of their image positions uv_px (N, 2),
    without triangles whose longest 3-D edge is > max_edge_factor x the median 3-D edge length."""
    p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    if len(p) < 3:
        return np.zeros((0, 3), dtype=np.int64)
    try:
        tri = Delaunay(uv).simplices.astype(np.int64)
    except QhullError:  # all points on a line, or duplicates only
        return np.zeros((0, 3), dtype=np.int64)
    if max_edge_factor is None or not len(tri):
        return tri
    edge = np.stack([np.linalg.norm(p[tri[:, a]] - p[tri[:, b]], axis=1) for a, b in ((0, 1), (1, 2), (2, 0))], axis=1)
    return tri[edge.max(axis=1) <= max_edge_factor * np.median(edge)]


def ply_text(points_mm, fibre_id, residual_mm, faces=None) -> str:
    """ASCII PLY of the points (vertex x y z double, fibre_id int, residual_mm float) and faces (T, 3)."""
    p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    head = ["ply", "format ascii 1.0", "comment slrecon reconstruction: camera frame (x right, y down, z forward), mm",
            f"element vertex {len(p)}", "property double x", "property double y", "property double z",
            "property int fibre_id", "property float residual_mm"]
    if faces is not None:
        head += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    lines = head + ["end_header"]
    lines += [f"{x:.6f} {y:.6f} {z:.6f} {int(f)} {r:.6g}"
              for (x, y, z), f, r in zip(p, fibre_id, residual_mm, strict=True)]
    if faces is not None:
        lines += [f"3 {a} {b} {c}" for a, b, c in np.asarray(faces, dtype=np.int64)]
    return "\n".join(lines) + "\n"


def points_csv(rec: Reconstruction) -> str:
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["spot", "fibre_id", "u_px", "v_px", "x_mm", "y_mm", "z_mm", "residual_mm"])
    for i in range(rec.n_points):
        w.writerow([int(rec.spot_index[i]), int(rec.fibre_id[i]), f"{rec.uv_px[i, 0]:.4f}", f"{rec.uv_px[i, 1]:.4f}",
                    *(f"{v:.6f}" for v in rec.points_mm[i]), f"{rec.residual_mm[i]:.6g}"])
    return buf.getvalue()


def load_mesh(path):
    """A mesh file (a frame's ``scene.ply``) as a trimesh.Trimesh with faces; FrameFormatError naming
    the file when it cannot be read (truncated, not a mesh, no triangles)."""
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh's parsers raise IndexError, ValueError, KeyError ... on a damaged file
        raise FrameFormatError(f"{path}: not a readable mesh ({type(exc).__name__}: {exc})") from None
    if not len(getattr(mesh, "faces", ())):
        raise FrameFormatError(f"{path}: not a readable mesh (no triangles)")
    return mesh


def surface_distances(points_mm, mesh) -> np.ndarray:
    """(N,) distance mm of each of points_mm (N, 3) to a trimesh.Trimesh (or a mesh file path, read by
    ``load_mesh``) (trimesh.proximity.closest_point)."""
    import trimesh

    m = load_mesh(mesh) if isinstance(mesh, (str, Path)) else mesh
    p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    return trimesh.proximity.closest_point(m, p)[1] if len(p) else np.zeros(0)


def surface_error(points_mm, mesh) -> SurfaceErrorStats:
    """The statistics of the distances of points_mm (N, 3) to a mesh (``surface_distances``), mm."""
    return surface_error_of(surface_distances(points_mm, mesh))


def surface_error_of(distances_mm) -> SurfaceErrorStats:
    """The statistics of point-to-surface distances (N,) mm (NaN without points)."""
    d = np.asarray(distances_mm, dtype=np.float64).ravel()
    if not len(d):
        return SurfaceErrorStats(n=0, mean_mm=np.nan, std_mm=np.nan, median_mm=np.nan, rms_mm=np.nan, max_mm=np.nan)
    return SurfaceErrorStats(n=len(d), mean_mm=float(d.mean()), std_mm=float(d.std()), median_mm=float(np.median(d)),
                        rms_mm=float(np.sqrt(np.mean(d**2))), max_mm=float(d.max()))


def _stats(x: np.ndarray) -> dict:
    if not len(x):
        return {"mean": None, "median": None, "max": None}
    return {"mean": float(np.mean(x)), "median": float(np.median(x)), "max": float(np.max(x))}


def check_decode_of(decoded: DecodeDirectory, frame: FrameData, calibration: Calibration) -> None:
    """DecodeDirError unless ``decoded`` is a decode of ``frame``'s image (decode.json's image_sha256:
    the digest of the decoder's input, so a copied or moved frame is still its frame, a re-rendered one
    is not) made with ``calibration`` (its calibration.json: CalibrationData.difference). A decode made
    with another calibration is refused, not warned about: its fibre ids were found with that
    calibration's epipolar curves and reference pattern, and triangulating them with other rays gives a
    reconstruction that is neither that decode's nor the one reconstruct would make (decoding with
    ``calibration``)."""
    where = decoded.path / "decode.json"
    if decoded.summary["image_sha256"] != frame.image_sha256():
        raise DecodeDirError(f"{where}: image_sha256: a decode of another image ({decoded.summary['frame']}, its "
                             f"{decoded.summary['image_source']}) than {frame.image_name}: decode this frame, or "
                             f"reconstruct the frame it decoded")
    field = decoded.calibration.difference(calibration)
    if field is not None:
        raise DecodeDirError(f"{decoded.path / 'calibration.json'}: {field}: the spots were identified with another "
                             f"calibration ({decoded.summary.get('calibration')}) than "
                             f"{calibration.source or 'this one'}: decode again with this calibration, or reconstruct "
                             f"with that one")


def reconstruct_frame(frame, calibration: Calibration, *, method: str = "ncut", filters=None,
                      truth_correspondences: bool = False, plane_z_mm: float = DEFAULT_PLANE_Z_MM,
                      options: ReconstructOptions | None = None,
                      decoded: DecodeDirectory | None = None) -> tuple[Reconstruction, np.ndarray | None, dict]:
    """Decode an slsim frame directory (or FrameData) with ``calibration`` and the decoder ``method``
    (slrecon.decode.DECODE_METHODS) and triangulate its spots (or, with ``truth_correspondences``,
    its visible fibres' true image positions; or, with ``decoded``, the spots of a decode of this
    frame with this calibration, read back by slrecon.outputs.read_decode: ``check_decode_of``).
    Returns (reconstruction, mesh faces (T, 3) or None, summary dict for reconstruct.json); the
    summary has the surface error against the frame's ``scene.ply`` when the frame has one."""
    opts = options or ReconstructOptions()
    fd = frame if isinstance(frame, FrameData) else read_frame(frame)
    fd.check_calibration(calibration)
    method = decoded.method if decoded is not None else method
    summary = {"frame": str(fd.path), "spots": "truth" if truth_correspondences else f"decoder ({method})"}
    if truth_correspondences:
        uv, fid = fd.truth_correspondences()
    elif decoded is not None:
        check_decode_of(decoded, fd, calibration)
        uv, fid = decoded.centroids_px, decoded.fibre_id
        summary["decoded"] = str(decoded.path)
        summary["decode"] = {key: decoded.summary.get(key) for key in ("n_spots", "n_identified", "metrics")}
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # recorded by slrecon decode; not the reconstruction's
            res = decode_frame(fd, method=method, filters=filters, calibration=calibration, plane_z_mm=plane_z_mm)
        uv, fid = res.centroids_px, res.identification.fibre_id
        summary["decode"] = {"n_spots": res.n_spots, "n_identified": res.identification.n_identified,
                             "metrics": res.metrics.to_dict() if res.metrics is not None else None}
    rec = triangulate_spots(calibration, uv, fid, options=opts)
    faces = surface_mesh(rec.points_mm, rec.uv_px, max_edge_factor=opts.mesh_max_edge_factor) \
        if rec.n_points >= 3 else None
    summary.update(rec.counts())
    summary["residual_mm"] = _stats(rec.residual_mm)
    summary["n_mesh_triangles"] = 0 if faces is None else len(faces)
    summary["options"] = asdict(opts)
    scene = fd.path / "scene.ply"
    summary["surface_error_mm"] = asdict(surface_error(rec.points_mm, scene)) if scene.is_file() else None
    return rec, faces, json_ready(summary)


def write_reconstruction(rec: Reconstruction, out_dir, *, summary: dict | None = None, faces=None,
                         overwrite: bool = False) -> Path:
    """points.ply, points.csv, mesh.ply (when ``faces`` is given) and reconstruct.json into out_dir, atomically."""
    def writer(tmp: Path):
        (tmp / "points.ply").write_text(ply_text(rec.points_mm, rec.fibre_id, rec.residual_mm))
        (tmp / "points.csv").write_text(points_csv(rec))
        if faces is not None:
            (tmp / "mesh.ply").write_text(ply_text(rec.points_mm, rec.fibre_id, rec.residual_mm, faces))
        s = summary if summary is not None else json_ready({**rec.counts(), "residual_mm": _stats(rec.residual_mm)})
        (tmp / "reconstruct.json").write_text(json.dumps(s, indent=1) + "\n")

    return write_dir_atomic(out_dir, writer, overwrite=overwrite)


def is_reconstruction_dir(path) -> bool:
    """Whether ``path`` is a reconstruction directory this project wrote (its reconstruct.json a JSON
    object with ``n_points``): what ``--force`` may replace."""
    try:
        summary = json.loads((Path(path) / "reconstruct.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(summary, dict) and "n_points" in summary
