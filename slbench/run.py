"""Run a suite: render (or reuse) every (scene, pose, camera, seed) frame, decode it with each
method and with the truth correspondences ("manual"), reconstruct with the frame's true
calibration (or the suite's ``calibration``, slbench.suite: an estimated one, used for decoding too),
and score (slbench.score) against the frame's ground truth.

Frames are cached in ``cache_dir/<scene>-<pose>-<camera>-s<seed>-<digest>``, the digest of the
frame's specification (slsim.spec.FrameSpec: the scene table after overrides with the pose as its
``[pose]`` table, camera geometry, filter set (with the file's text), sensor, probe, capture,
render settings, exposure; ``frame_spec_of``) and slsim's version; slsim writes a frame directory
atomically, so a directory that exists is complete. ``slsim rerender`` of a cached frame renders
it again as it is, pose included.

Results (``run_suite``, JSON-ready): {"suite": config, "versions", "frames": [per frame:
scene, pose, camera, seed, frame (its directory in "cache"), cached, render_s, and per decoder (methods, "manual"):
decode scores, reconstruction counts, surface scores, timings_s {decode, reconstruct}; a method also has the
wavelength estimates of its matched spots and the per-point surface errors (``score_frame``)],
"aggregate": {"scene/camera/decoder": {metric: {median, mean, max, std, n}}}, "timings_s"}.
"""
from __future__ import annotations

import hashlib
import math
import time
import warnings
from pathlib import Path

import numpy as np

from slbench.score import metrics_dict, surface_scores
from slbench.suite import Pose, SceneSpec, Suite, apply_overrides, camera_label
from slio.errors import InputError
from slio.frame import FrameFormatError
from slio.jsonable import json_ready
from slio.progress import Progress, ProgressLine
from slio.validate import ConfigError

__all__ = ["frame_spec_of", "render_frame", "score_frame", "run_suite", "aggregate", "flat_metrics", "group_key",
           "FLAT_METRICS", "FrameCounter", "cache_name", "RESULTS_FORMAT"]

#: the format of run_suite's results (a results file's "format")
RESULTS_FORMAT = "slbench-results/1"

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


class FrameCounter:
    """Counts the frames of a run done and shows each on a progress line (slio.progress):
    ``[####------]  40%  [16/40] heart_phantom/yaw10/ms8/s0 (cached)  42.0 s, ETA 63 s``."""

    def __init__(self, total: int, progress: Progress | None = None):
        self.total, self.done = max(total, 1), 0
        self.progress = progress if progress is not None else ProgressLine(every_s=0.0)

    def __call__(self, label: str) -> None:
        self.done += 1
        self.progress(self.done / self.total, f"[{self.done}/{self.total}] {label}")


def cache_name(scene: str, pose: str, camera: str, seed: int, spec) -> str:
    """The frame's cache directory name: readable parts, then 16 hex digits of the sha256 of its spec's
    digest and slsim's version (a new slsim renders its frames anew). The name is one path component,
    not hidden, so the frame stays inside the cache whatever built the suite (load_suite checks the
    names it reads: slbench.suite.check_name); ConfigError otherwise."""
    from importlib import metadata

    key = hashlib.sha256(f"{spec.digest} slsim {metadata.version('slsim')}".encode()).hexdigest()[:16]
    name = f"{scene}-{pose}-{camera}-s{seed}-{key}"
    if name.startswith(".") or any(sep in name for sep in ("/", "\\", "\0")):
        raise ConfigError(f"frame cache: {name!r}: a scene, pose or camera name with a path separator or a leading "
                          f"dot would put the frame outside the cache")
    return name


def frame_spec_of(suite: Suite, scene: SceneSpec, pose: Pose, camera: str, seed: int):
    """The slsim FrameSpec of one frame of the suite: the scene table after the pose's overrides, with
    the pose's rigid move as the scene's ``[pose]`` table, the camera, the sensor (with the suite's
    ``sensor_set``, its optics with ``optics_set``), the probe (with ``probe_set``), capture, render settings
    (spp, the seed) and exposure."""
    from slsim.settings import CaptureSettings, RenderSettings
    from slsim.spec import frame_spec

    table = apply_overrides(scene.table, pose.overrides, source=str(suite.source), field="pose.set")
    move = pose.scene_pose()
    if move is not None:
        table["pose"] = move
    try:
        return frame_spec(table, scene_source=str(scene.file), camera=camera, sensor=suite.sensor,
                          sensor_overrides=dict(suite.sensor_set), width_px=suite.width_px, height_px=suite.height_px,
                          probe=suite.probe_config(), capture=CaptureSettings(**dict(suite.capture)),
                          render=RenderSettings(**{**dict(suite.render), "spp": suite.spp, "seed": seed}),
                          exposure_s=None if suite.exposure_ms is None else suite.exposure_ms * 1e-3,
                          optics_overrides=dict(suite.optics_set))
    except InputError as exc:
        raise ConfigError(f"{suite.source}: scene {scene.name!r}, pose {pose.name!r}, camera {camera!r}: {exc}") from None


