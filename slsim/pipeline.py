"""One labelled frame from configs: render (Mitsuba) + truth (ray casting) + calibration + record.

The record stored in every frame holds everything needed to render it again bit for bit:
``render_record(frame.record)`` reproduces ``frame.image`` exactly (same variant and versions).
"""
from __future__ import annotations

import hashlib
import platform
import tempfile
from dataclasses import asdict, replace
from importlib import metadata
from pathlib import Path

import numpy as np

from slsim import backend, bayer, preview, shapes, spectra
from slsim import sensor as sensor_model
from slsim.camera import CameraConfig
from slsim.config import ConfigError, read_toml
from slsim.filters import FilterSet, filter_record, load_filter_set
from slsim.frame import ELECTRON_UNITS, RADIANCE_UNITS, Frame, save_frame
from slsim.projector import Projector, ProjectorConfig
from slsim.sensor import SensorConfig
from slsim.settings import CaptureSettings, Progress, RenderSettings
from slsim.scene import Scene, scene_from_dict
from slsim.truth import pixel_truth, spot_truth, true_calibration

RECORD_VERSION = 1


def _versions() -> dict[str, str]:
    names = ("mitsuba", "drjit", "numpy", "trimesh", "colour-science", "embreex")
    found = {}
    for name in names:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "not installed"
    found["slsim"] = metadata.version("slsim")
    found["python"] = platform.python_version()
    found["spectra_sha256sums"] = hashlib.sha256((spectra.SPECTRA_DIR / "SHA256SUMS").read_bytes()).hexdigest()
    return found


def _filter_from_record(record: dict) -> FilterSet:
    if "file_text" not in record:
        return load_filter_set(record["spec"])
    suffix = record.get("file_suffix", Path(record["spec"]).suffix)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"filters{suffix}"
        path.write_text(record["file_text"])
        loaded = load_filter_set(str(path))
    return FilterSet(spec=record["spec"], names=loaded.names, transmission=loaded.transmission)


def _band_seed(seed: int, exposure: int) -> int:
    """A distinct, reproducible random stream for each exposure of a frame."""
    return (seed * 1_000_003 + exposure) % (2**31)


def make_frame(scene: Scene, camera: CameraConfig, filter_set: FilterSet, projector: Projector,
               settings: RenderSettings, *, capture: CaptureSettings = CaptureSettings(),
               sensor: SensorConfig | None = None, exposure_s: float | None = None,
               variant: str | None = None, white_image: bool = False, progress: Progress | None = None) -> Frame:
    """Render and label one frame.

    ``capture``: one snapshot, or one exposure per channel (filter wheel) at the capture frame
    rate, each with the scene moved by its motion and with its own truth. ``sensor``: when given,
    the render is in photo-electrons and the sensor model writes ``raw_dn`` / ``image_dn``
    (``exposure_s`` None: auto-exposure per exposure). ``variant`` as in backend.select_variant.
    ``white_image``: also render the scene under the endoscope's white light alone (projector off,
    all channels at once, the first exposure's pose) into ``white_image`` (and ``white_image_dn``
    through the sensor, auto-exposed on its own): the calibration and texture image.
    """
    chosen = backend.select_variant(variant)
    from slsim.render import render_image  # needs the variant set

    progress = progress or (lambda fraction, message: None)
    mode = capture.resolve(filter_set.spec)
    everything = list(range(filter_set.n_channels))
    groups = [everything] if mode == "snapshot" else [[c] for c in everything]  # channels of each exposure
    times = [e / capture.frame_rate_hz if mode == "sequential" else 0.0 for e in range(len(groups))]
    # a static scene looks the same at every exposure: render all channels and trace the truth once
    passes = list(zip(times, groups, strict=True)) if scene.motion is not None else [(0.0, everything)]
    rendered_set = filter_set if sensor is None else sensor_model.electron_filter_set(filter_set, sensor)
    image = np.empty((camera.height_px, camera.width_px, filter_set.n_channels), dtype=np.float32)
    truth_at = {}
    for p, (time_s, channels) in enumerate(passes):
        moved = scene.at_time(time_s)

        def report(fraction: float, message: str, p: int = p) -> None:
            progress((p + fraction) / len(passes), f"pass {p + 1}/{len(passes)}: {message}")

        image[..., channels] = render_image(moved, camera, rendered_set.subset(channels), projector,
                                            replace(settings, seed=_band_seed(settings.seed, p)), report)
        mesh = moved.combined_mesh()
        truth_at[time_s] = (spot_truth(moved, camera, projector, mesh), pixel_truth(moved, camera, projector, mesh))
    if white_image:
        white = render_image(scene.at_time(times[0]), camera, rendered_set, projector,
                             replace(settings, illumination="white", seed=_band_seed(settings.seed, 2000)),
                             lambda fraction, message: progress(1.0, f"white light: {message}"))
    truths = [(t, *truth_at[t if scene.motion is not None else 0.0]) for t in times]
    _, spots, pixels = truths[0]
    record = {
        "record_version": RECORD_VERSION, "variant": chosen, "versions": _versions(),
        "scene": scene.record, "camera": camera.to_dict(), "filter_set": filter_record(filter_set.spec),
        "projector": projector.config.to_dict(), "render": settings.to_dict(), "capture": capture.to_dict(),
        "sensor": None if sensor is None else asdict(sensor), "exposure_s": exposure_s,
        "white_image": white_image,
    }
    optional: dict = {}
    if mode == "sequential":
        optional.update(band_time_s=np.array([t for t, _, _ in truths]),
                        band_spot_uv_px=np.stack([s.uv_px for _, s, _ in truths]),
                        band_spot_status=np.stack([s.status for _, s, _ in truths]).astype(np.int8),
                        band_label=np.stack([p.label for _, _, p in truths]))
    units = RADIANCE_UNITS
    if sensor is not None:
        image, sensor_arrays = _expose(image, groups, camera, sensor, exposure_s, settings.seed, mode)
        optional.update(sensor_arrays)
        units = ELECTRON_UNITS
        if white_image:
            white, white_arrays = _expose(white, [everything], camera, sensor, None, settings.seed + 1, "snapshot")
            optional["white_image_dn"] = white_arrays["image_dn"]
    if white_image:
        optional["white_image"] = white
    return Frame(image=image, channels=filter_set.names, depth_mm=pixels.depth_mm, normal=pixels.normal,
                 label=pixels.label, spots=spots.table(), calibration=true_calibration(camera, projector, scene),
                 record=record, image_units=units, **optional)


