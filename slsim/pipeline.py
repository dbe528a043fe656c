"""One labelled frame from its specification: render (Mitsuba) + truth (ray casting) + calibration + record.

``make_frame(spec)`` renders a ``slsim.spec.FrameSpec``. The record stored in every frame is the
spec plus the Mitsuba variant and the versions: ``render_record(frame.record)`` reproduces
``frame.image`` exactly (same variant and versions). ``write_frame`` saves a frame with its
previews and ground-truth mesh (slio.frame: atomically).
"""
from __future__ import annotations

import hashlib
import platform
from dataclasses import replace
from functools import lru_cache
from importlib import metadata
from pathlib import Path

import numpy as np

from slio.filters import filter_set_from_record
from slio.frame import ELECTRON_UNITS, RADIANCE_UNITS, Frame, save_frame
from slio.progress import Progress
from slio.timing import NO_STAGES, Stages
from slio.validate import ConfigError, read_toml
from slsim import backend, bayer, optics, preview, shapes, spectra
from slsim import sensor as sensor_model
from slsim.camera import CameraConfig
from slsim.grid import on_grid
from slsim.projector import Projector, ProjectorConfig
from slsim.scene import built_scene
from slsim.sensor import SensorConfig
from slsim.spec import RECORD_VERSION, FrameSpec
from slsim.truth import pixel_truth, spot_truth, true_calibration

__all__ = ["make_frame", "render_record", "write_frame", "render_calibration_set", "package_versions",
           "CALIBRATION_SCENE"]


def package_versions() -> dict[str, str]:
    """The versions a frame's record holds: the renderer's packages, slsim, Python, the spectra data."""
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


@lru_cache(maxsize=8)
def _projector(config: ProjectorConfig) -> Projector:
    """The probe of a config, built once per process (its spectra and beam tables are costly)."""
    return Projector(config)


def _band_seed(seed: int, exposure: int) -> int:
    """A distinct, reproducible random stream for each exposure of a frame."""
    return (seed * 1_000_003 + exposure) % (2**31)


def make_frame(spec: FrameSpec, *, variant: str | None = None, progress: Progress | None = None,
               stages: Stages = NO_STAGES) -> Frame:
    """Render and label the frame of ``spec``.

    ``spec.capture``: one snapshot, or one exposure per channel (filter wheel) at the capture frame
    rate, each with the scene moved by its motion and with its own truth. ``spec.sensor``: when
    given, the render is in photo-electrons and the sensor model writes ``raw_dn`` / ``image_dn``
    (``spec.exposure_s`` None: auto-exposure per exposure). ``variant`` as in backend.select_variant.
    ``spec.white_image``: also render the scene under the endoscope's white light alone (projector off,
    all channels at once, the first exposure's pose) into ``white_image`` (and ``white_image_dn``
    through the sensor, auto-exposed on its own): the calibration and texture image. ``spec.optics``:
    the rendered bands (and the white image) pass the endoscope's optics (slsim.optics) before the
    sensor (defocused by the depth truth); the truth (spots, labels, depth) stays the geometric ray-cast
    one, without blur or lateral chromatic aberration. ``stages``:
    records the wall and CPU seconds of scene, render, truth, white light and sensor (slio.timing).
    """
    spec.check_memory()
    chosen = backend.select_variant(variant)
    from slsim.render import render_image  # needs the variant set

    with stages("scene"):
        scene = built_scene(spec.scene, source="frame spec: scene")
        filter_set = on_grid(filter_set_from_record(spec.filter_set, where="frame spec: filter_set"))
        projector = _projector(spec.probe)
    camera, settings, capture, sensor = spec.camera, spec.render, spec.capture, spec.sensor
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

        with stages("render"):
            image[..., channels] = render_image(moved, camera, rendered_set.subset(channels), projector,
                                                replace(settings, seed=_band_seed(settings.seed, p)), report)
        with stages("truth"):
            mesh = moved.combined_mesh()
            truth_at[time_s] = (spot_truth(moved, camera, projector, mesh),
                                pixel_truth(moved, camera, projector, mesh))
    if spec.white_image:
        with stages("white light"):
            white = render_image(scene.at_time(times[0]), camera, rendered_set, projector,
                                 replace(settings, illumination="white", seed=_band_seed(settings.seed, 2000)),
                                 lambda fraction, message: progress(1.0, f"white light: {message}"))
    truths = [(t, *truth_at[t if scene.motion is not None else 0.0]) for t in times]
    if not spec.optics.is_ideal:
        with stages("optics"):
            depth = None
            if spec.optics.defocus:  # each channel blurred by the depth of the pass that rendered it
                depth_of = {c: truth_at[t][1].depth_mm for t, channels in passes for c in channels}
                depth = depth_of[0] if len(passes) == 1 else np.stack([depth_of[c] for c in everything])
            image = _through_optics(image, spec.optics, camera, filter_set, depth)
            if spec.white_image:
                white = _through_optics(white, spec.optics, camera, filter_set, truths[0][2].depth_mm)
    _, spots, pixels = truths[0]
    record = {"record_version": RECORD_VERSION, "variant": chosen, "versions": package_versions(), **spec.to_dict()}
    optional: dict = {}
    if mode == "sequential":
        optional.update(band_time_s=np.array([t for t, _, _ in truths]),
                        band_spot_uv_px=np.stack([s.uv_px for _, s, _ in truths]),
                        band_spot_status=np.stack([s.status for _, s, _ in truths]).astype(np.int8),
                        band_label=np.stack([p.label for _, _, p in truths]))
    units = RADIANCE_UNITS
    if sensor is not None:
        with stages("sensor"):
            image, sensor_arrays = _expose(image, groups, camera, sensor, spec.exposure_s, settings.seed, mode)
            optional.update(sensor_arrays)
            units = ELECTRON_UNITS
            if spec.white_image:
                white, white_arrays = _expose(white, [everything], camera, sensor, None, settings.seed + 1,
                                              "snapshot")
                optional["white_image_dn"] = white_arrays["image_dn"]
    if spec.white_image:
        optional["white_image"] = white
    return Frame(image=image, channels=filter_set.names, depth_mm=pixels.depth_mm, normal=pixels.normal,
                 label=pixels.label, spots=spots.table(), calibration=true_calibration(camera, projector, scene),
                 record=record, image_units=units, **optional)


