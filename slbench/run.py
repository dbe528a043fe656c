"""Run a suite: render (or reuse) every (scene, pose, camera, seed) frame, decode it with each
method and with the truth correspondences ("manual"), reconstruct with the frame's true
calibration, and score (slbench.score).

Frames are cached in ``cache_dir/<scene>-<pose>-<camera>-s<seed>-<hash>``, the hash (sha256, 16
hex) of the frame's full configuration (``frame_config``: the scene table after overrides, the
pose, camera geometry, filter set (with the file's text), sensor, exposure, spp, seed, slsim's
version); slsim writes a frame directory atomically, so a directory that exists is complete.
A posed frame's own record (``frame.json``) holds the un-posed scene table: ``slsim rerender``
of it renders the scene as in its file; its ``scene.ply`` and truth are the posed scene's.

Results (``run_suite``, JSON-ready): {"suite": config, "versions", "frames": [per frame:
scene, pose, camera, seed, frame (its directory in "cache"), cached, render_s, and per decoder (methods, "manual"):
decode scores, reconstruction counts, surface scores, timings_s {decode, reconstruct}; a method also has the
wavelength estimates of its matched spots and the per-point surface errors (``score_frame``)],
"aggregate": {"scene/camera/decoder": {metric: {median, mean, max, std, n}}}, "timings_s"}.
"""
from __future__ import annotations

import hashlib
import json
import math
import sys
import time
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np

from slbench.score import metrics_dict, surface_scores
from slbench.suite import Pose, SceneSpec, Suite, apply_overrides, camera_label

__all__ = ["frame_config", "frame_hash", "pose_scene", "render_frame", "score_frame", "run_suite", "aggregate",
           "flat_metrics", "group_key", "FLAT_METRICS", "Progress"]

#: Per-frame metrics that are aggregated and compared: name -> path in a decoder's result.
FLAT_METRICS = {
    "sen_d": ("decode", "sen_d"), "pre_d": ("decode", "pre_d"),
    "sen_i": ("decode", "sen_i"), "pre_i": ("decode", "pre_i"),
    "n_points": ("reconstruct", "n_points"),
    "surface_mean_mm": ("surface", "icp", "mean_mm"), "surface_std_mm": ("surface", "icp", "std_mm"),
    "surface_max_mm": ("surface", "icp", "max_mm"),
    "surface_true_mean_mm": ("surface", "true_pose", "mean_mm"),
    "surface_true_std_mm": ("surface", "true_pose", "std_mm"),
    "surface_true_max_mm": ("surface", "true_pose", "max_mm"),
    "decode_s": ("timings_s", "decode"), "reconstruct_s": ("timings_s", "reconstruct"),
}


class Progress:
    """``slbench: [3/16] heart_phantom/yaw10/ms8/s0 ... ETA 42 s`` lines on stderr."""

    def __init__(self, total: int, stream=None):
        self.total, self.stream, self.start, self.done = total, stream or sys.stderr, time.monotonic(), 0

    def __call__(self, label: str) -> None:
        self.done += 1
        elapsed = time.monotonic() - self.start
        eta = elapsed / self.done * (self.total - self.done)
        self.stream.write(f"slbench: [{self.done}/{self.total}] {label}  {elapsed:.0f} s, ETA {eta:.0f} s\n")
        self.stream.flush()


def frame_config(suite: Suite, scene: SceneSpec, pose: Pose, camera: str, seed: int) -> dict:
    """Everything that determines a frame's pixels and truth (JSON-ready; hashed for the cache key)."""
    from importlib import metadata

    from slsim.camera import CameraConfig, load_camera_geometry
    from slsim.filters import filter_record

    size = {k: v for k, v in (("width_px", suite.width_px), ("height_px", suite.height_px)) if v is not None}
    geometry = load_camera_geometry(suite.sensor, **size) if suite.sensor else CameraConfig(**size)
    return {"scene": apply_overrides(scene.table, pose.overrides, source=str(suite.source), field="pose.set"),
            "pose": {k: v for k, v in pose.to_dict().items() if k not in ("name", "set")},
            "camera": geometry.to_dict(), "filter_set": filter_record(camera),
            "sensor": None if suite.sensor is None else asdict(suite.sensor_config()),
            "exposure_ms": suite.exposure_ms, "spp": suite.spp, "seed": seed,
            "slsim": metadata.version("slsim")}