def _expose(radiance: np.ndarray, groups: list[list[int]], camera: CameraConfig, sensor: SensorConfig,
            exposure_s: float | None, seed: int, mode: str) -> tuple[np.ndarray, dict]:
    """Sensor stage: electron-weighted radiance (H, W, C) -> (mean electrons, raw/processed DN arrays)."""
    rate = sensor_model.electron_rate(radiance, camera, sensor)
    bayer_rgb = mode == "snapshot" and rate.shape[2] == 3
    # auto-exposure reads the channels themselves (a mosaic's neighbours are other colours)
    if exposure_s is not None:
        per_channel = np.full(rate.shape[2], exposure_s)
    else:
        per_channel = sensor_model.auto_exposure(rate, sensor, per_channel=mode == "sequential")
        per_channel = np.broadcast_to(per_channel, (rate.shape[2],))
    exposures = per_channel[[channels[0] for channels in groups]]
    electrons = rate * per_channel.astype(np.float32)
    noise_seed = _band_seed(seed, 1000)
    if bayer_rgb:
        raw = sensor_model.expose(bayer.mosaic(rate), sensor, float(exposures[0]), seed=noise_seed)
    else:
        raw = sensor_model.expose(rate, sensor, per_channel, seed=noise_seed)
    image_dn = bayer.demosaic(raw) if bayer_rgb else raw
    return electrons, {"raw_dn": raw, "image_dn": image_dn, "exposure_s": exposures}


def render_record(record: dict, *, progress: Progress | None = None) -> Frame:
    """Render a frame again from its record (``frame.record``)."""
    projector_cfg = dict(record["projector"])
    projector_cfg["damaged_fibres"] = tuple(tuple(p) for p in projector_cfg.get("damaged_fibres", ()))
    sensor = None if record.get("sensor") is None else sensor_model.SensorConfig(**record["sensor"])
    return make_frame(scene_from_dict(record["scene"], source="frame record: scene"),
                      CameraConfig(**record["camera"]), _filter_from_record(record["filter_set"]),
                      Projector(ProjectorConfig(**projector_cfg)), RenderSettings(**record["render"]),
                      capture=CaptureSettings(**record.get("capture", {})), sensor=sensor,
                      exposure_s=record.get("exposure_s"), variant=record["variant"],
                      white_image=record.get("white_image", False), progress=progress)