def _through_optics(image: np.ndarray, config: optics.OpticsConfig, camera: CameraConfig, filter_set,
                    depth_mm: np.ndarray | None) -> np.ndarray:
    """Optics stage (slsim.optics): the rendered bands (H, W, C) through the endoscope, each at its centre
    wavelength, about the principal point, defocused by ``depth_mm`` ((H, W) or (C, H, W): the pixel truth's
    depth; None without defocus). The truth stays the geometric (ray-cast) one."""
    K = camera.K
    return optics.apply_optics(image, config, band_wavelength_nm=optics.band_centres_nm(filter_set),
                               principal_point_px=(float(K[0, 2]), float(K[1, 2])), focal_px=camera.focal_px,
                               pixel_pitch_um=camera.pixel_pitch_um, depth_mm=depth_mm)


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
    version = record.get("record_version") if isinstance(record, dict) else None
    return make_frame(FrameSpec.from_dict(record, source="frame record", version=version),
                      variant=record.get("variant"), progress=progress)


def write_frame(frame: Frame, out_dir: str | Path, *, overwrite: bool = False, stages: Stages = NO_STAGES) -> Path:
    """Save a frame (slio.frame.save_frame) with its previews and the ground-truth mesh of its scene.
    ``stages``: records the seconds of the previews and of the write."""
    with stages("previews"):
        filter_set = on_grid(filter_set_from_record(frame.record["filter_set"]))
        peaks = filter_set.peak_wavelength_nm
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
        scene = built_scene(frame.record["scene"], source="frame record: scene")
        extra["scene.ply"] = lambda p: scene.combined_mesh().export(p)
    with stages("write"):
        return save_frame(frame, out_dir, overwrite=overwrite, extra_files=extra)


CALIBRATION_SCENE = Path(__file__).resolve().parents[1] / "scenes" / "calibration.toml"


def render_calibration_set(out_dir: str | Path, base: FrameSpec, *, n_poses: int = 8, n_field_poses: int = 8,
                           scene_file: str | Path = CALIBRATION_SCENE,
                           progress: Progress | None = None) -> list[Path]:
    """Render the calibration target for ``slrecon calibrate``: ``out_dir/pose{i}``, each a frame holding
    the SL image and the white-light image (``white_image[_dn]``).

    ``base``: the camera, filter set, sensor, probe and render settings of every pose (its scene is
    replaced by the board's; pose i renders with seed ``base.render.seed + i``). Poses 0..n_poses-1
    are the standard, spot-carrying poses (shapes.checkerboard_pose); then ``n_field_poses`` more
    spread the board over the whole field of view (shapes.checkerboard_field_pose: mostly for the
    camera's intrinsics and distortion). ``scene_file``'s first shape must be a checkerboard. Poses
    already on disk (complete: frames are written atomically) are kept, so an interrupted set
    resumes where it stopped. Returns the pose directories.
    """
    from slsim.scene import load_scene_table

    base_table = read_toml(scene_file, what="calibration scene")
    board = (base_table.get("shape") or [{}])[0]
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
        table = load_scene_table({**base_table, "shape": [{**board, **pose}, *base_table["shape"][1:]]},
                                 source=f"{scene_file} (pose {i})")

        def report(fraction: float, message: str, i: int = i) -> None:
            progress((i + fraction) / total, f"pose {i + 1}/{total}: {message}")

        spec = replace(base, scene=table, white_image=True, render=replace(base.render, seed=base.render.seed + i))
        write_frame(make_frame(spec, progress=report), target)
    progress(1.0, f"{total} poses")
    return poses