def frame_hash(config: dict) -> str:
    """16 hex digits of the sha256 of the canonical JSON of ``config``."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _rotation(rotate_deg) -> np.ndarray:
    ax, ay, az = np.radians(rotate_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def pose_scene(scene, pose_cfg: dict):
    """The slsim Scene with every shape moved rigidly by ``pose_cfg`` (frame_config's "pose")."""
    if not any(pose_cfg["rotate_deg"]) and not any(pose_cfg["translate_mm"]):
        return scene
    centre = np.asarray(pose_cfg["center_mm"] if pose_cfg["center_mm"] is not None
                        else scene.combined_mesh().bounds.mean(axis=0), dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = _rotation(pose_cfg["rotate_deg"])
    T[:3, 3] = centre - T[:3, :3] @ centre + np.asarray(pose_cfg["translate_mm"], dtype=np.float64)
    return scene.transformed(T)


def render_frame(config: dict, out_dir: Path, *, source: str = "<suite>") -> float:
    """Render the frame of ``config`` (frame_config) into out_dir (atomically); seconds taken."""
    from slsim.camera import CameraConfig
    from slsim.filters import load_filter_set
    from slsim.pipeline import make_frame, write_frame
    from slsim.projector import Projector
    from slsim.scene import scene_from_dict
    from slsim.sensor import SensorConfig
    from slsim.settings import RenderSettings

    t0 = time.perf_counter()
    scene = pose_scene(scene_from_dict(config["scene"], source=source), config["pose"])
    filter_set = load_filter_set(config["filter_set"]["spec"])
    sensor = None if config["sensor"] is None else SensorConfig(**config["sensor"])
    exposure = None if config["exposure_ms"] is None else config["exposure_ms"] * 1e-3
    frame = make_frame(scene, CameraConfig(**config["camera"]), filter_set, Projector(),
                       RenderSettings(spp=config["spp"], seed=config["seed"]), sensor=sensor, exposure_s=exposure)
    write_frame(frame, out_dir, scene=scene, peak_wavelength_nm=filter_set.peak_wavelength_nm)
    return time.perf_counter() - t0


def _reconstruct(calibration, uv, fibre, mesh, *, per_point: bool = False) -> tuple[dict, dict, float]:
    from slrecon.reconstruct import triangulate_spots

    t0 = time.perf_counter()
    rec = triangulate_spots(calibration, uv, fibre)
    seconds = time.perf_counter() - t0
    return rec.counts(), surface_scores(rec.points_mm, mesh, per_point=per_point), seconds


def _wavelengths(res, calibration) -> dict:
    """The decoder's wavelength estimate of each detection matched to a true fibre (the paper's Fig. 3):
    {"fibre", "true_nm" (the fibre's centre wavelength), "estimated_nm", "uncertainty_nm"} lists."""
    if res.match is None or calibration.centre_wavelength_nm is None:
        return {"fibre": [], "true_nm": [], "estimated_nm": [], "uncertainty_nm": []}
    fibre = np.asarray(res.match.truth_fibre)
    ok = (fibre >= 0) & np.isfinite(res.wavelength_nm)
    return {"fibre": fibre[ok].tolist(),
            "true_nm": np.round(calibration.centre_wavelength_nm[fibre[ok]], 3).tolist(),
            "estimated_nm": np.round(res.wavelength_nm[ok], 3).tolist(),
            "uncertainty_nm": np.round(res.wavelength_unc_nm[ok], 3).tolist()}


def score_frame(frame_dir: Path, methods, *, manual: bool = True, identify_options=None) -> dict:
    """Decode (each method, and "manual" = truth correspondences), reconstruct with the true
    calibration and score one frame directory: {decoder: {decode, reconstruct, surface, timings_s}};
    a decoder method's entry also has "wavelengths" (``_wavelengths``) and surface "points" (per-point
    error after ICP, slbench.score.surface_scores).
    identify_options : slrecon.identify.IdentifyOptions for the decoder (None: its defaults)."""
    import trimesh

    from slrecon.calibrate import truth_calibration
    from slrecon.decode import decode_frame
    from slrecon.io import read_frame

    fd = read_frame(frame_dir)
    calibration = truth_calibration(frame_dir)
    mesh = trimesh.load(frame_dir / "scene.ply", force="mesh")
    out = {}
    for method in methods:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = decode_frame(fd, method=method, calibration=calibration, identify_options=identify_options)
        decode_s = time.perf_counter() - t0
        counts, surface, rec_s = _reconstruct(calibration, res.centroids_px, res.identification.fibre_id, mesh,
                                              per_point=True)
        out[method] = {"decode": metrics_dict(res.metrics), "reconstruct": counts, "surface": surface,
                       "wavelengths": _wavelengths(res, calibration),
                       "timings_s": {"decode": decode_s, "reconstruct": rec_s,
                                     "decoder_stages": dict(res.timings_s)}}
    if manual:
        sp = fd.truth["spots"]
        vis = np.asarray(sp["status"]) == "visible"
        uv = np.stack([sp["u_px"], sp["v_px"]], axis=1).astype(np.float64)[vis]
        fid = np.asarray(sp["fibre_id"], dtype=np.int64)[vis]
        counts, surface, rec_s = _reconstruct(calibration, uv, fid, mesh)
        n = int(vis.sum())
        out["manual"] = {"decode": {"T_da": n, "T_dm": n, "T_dc": n, "T_ia": n, "T_im": n, "T_ic": n,
                                    "sen_d": 1.0, "pre_d": 1.0, "sen_i": 1.0, "pre_i": 1.0},
                         "reconstruct": counts, "surface": surface,
                         "timings_s": {"decode": 0.0, "reconstruct": rec_s}}
    return out


def flat_metrics(decoder_result: dict) -> dict[str, float]:
    """FLAT_METRICS of one decoder's per-frame result (NaN where absent)."""
    out = {}
    for name, path in FLAT_METRICS.items():
        node = decoder_result
        for key in path:
            node = node.get(key) if isinstance(node, dict) else None
        out[name] = float("nan") if node is None else float(node)
    return out


def _stat(values: list[float]) -> dict:
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=np.float64)
    if not len(v):
        return {"median": None, "mean": None, "max": None, "std": None, "n": 0}
    return {"median": float(np.median(v)), "mean": float(np.mean(v)), "max": float(np.max(v)),
            "std": float(np.std(v)), "n": len(v)}


def group_key(scene: str, camera: str, decoder: str) -> str:
    """``scene/camera/decoder``, the camera by slbench.suite.camera_label (a filter file: its stem)."""
    return f"{scene}/{camera_label(camera)}/{decoder}"


def aggregate(frames: list[dict]) -> dict:
    """{"scene/camera/decoder": {metric: {median, mean, max, std, n}}} over the frames (poses x seeds);
    NaN values (e.g. Pre_i with nothing identified) are left out of a statistic."""
    groups: dict[str, list[dict]] = {}
    for f in frames:
        for decoder, result in f["decoders"].items():
            groups.setdefault(group_key(f["scene"], f["camera"], decoder), []).append(flat_metrics(result))
    return {key: {m: _stat([r[m] for r in rows]) for m in FLAT_METRICS} for key, rows in groups.items()}


def _json_ready(x):
    if isinstance(x, dict):
        return {str(k): _json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_ready(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def run_suite(suite: Suite, cache_dir: str | Path, *, progress: Progress | None = None) -> dict:
    """Render / reuse, decode, reconstruct and score every frame of ``suite`` (module docstring)."""
    from slsim.pipeline import _versions

    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    progress = progress or Progress(suite.n_frames)
    frames, t0 = [], time.perf_counter()
    for scene in suite.scenes:
        for pose in scene.poses:
            for camera in suite.cameras:
                for seed in suite.seeds:
                    cfg = frame_config(suite, scene, pose, camera, seed)
                    cam_name = camera_label(camera).replace(":", "_")
                    frame_dir = cache / f"{scene.name}-{pose.name}-{cam_name}-s{seed}-{frame_hash(cfg)}"
                    cached = (frame_dir / "frame.json").is_file()
                    render_s = 0.0 if cached else render_frame(cfg, frame_dir, source=str(scene.file))
                    frames.append({"scene": scene.name, "pose": pose.name, "camera": camera, "seed": seed,
                                   "frame": frame_dir.name, "cached": cached, "render_s": render_s,
                                   "decoders": score_frame(frame_dir, suite.methods, manual=suite.manual,
                                                           identify_options=suite.identify_options())})
                    progress(f"{scene.name}/{pose.name}/{cam_name}/s{seed}{' (cached)' if cached else ''}")
    return _json_ready({"format": "slbench-results/1", "suite": suite.to_dict(), "versions": _versions(),
                        "cache": str(cache),
                        "frames": frames, "aggregate": aggregate(frames),
                        "timings_s": {"total": time.perf_counter() - t0,
                                      "render": sum(f["render_s"] for f in frames)}})