def write_frame(frame: Frame, out_dir: str | Path, *, overwrite: bool = False,
                scene: Scene | None = None, peak_wavelength_nm: np.ndarray | None = None) -> Path:
    """Save a frame with its previews (and the ground-truth mesh when ``scene`` is given)."""
    peaks = (peak_wavelength_nm if peak_wavelength_nm is not None
             else _filter_from_record(frame.record["filter_set"]).peak_wavelength_nm)
    picture = preview.false_colour(frame.image, peaks)
    visible = frame.visible
    labelled = preview.draw_labels(picture, np.column_stack([frame.spots["u_px"], frame.spots["v_px"]])[visible],
                                   frame.spots["fibre_id"][visible])
    extra = {"preview.png": lambda p: preview.write_png(p, picture),
             "labels.png": lambda p: preview.write_png(p, labelled)}
    if frame.image_dn is not None:
        signal_dn = frame.image_dn.astype(np.float32) - frame.record["sensor"]["black_level_dn"]
        camera_picture = preview.false_colour(np.clip(signal_dn, 0.0, None), peaks)
        extra["preview_dn.png"] = lambda p: preview.write_png(p, camera_picture)
    if frame.white_image is not None:
        white = frame.white_image if frame.white_image_dn is None else np.clip(
            frame.white_image_dn.astype(np.float32) - frame.record["sensor"]["black_level_dn"], 0.0, None)
        white_picture = preview.false_colour(white, peaks)
        extra["white.png"] = lambda p: preview.write_png(p, white_picture)
    if scene is not None:
        extra["scene.ply"] = lambda p: scene.combined_mesh().export(p)
    return save_frame(frame, out_dir, overwrite=overwrite, extra_files=extra)


CALIBRATION_SCENE = Path(__file__).resolve().parents[1] / "scenes" / "calibration.toml"


def render_calibration_set(out_dir: str | Path, *, camera: CameraConfig, filter_set: FilterSet,
                           settings: RenderSettings, n_poses: int = 8, n_field_poses: int = 8,
                           sensor: SensorConfig | None = None,
                           scene_file: str | Path = CALIBRATION_SCENE, capture: CaptureSettings | None = None,
                           progress: Progress | None = None) -> list[Path]:
    """Render the calibration target for ``slrecon calibrate``: ``out_dir/pose{i}``, each a frame holding
    the SL image and the white-light image (``white_image[_dn]``).

    Poses 0..n_poses-1 are the standard, spot-carrying poses (shapes.checkerboard_pose); then
    ``n_field_poses`` more spread the board over the whole field of view (shapes.checkerboard_field_pose:
    mostly for the camera's intrinsics and distortion). ``scene_file``'s first shape must be a
    checkerboard. Poses already on disk (complete: frames are written atomically) are kept, so an
    interrupted set resumes where it stopped. Returns the pose directories.
    """
    from slsim.scene import scene_from_dict

    base = read_toml(scene_file, what="calibration scene")
    board = (base.get("shape") or [{}])[0]
    if board.get("type") != "checkerboard":
        raise ConfigError(f"{scene_file}: shape[0].type: expected 'checkerboard' (a calibration target), "
                          f"got {board.get('type')!r}")
    for key in ("center_mm", "normal", "rotation_deg", "pose_index", "n_poses"):
        board.pop(key, None)
    layout = {k: board[k] for k in ("squares", "square_mm") if k in board}
    progress = progress or (lambda fraction, message: None)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    poses, total = [], n_poses + n_field_poses
    for i in range(total):
        target = out_dir / f"pose{i}"
        poses.append(target)
        if (target / "frame.json").is_file():
            continue
        pose = (shapes.checkerboard_pose(index=i, n_poses=n_poses, **layout) if i < n_poses
                else shapes.checkerboard_field_pose(index=i - n_poses, n_poses=n_field_poses, **layout))
        scene = scene_from_dict({**base, "shape": [{**board, **pose}, *base["shape"][1:]]},
                                source=f"{scene_file} (pose {i})")

        def report(fraction: float, message: str, i: int = i) -> None:
            progress((i + fraction) / total, f"pose {i + 1}/{total}: {message}")

        frame = make_frame(scene, camera, filter_set, Projector(), replace(settings, seed=settings.seed + i),
                           capture=capture or CaptureSettings(), sensor=sensor, white_image=True, progress=report)
        write_frame(frame, target, scene=scene, peak_wavelength_nm=filter_set.peak_wavelength_nm)
    progress(1.0, f"{total} poses")
    return poses