def render_frame(spec, out_dir: Path) -> float:
    """Render the frame of ``spec`` (an slsim FrameSpec) into out_dir (atomically); seconds taken."""
    from slsim.pipeline import make_frame, write_frame

    t0 = time.perf_counter()
    write_frame(make_frame(spec), out_dir)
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


def score_frame(frame_dir: Path, methods, *, manual: bool = True, identify_options=None, calibration=None) -> dict:
    """Decode (each method, and "manual" = truth correspondences), reconstruct with the true
    calibration and score one frame directory: {decoder: {decode, reconstruct, surface, timings_s}};
    a decoder method's entry also has "wavelengths" (``_wavelengths``) and surface "points" (per-point
    error after ICP, slbench.score.surface_scores).
    identify_options : slrecon.identify.IdentifyOptions for the decoder (None: its defaults).
    calibration : slrecon.geometry.Calibration to decode and reconstruct with instead of the frame's
    true one (an estimated calibration; None: the truth). The scores are against the frame's truth
    either way (its mesh, its spots, its fibres' wavelengths)."""
    from slrecon.calibrate import truth_calibration
    from slrecon.decode import decode_frame
    from slrecon.inputs import read_frame
    from slrecon.reconstruct import load_mesh

    fd = read_frame(frame_dir)
    truth = truth_calibration(frame_dir)
    calibration = truth if calibration is None else calibration
    mesh = load_mesh(frame_dir / "scene.ply")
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
                       "wavelengths": _wavelengths(res, truth),
                       "timings_s": {"decode": decode_s, "reconstruct": rec_s,
                                     "decoder_stages": dict(res.timings_s)}}
    if manual:
        uv, fid = fd.truth_correspondences()
        counts, surface, rec_s = _reconstruct(calibration, uv, fid, mesh)
        n = len(fid)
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


def run_suite(suite: Suite, cache_dir: str | Path, *, progress: FrameCounter | None = None) -> dict:
    """Render / reuse, decode, reconstruct and score every frame of ``suite`` (module docstring)."""
    from slsim.pipeline import package_versions

    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    progress = progress or FrameCounter(suite.n_frames)
    calibrations = {camera: suite.calibration_for(camera) for camera in suite.cameras}
    frames, t0 = [], time.perf_counter()
    for scene in suite.scenes:
        for pose in scene.poses:
            for camera in suite.cameras:
                for seed in suite.seeds:
                    spec = frame_spec_of(suite, scene, pose, camera, seed)
                    cam_name = camera_label(camera).replace(":", "_")
                    frame_dir = cache / cache_name(scene.name, pose.name, cam_name, seed, spec)
                    cached = (frame_dir / "frame.json").is_file()
                    render_s = 0.0 if cached else render_frame(spec, frame_dir)
                    try:
                        decoders = score_frame(frame_dir, suite.methods, manual=suite.manual,
                                               identify_options=suite.identify_options(),
                                               calibration=calibrations[camera])
                    except FrameFormatError as exc:
                        if not cached:
                            raise
                        raise FrameFormatError(f"{exc}: a damaged frame in the cache (remove {frame_dir.name} "
                                               f"and it is rendered again)") from None
                    frames.append({"scene": scene.name, "pose": pose.name, "camera": camera, "seed": seed,
                                   "frame": frame_dir.name, "cached": cached, "render_s": render_s,
                                   "decoders": decoders})
                    progress(f"{scene.name}/{pose.name}/{cam_name}/s{seed}{' (cached)' if cached else ''}")
    return json_ready({"format": RESULTS_FORMAT, "suite": suite.to_dict(), "versions": package_versions(),
                        "cache": str(cache),
                        "frames": frames, "aggregate": aggregate(frames),
                        "timings_s": {"total": time.perf_counter() - t0,
                                      "render": sum(f["render_s"] for f in frames)}})
