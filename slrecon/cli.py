"""Command line: ``slrecon decode``, ``slrecon calibrate``, ``slrecon reconstruct``, ``slrecon truth-calib``.

    slrecon decode FRAME_DIR [--method ncut|fast|ncut_components|paper] --out DIR
                   [--filters CURVES.csv|BANDS.toml|rgb|ms8]
                   [--calib FILE.json] [--plane-z-mm 100] [--image image_dn|image] [--no-figure] [--force]
    slrecon decode IMAGE.{png,tif,tiff,npy,npz} --filters ... --calib FILE.json --out DIR [--black-level DN] ...

Reads the frame's ``image_dn`` when present (else ``image``), the filter set named by the frame
record (``record.filter_set.spec``: rgb, ms8 or a recorded file) unless ``--filters`` is given, and
the frame's calibration unless ``--calib`` is given. A bare image file (slrecon.inputs.read_image: a
16-bit PNG/TIFF, a multi-page TIFF of one page per channel, an (H, W, C) .npy or a one-array .npz, of
linear values: an 8-bit image is refused, being a gamma-encoded display image)
records neither, so it needs ``--filters`` and ``--calib``; ``--black-level`` is subtracted from it
(default 0; a frame records its own). Writes DIR/spots.csv, DIR/decode.json (with the paper's
detection and identification metrics when the frame has truth, and what was decoded: the frame, the
digest of its image, where the calibration came from), DIR/calibration.json (the calibration the
spots were identified with) and DIR/decode.png, atomically (slrecon.outputs).
Bad input prints one line ``slrecon: error: <file>: <field>: ...`` and exits with 2. Every command
checks its ``--out`` before any work: new, or with ``--force`` an output of the same kind this
project wrote (a decode, a reconstruction, a calibration file; never another file or directory),
in a writable directory.
``--method`` (of every command) is a decoder of slrecon.decode.DECODE_METHODS ("paper": the paper's
decoder as written, slrecon.paper).

    slrecon calibrate TARGET... --out CALIB.json [--board COLSxROWS --square-mm S [--hollow-fraction H]]
                   [--truth-correspondences]
                   [--method ncut|fast|ncut_components|paper] [--decode-calib FILE.json] [--filters ...]
                   [--min-poses-per-ray 2] [--max-point-residual-mm 0.3] [--fix-k3] [--zero-tangent] [--force]

Each TARGET is one board pose: a frame directory with a white-light image (``white_image_dn`` or
``white_image`` in its arrays.npz) beside its SL image, or a directory holding ``white/`` and ``sl/``
frame directories (slrecon.calibrate). The board is ``--board``/``--square-mm`` or the frames'
``target`` record. Spots come from the decoder, which identifies them with ``--decode-calib``
(default: each SL frame's own calibration), or from the frames' truth (``--truth-correspondences``).
Writes the calibration file (format "slrecon-calibration" version 1, slrecon.geometry); a pose
whose board is not found, or fibres seen on too few poses, print ``slrecon: warning: ...``.

    slrecon reconstruct FRAME_DIR --calib CALIB.json --out DIR [--method ...] [--filters ...]
                   [--image image_dn|image] [--truth-correspondences] [--max-residual-mm 0.5]
                   [--plane-z-mm 100] [--no-mesh] [--force]
    slrecon reconstruct FRAME_DIR --calib CALIB.json --decoded DECODE_DIR --out DIR [--max-residual-mm 0.5] ...

Decodes the frame with the calibration and triangulates its spots (slrecon.reconstruct): DIR/points.ply,
points.csv, mesh.ply (unless ``--no-mesh``) and reconstruct.json (counts, residuals, and the
point-to-surface error against the frame's scene.ply when it has one), atomically. ``--decoded``
reuses a decode of this frame written by ``slrecon decode`` (its spots.csv) instead of decoding it
again: it must be of this frame's image (decode.json's image_sha256) and made with this
calibration (its calibration.json), else an error; the decoder's options are the decode's.

    slrecon truth-calib FRAME_DIR --out CALIB.json [--force]

Writes the simulator's true calibration of a frame as a calibration file.

(Console script, for pyproject.toml's [project.scripts]: ``slrecon = "slrecon.cli:main"``; until
then ``python -m slrecon.cli``.)
"""
from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from slio.atomic import check_output
from slio.errors import InputError, run_command
from slio.filters import load_filter_set
from slio.validate import ConfigError, as_float
from slrecon.decode import DECODE_METHODS, decode_frame
from slrecon.geometry import is_calibration_file, load_calibration, save_calibration
from slrecon.inputs import IMAGE_SUFFIXES, read_frame, read_image
from slrecon.outputs import DecodeDirectory, is_decode_dir, read_decode, write_outputs
from slrecon.reconstruct import ReconstructOptions, is_reconstruction_dir, reconstruct_frame, write_reconstruction
from slrecon.reference import DEFAULT_PLANE_Z_MM

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, status 2
        self.exit(2, f"slrecon: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="slrecon", description="Decode structured-light frames (spot segmentation and identification), "
                                           "calibrate the camera and projector, reconstruct 3-D points.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    d = sub.add_parser("decode", help="decode one frame directory or image file")
    d.add_argument("frame", type=Path, metavar="FRAME_OR_IMAGE",
                   help="frame directory (frame.json + arrays.npz, as written by slsim render) or an image file "
                        f"({', '.join(IMAGE_SUFFIXES)}; needs --filters and --calib)")
    d.add_argument("--method", choices=tuple(DECODE_METHODS), default="ncut",
                   help="the decoder: ncut (the paper's normalized cut), fast (watershed), ncut_components "
                        "(normalized cut per connected component), each with our colours and identification, or "
                        "paper (the paper's Section 2.2-2.4 as written, none of our additions); default ncut")
    d.add_argument("--out", type=Path, required=True, help="output directory (replaced atomically)")
    d.add_argument("--filters", default=None,
                   help="filter curves: CSV (wavelength_nm + one column per channel), TOML band list, rgb or ms8 "
                        "(default: the frame record's filter set)")
    d.add_argument("--calib", type=Path, default=None, help="calibration JSON (default: the frame's calibration)")
    d.add_argument("--black-level", type=float, default=None, metavar="DN",
                   help="sensor offset subtracted from an image file, in its units (default 0)")
    d.add_argument("--plane-z-mm", type=float, default=100.0, help="reference plane depth, mm (default 100)")
    d.add_argument("--image", choices=("image_dn", "image"), default="image_dn",
                   help="which array to decode: image_dn (the camera's, when present) or image (noise-free)")
    d.add_argument("--no-figure", action="store_true", help="do not write decode.png")
    d.add_argument("--force", action="store_true", help="replace --out if it exists")

    c = sub.add_parser("calibrate", help="calibrate camera and projector from checkerboard poses")
    c.add_argument("targets", type=Path, nargs="+", metavar="TARGET",
                   help="one board pose each: a frame directory with a white-light image (arrays white_image_dn or "
                        "white_image) and its SL image, or a directory with white/ and sl/ frame directories")
    c.add_argument("--out", type=Path, required=True, help="calibration file to write (JSON)")
    c.add_argument("--board", default=None, metavar="COLSxROWS",
                   help="inner corners of the checkerboard, e.g. 9x6 (default: the frames' target record)")
    c.add_argument("--square-mm", type=float, default=None, help="checkerboard square size, mm (with --board)")
    c.add_argument("--hollow-fraction", type=float, default=0.0,
                   help="hollow board: side of the white hole in each dark square / square size (with --board; "
                        "default 0, solid squares)")
    c.add_argument("--truth-correspondences", action="store_true",
                   help="take the spots from the frames' truth instead of decoding them")
    c.add_argument("--method", choices=tuple(DECODE_METHODS), default="ncut",
                   help="the decoder (as for decode; default ncut)")
    c.add_argument("--decode-calib", type=Path, default=None,
                   help="prior calibration the decoder identifies spots with (default: each SL frame's own)")
    c.add_argument("--filters", default=None, help="the decoder's filter curves (as for decode)")
    c.add_argument("--min-poses-per-ray", type=int, default=2, help="poses a fibre must be seen on (default 2)")
    c.add_argument("--max-point-residual-mm", type=float, default=0.3,
                   help="board points farther than this from their ray are outliers (default 0.3 mm)")
    c.add_argument("--fix-k3", action="store_true", help="hold the distortion coefficient k3 at 0")
    c.add_argument("--zero-tangent", action="store_true",
                   help="hold the tangential distortion p1, p2 at 0 (a centred lens, e.g. a rigid endoscope)")
    c.add_argument("--force", action="store_true", help="replace --out if it exists")

    r = sub.add_parser("reconstruct", help="decode one frame (or reuse its decode) and triangulate its spots")
    r.add_argument("frame", type=Path, help="frame directory")
    r.add_argument("--calib", type=Path, required=True, help="calibration file (or a frame.json)")
    r.add_argument("--out", type=Path, required=True, help="output directory (replaced atomically)")
    r.add_argument("--decoded", type=Path, default=None, metavar="DIR",
                   help="triangulate the spots of this decode of the frame (written by slrecon decode with this "
                        "calibration) instead of decoding it again")
    r.add_argument("--method", choices=tuple(DECODE_METHODS), default=None,
                   help="the decoder (as for decode; default ncut)")
    r.add_argument("--filters", default=None, help="the decoder's filter curves (as for decode)")
    r.add_argument("--image", choices=("image_dn", "image"), default=None,
                   help="which array to decode (default image_dn)")
    r.add_argument("--truth-correspondences", action="store_true",
                   help="triangulate the frame's true spot positions and fibres instead of decoding")
    r.add_argument("--max-residual-mm", type=float, default=ReconstructOptions.max_residual_mm,
                   help="reject points whose camera and fibre rays pass farther apart (default 0.5 mm)")
    r.add_argument("--plane-z-mm", type=float, default=None, help="the decoder's reference plane depth, mm "
                                                                   "(default 100)")
    r.add_argument("--no-mesh", action="store_true", help="do not write mesh.ply")
    r.add_argument("--force", action="store_true", help="replace --out if it exists")

    t = sub.add_parser("truth-calib", help="write a frame's true calibration as a calibration file")
    t.add_argument("frame", type=Path, help="frame directory")
    t.add_argument("--out", type=Path, required=True, help="calibration file to write (JSON)")
    t.add_argument("--force", action="store_true", help="replace --out if it exists")
    return p


def _fmt(x: float) -> str:
    return "n/a" if x != x else f"{100 * x:.1f} %"


def _positive(args, option: str) -> None:
    """ConfigError naming ``option`` unless its value is a finite number > 0 (or not given)."""
    value = getattr(args, option.removeprefix("--").replace("-", "_"))
    if value is not None:
        as_float(value, source=option, field="", minimum=0, strict_min=True)


def _check_arguments(args) -> None:
    """The numeric options of ``args``' command, before any work: finite and in range, else a
    ConfigError naming the option (``--max-residual-mm: expected a number > 0, got -1.0``)."""
    for option in {"decode": ("--plane-z-mm",), "reconstruct": ("--plane-z-mm", "--max-residual-mm"),
                   "calibrate": ("--square-mm", "--max-point-residual-mm")}.get(args.command, ()):
        _positive(args, option)
    if args.command == "decode" and args.black_level is not None:
        as_float(args.black_level, source="--black-level", field="", minimum=0)
    if args.command == "calibrate":
        fraction = as_float(args.hollow_fraction, source="--hollow-fraction", field="", minimum=0)
        if fraction >= 1:
            raise ConfigError(f"--hollow-fraction: expected a fraction >= 0 and < 1 of the square, got {fraction}")
        if args.min_poses_per_ray < 2:
            raise ConfigError(f"--min-poses-per-ray: expected an integer >= 2 (a ray needs two points), "
                              f"got {args.min_poses_per_ray}")


def _decode(args) -> str:
    filters = load_filter_set(args.filters) if args.filters else None
    calibration = load_calibration(args.calib) if args.calib else None
    if args.frame.suffix.lower() in IMAGE_SUFFIXES and not args.frame.is_dir():
        missing = [opt for opt, value in (("--filters", filters), ("--calib", calibration)) if value is None]
        if missing:
            raise InputError(f"{args.frame}: an image file records no filter set or calibration: pass "
                             f"{' and '.join(missing)}")
        fd = read_image(args.frame, filters, black_level_dn=args.black_level or 0.0)
    elif args.black_level is not None:
        raise InputError(f"--black-level: only for an image file ({args.frame} is a frame, which records its own)")
    else:
        fd = read_frame(args.frame, prefer=args.image)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # recorded in decode.json instead
        res = decode_frame(fd, method=args.method, filters=filters, calibration=calibration,
                           plane_z_mm=args.plane_z_mm)
    write_outputs(res, args.out, figure=not args.no_figure)
    line = f"wrote {args.out}: {res.n_spots} spots, {res.identification.n_identified} identified"
    if res.metrics is not None:
        m = res.metrics
        line += (f"; detection Sen {_fmt(m.sen_d)} Pre {_fmt(m.pre_d)}, identification Sen {_fmt(m.sen_i)} "
                 f"Pre {_fmt(m.pre_i)}")
    return line + f" ({res.timings_s['total']:.2f} s)"


def _board(args):
    """The --board / --square-mm / --hollow-fraction checkerboard (slrecon.calibrate.Checkerboard), or None."""
    from slrecon.calibrate import CalibrationInputError, Checkerboard  # calibration only: scipy.optimize

    if args.board is None:
        if args.square_mm is not None:
            raise InputError("--square-mm: needs --board COLSxROWS")
        return None
    parts = args.board.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise InputError(f"--board: expected COLSxROWS inner corners (e.g. 9x6), got {args.board!r}")
    if args.square_mm is None:
        raise InputError("--square-mm: needed with --board")
    try:
        return Checkerboard(inner_corners=(int(parts[0]), int(parts[1])), square_mm=args.square_mm,
                            hollow_fraction=args.hollow_fraction)
    except CalibrationInputError as exc:
        raise ConfigError(f"--board {args.board}: {exc}") from None


def _calibrate(args) -> str:
    from slrecon.calibrate import CameraCalibrationOptions, ProjectorCalibrationOptions, calibrate_frames

    board = _board(args)
    decode_cal = load_calibration(args.decode_calib) if args.decode_calib else None
    filters = load_filter_set(args.filters) if args.filters else None
    popts = ProjectorCalibrationOptions(min_poses=args.min_poses_per_ray,
                                        max_point_residual_mm=args.max_point_residual_mm)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # calibrate_frames records its warnings in the quality record, printed below
        cal = calibrate_frames(args.targets, board=board, truth_correspondences=args.truth_correspondences,
                               method=args.method, decode_calibration=decode_cal, filters=filters,
                               camera_options=CameraCalibrationOptions(fix_k3=args.fix_k3,
                                                                       zero_tangent=args.zero_tangent),
                               projector_options=popts)
    for w in cal.quality["warnings"]:
        print(f"slrecon: warning: {w}", file=sys.stderr)
    save_calibration(cal, args.out, created_by="slrecon calibrate", overwrite=args.force)
    q = cal.quality
    c = cal.projector_centre_mm
    return (f"wrote {args.out}: camera RMS {q['camera_rms_px']:.3f} px on {len(q['poses'])} poses "
            f"({len(q['skipped_poses'])} skipped); projector centre ({c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f}) mm, "
            f"{cal.n_fibres} rays (fit RMS {q['centre_fit_rms_mm']:.3f} mm), "
            f"{len(q['uncalibrated_fibres'])} fibres uncalibrated")


def _decoded(args) -> DecodeDirectory | None:
    """The decode --decoded names (read back), refusing the decoder's options beside it: the decode's are used."""
    if args.decoded is None:
        return None
    given = [option for option, value in (("--method", args.method), ("--filters", args.filters),
                                          ("--image", args.image), ("--plane-z-mm", args.plane_z_mm))
             if value is not None] + (["--truth-correspondences"] if args.truth_correspondences else [])
    if given:
        raise InputError(f"{given[0]}: not with --decoded (the decode's own, recorded in "
                         f"{args.decoded / 'decode.json'}, is used)")
    decoded = read_decode(args.decoded)
    if decoded.summary["image_source"] not in ("image_dn", "image"):
        raise InputError(f"{args.decoded / 'decode.json'}: image_source: a decode of an image file "
                         f"({decoded.summary['frame']}); reconstruct reads a frame directory")
    return decoded


def _reconstruct(args) -> str:
    opts = ReconstructOptions(max_residual_mm=args.max_residual_mm)
    cal = load_calibration(args.calib)
    decoded = _decoded(args)
    image = decoded.summary["image_source"] if decoded is not None else (args.image or "image_dn")
    plane_z_mm = DEFAULT_PLANE_Z_MM if args.plane_z_mm is None else args.plane_z_mm
    fd = read_frame(args.frame, prefer=image)
    filters = load_filter_set(args.filters) if args.filters else None
    rec, faces, summary = reconstruct_frame(fd, cal, method=args.method or "ncut", filters=filters,
                                            truth_correspondences=args.truth_correspondences,
                                            plane_z_mm=plane_z_mm, options=opts, decoded=decoded)
    summary["calibration"] = str(args.calib)
    write_reconstruction(rec, args.out, summary=summary, faces=None if args.no_mesh else faces, overwrite=True)
    line = (f"wrote {args.out}: {rec.n_points} points of {summary['n_spots']} spots "
            f"({summary['rejected_residual']} rejected by residual > {opts.max_residual_mm:g} mm)")
    err = summary.get("surface_error_mm")
    if err and err["n"]:
        line += f"; surface error mean {err['mean_mm']:.3f} +- {err['std_mm']:.3f} mm, max {err['max_mm']:.3f} mm"
    return line


def _truth_calib(args) -> str:
    from slrecon.calibrate import truth_calibration

    cal = truth_calibration(args.frame)
    save_calibration(cal, args.out, created_by=f"slsim truth ({args.frame})", overwrite=args.force)
    return f"wrote {args.out}: true calibration of {args.frame} ({cal.n_fibres} rays)"


COMMANDS = {"decode": _decode, "calibrate": _calibrate, "reconstruct": _reconstruct, "truth-calib": _truth_calib}
#: each command's --out: what ``--force`` may replace (a predicate) and its name for the message
OUTPUTS = {"decode": (is_decode_dir, "decode directory"), "calibrate": (is_calibration_file, "calibration file"),
           "reconstruct": (is_reconstruction_dir, "reconstruction directory"),
           "truth-calib": (is_calibration_file, "calibration file")}


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)

    def command() -> int:
        _check_arguments(args)  # before any work
        owned, what = OUTPUTS[args.command]
        check_output(args.out, force=args.force, owned=owned, what=what)
        print(COMMANDS[args.command](args))
        return 0

    return run_command("slrecon", command)


if __name__ == "__main__":
    sys.exit(main())
