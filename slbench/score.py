"""Scores of one decoded and reconstructed frame, as the paper defines them.

Decoding (``decode_scores``): the paper's detection Sen_d = T_dc / T_dm, Pre_d = T_dc / T_da and
identification Sen_i = T_ic / T_im, Pre_i = T_ic / T_ia, computed by ``slrecon.metrics`` against
the simulator's per-spot truth. Matching rule (``slrecon.metrics.match_detections``): a detection
claims the fibre whose label region holds its rounded centroid, else the visible fibre whose true
image position lies within 2 px; one detection per fibre (the nearest keeps it, the others are
false detections, so a duplicate lowers Pre_d). A spot counts as identified only when it is a
correct detection AND was assigned its true fibre: a spot given the wrong fibre is detected but
not identified. The truth set T_dm (= T_im) holds the lit fibres bright enough to be seen
(``slrecon.metrics.countable_fibres``) and every fibre correctly detected.

Surface error (``surface_scores``): point-to-surface distances (trimesh.proximity.closest_point)
of the reconstructed points (camera frame, mm) to the frame's ground-truth mesh (``scene.ply``),
mean / std / max, both at the true pose (the simulator knows it) and after a rigid ICP
(``rigid_icp``: point-to-plane onto the mesh's closest points, from the identity; no scaling),
as the paper registers its reconstructions to the scanned mesh.
"""
from __future__ import annotations

from dataclasses import asdict

import numpy as np

from slrecon.metrics import DecodeMetrics, decode_metrics
from slrecon.reconstruct import surface_distances, surface_error_of

__all__ = ["decode_scores", "metrics_dict", "rigid_icp", "surface_scores", "MIN_ICP_POINTS"]

#: Fewer points than this give no ICP (a rigid fit of 6 parameters to a handful of points is meaningless).
MIN_ICP_POINTS = 6


def metrics_dict(m: DecodeMetrics | None) -> dict:
    """The six counts and four ratios (fractions 0..1, NaN when a denominator is 0) as a plain dict."""
    return {} if m is None else m.to_dict()


def decode_scores(centroids_px, assigned_fibre, truth_uv_px, visible, label, countable) -> dict:
    """The paper's decoding scores of one frame (module docstring): centroids_px (N, 2) detections,
    assigned_fibre (N,) fibre per detection (-1 none), truth_uv_px (F, 2), visible (F,) bool,
    label (H, W) fibre per pixel (-1 none) or None, countable (F,) bool truth set."""
    m, _ = decode_metrics(centroids_px, assigned_fibre, truth_uv_px, visible, label, countable)
    return metrics_dict(m)


def rigid_icp(points_mm, mesh, *, max_iterations: int = 50, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Rigid point-to-plane ICP of points_mm (N, 3) onto a trimesh.Trimesh, from the identity: each
    iteration pairs every point with its closest mesh point and that face's normal and solves the
    linearised least squares for a small rotation and a translation. Returns the (4, 4) homogeneous
    transform and the moved points (N, 3)."""
    import trimesh
    from scipy.spatial.transform import Rotation

    p0 = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    T = np.eye(4)
    p = p0.copy()
    for _ in range(max_iterations):
        q, _, face = trimesh.proximity.closest_point(mesh, p)
        n = mesh.face_normals[face]
        A = np.hstack([np.cross(p, n), n])
        x, *_ = np.linalg.lstsq(A, np.einsum("ij,ij->i", q - p, n), rcond=None)
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
        step[:3, 3] = x[3:]
        T = step @ T
        p = p0 @ T[:3, :3].T + T[:3, 3]
        if np.linalg.norm(x) < tol:
            break
    return T, p


def _errors(distances_mm: np.ndarray) -> dict:
    e = asdict(surface_error_of(distances_mm))
    return {"n": e["n"], "mean_mm": e["mean_mm"], "std_mm": e["std_mm"], "max_mm": e["max_mm"],
            "median_mm": e["median_mm"], "rms_mm": e["rms_mm"]}


def surface_scores(points_mm, mesh, *, per_point: bool = False) -> dict:
    """Surface error of points_mm (N, 3) against a trimesh.Trimesh: {"true_pose": {...}, "icp": {...},
    "icp_translation_mm", "icp_rotation_deg"}; each error dict has n, mean_mm, std_mm, max_mm, median_mm,
    rms_mm (NaN without points; "icp" NaN with fewer than MIN_ICP_POINTS). With ``per_point`` also
    "points": {"xyz_mm": (N, 3) the points as reconstructed, "icp_error_mm": (N,) each one's distance
    to the mesh after ICP (NaN without ICP)} for error maps (the paper's Fig. 6)."""
    p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    out = {"true_pose": _errors(surface_distances(p, mesh))}
    if len(p) < MIN_ICP_POINTS:
        out["icp"] = {**_errors(np.zeros(0)), "n": len(p)}
        out["icp_translation_mm"] = out["icp_rotation_deg"] = float("nan")
        if per_point:
            out["points"] = {"xyz_mm": np.round(p, 4).tolist(), "icp_error_mm": [float("nan")] * len(p)}
        return out
    matrix, moved = rigid_icp(p, mesh)
    distance_mm = surface_distances(moved, mesh)
    out["icp"] = _errors(distance_mm)
    if per_point:
        out["points"] = {"xyz_mm": np.round(p, 4).tolist(), "icp_error_mm": np.round(distance_mm, 5).tolist()}
    out["icp_translation_mm"] = float(np.linalg.norm(matrix[:3, 3]))
    cos = np.clip((np.trace(matrix[:3, :3]) - 1) / 2, -1.0, 1.0)
    out["icp_rotation_deg"] = float(np.degrees(np.arccos(cos)))
    return out
