"""Calibration from board poses on disk (``calibrate_frames``, ``slrecon calibrate``): reading each
pose's white-light and SL frames, the board record, the decoder's or the truth's spots, then the
camera (slrecon.calibrate.camera) and the projector (slrecon.calibrate.projector).

Each target is one board pose, either

* one slsim frame directory (``slsim render --white-image``) whose ``arrays.npz`` holds the
  white-light image as ``white_image_dn`` (H, W, C) uint16 (the camera's output; the record's
  ``sensor.black_level_dn`` is subtracted) or ``white_image`` (H, W, C) float (noise-free), beside
  the SL image (``image_dn`` / ``image``); or
* a directory holding two frame directories, ``white/`` (its ``image_dn`` / ``image`` is the
  white-light picture) and, optionally, ``sl/`` (the SL picture of the same pose).

A pose with a white-light image but no SL image serves the camera calibration only. The board is
``--board COLSxROWS --square-mm S`` or, when not given, the frame's ``frame.json`` key ``target``:
``{"type": "checkerboard", "inner_corners": [cols, rows], "square_mm": s, "hollow_fraction": h}``
(h optional, default 0), else the ``checkerboard`` shape of the frame's scene record. The spots come from
the decoder (``slrecon.decode.decode_frame``: its reference pattern and epipolar test need a prior
calibration, the paper's manually identified reference image; by default the frame's own
``calibration``, which in slsim frames is the truth; its reference plane is put at the board's
depth on the camera axis) or, with ``truth_correspondences``, from the frame's truth (visible
fibres' ``spot_u_px``, ``spot_v_px``: the paper's "manual decoding").

``truth_calibration``: the simulator's own calibration of a frame, as a calibration file.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from slio.frame import FrameDirectory
from slrecon.calibrate.camera import (CalibrationInputError, CalibrationWarning, CameraCalibrationOptions,
                                      Checkerboard, calibrate_camera)
from slrecon.calibrate.projector import (PoseSpots, ProjectorCalibrationOptions, calibrate_projector,
                                         calibration_from_results)
from slrecon.decode import decode_frame
from slrecon.geometry import Calibration, load_calibration
from slrecon.inputs import FrameFormatError, calibration_from_meta, read_frame
from slrecon.reference import DEFAULT_PLANE_Z_MM

__all__ = ["truth_calibration", "board_from_meta", "calibrate_frames"]


def truth_calibration(frame) -> Calibration:
    """The simulator's true calibration of an slsim frame directory (its ``frame.json``), ready for
    ``save_calibration`` (quality: {"source": "slsim truth", "frame": ...})."""
    calib = load_calibration(Path(frame) / "frame.json")
    return Calibration(**{**calib.__dict__, "quality": {"source": "slsim truth", "frame": str(frame)}})


def board_from_meta(meta: dict, *, where: str) -> Checkerboard | None:
    """The board of a frame's ``target`` record ({"type": "checkerboard", "inner_corners", "square_mm",
    optional "hollow_fraction"})."""
    t = meta.get("target")
    if t is None:  # an slsim frame of a checkerboard scene: its shape table describes the board
        scene = (meta.get("record") or {}).get("scene") or {}
        boards = [sh for sh in scene.get("shape", []) if isinstance(sh, dict) and sh.get("type") == "checkerboard"]
        if not boards:
            return None
        cols, rows = boards[0].get("squares", (10, 7))
        t = {"type": "checkerboard", "inner_corners": [cols - 1, rows - 1],
             "square_mm": boards[0].get("square_mm", 5.0), "hollow_fraction": boards[0].get("hollow_fraction", 0.5)}
    if not isinstance(t, dict) or t.get("type", "checkerboard") != "checkerboard":
        raise CalibrationInputError(f"{where}: target: expected a checkerboard record, got {t!r:.80}")
    try:
        cols, rows = t["inner_corners"]
        return Checkerboard(inner_corners=(int(cols), int(rows)), square_mm=float(t["square_mm"]),
                            hollow_fraction=float(t.get("hollow_fraction", 0.0)))
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationInputError(f"{where}: target: expected inner_corners [cols, rows] and square_mm "
                                    f"({exc})") from None


def _white_image(frame_dir: Path) -> tuple[np.ndarray, dict]:
    """(white-light image, frame.json) of one pose (module docstring's two layouts)."""
    sub = frame_dir / "white"
    if sub.is_dir():
        fd = read_frame(sub, with_truth=False)
        return fd.image, fd.meta
    with FrameDirectory(frame_dir) as fd:  # a damaged archive or member: FrameFormatError naming it
        if fd.has("white_image_dn"):
            black = (fd.record.get("sensor") or {}).get("black_level_dn", 0.0)
            return fd.array("white_image_dn").astype(np.float32) - np.float32(black), fd.meta
        if fd.has("white_image"):
            return fd.array("white_image").astype(np.float32), fd.meta
    raise FrameFormatError(f"{fd.npz_path}: white_image: missing (a calibration pose needs a white-light image: "
                           f"arrays white_image_dn or white_image (slsim render --white-image), or white/ and sl/ "
                           f"frame directories in {frame_dir}; see {fd.meta_path.name})")


def _sl_frame(frame_dir: Path) -> Path | None:
    if (frame_dir / "white").is_dir():
        return frame_dir / "sl" if (frame_dir / "sl").is_dir() else None
    return frame_dir


def _truth_spots(fd, name: str) -> tuple[PoseSpots, dict[int, float], np.ndarray]:
    uv, seen_id = fd.truth_correspondences()
    sp = fd.truth["spots"]
    fid = np.asarray(sp["fibre_id"], dtype=np.int64)
    wl = dict(zip(fid.tolist(), np.asarray(sp["centre_wavelength_nm"], float).tolist(), strict=True)) \
        if "centre_wavelength_nm" in sp else {}
    return PoseSpots(name=name, uv_px=uv, fibre_id=seen_id), wl, fid


def calibrate_frames(targets, *, board: Checkerboard | None = None, truth_correspondences: bool = False,
                     method: str = "ncut", decode_calibration: Calibration | None = None, filters=None,
                     camera_options: CameraCalibrationOptions | None = None,
                     projector_options: ProjectorCalibrationOptions | None = None) -> Calibration:
    """Calibrate from target poses on disk (module docstring): camera, then projector. Returns the
    ``Calibration`` with its quality record (the warnings raised on the way are in it too).

    targets : pose directories. board : default each frame's ``target`` record. method : the
    decoder (slrecon.decode.DECODE_METHODS). decode_calibration : the prior calibration the decoder identifies spots
    with (default each SL frame's own). filters : the decoder's (default the frame record's)."""
    targets = [Path(t) for t in targets]
    if not targets:
        raise CalibrationInputError("calibrate: no target poses")
    names = [str(t) for t in targets]
    if len(set(names)) != len(names):
        raise CalibrationInputError("calibrate: a target pose is given twice")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CalibrationWarning)
        images, the_board = {}, board
        for t, name in zip(targets, names, strict=True):
            img, meta = _white_image(t)
            if board is None:
                b = board_from_meta(meta, where=str(t / "frame.json"))
                if b is None:
                    raise CalibrationInputError(f"{t / 'frame.json'}: target: missing (give --board COLSxROWS and "
                                                f"--square-mm)")
                if the_board is not None and b != the_board:
                    raise CalibrationInputError(f"{t / 'frame.json'}: target: {b} differs from the first pose's "
                                                f"{the_board}")
                the_board = b
            images[name] = img
        camera = calibrate_camera(images, the_board, options=camera_options)
        spots, wavelengths, every = [], {}, []
        for t, name in zip(targets, names, strict=True):
            sl = _sl_frame(t)
            pose = camera.pose(name)
            if sl is None or pose is None:
                continue
            fd = read_frame(sl)
            if truth_correspondences:
                ps, wl, ids = _truth_spots(fd, name)
                wavelengths.update(wl)
                every.extend(ids.tolist())
            else:
                cal = decode_calibration
                if cal is None:
                    cal = calibration_from_meta(fd.meta, where=str(sl / "frame.json"))
                # the reference pattern at the board's depth where the camera axis meets it
                z_ref = pose.distance_mm / pose.normal[2] if pose.normal[2] != 0 else DEFAULT_PLANE_Z_MM
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # decoder warnings: not calibration's
                    res = decode_frame(fd, method=method, filters=filters, calibration=cal,
                                       plane_z_mm=float(abs(z_ref)))
                ps = PoseSpots(name=name, uv_px=res.centroids_px, fibre_id=res.identification.fibre_id)
                if cal.centre_wavelength_nm is not None:
                    wavelengths.update(zip(cal.fibre_id.tolist(), cal.centre_wavelength_nm.tolist(), strict=True))
                every.extend(cal.fibre_id.tolist())
            spots.append(ps)
        if not spots:
            raise CalibrationInputError("projector calibration: no pose has both a found board and an SL image")
        projector = calibrate_projector(camera, spots, fibre_ids=every, options=projector_options)
        calib = calibration_from_results(camera, projector, centre_wavelength_nm=wavelengths or None)
    seen = [str(w.message) for w in caught if issubclass(w.category, CalibrationWarning)]
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    quality = {**calib.quality, "warnings": seen, "spots": "truth" if truth_correspondences else f"decoder ({method})"}
    return Calibration(**{**calib.__dict__, "quality": quality})
