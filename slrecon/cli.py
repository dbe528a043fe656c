"""Command line: ``slrecon decode FRAME_DIR --method ncut|fast --out DIR``.

    slrecon decode FRAME_DIR [--method ncut|fast] --out DIR [--filters CURVES.csv|BANDS.toml|rgb|ms8]
                   [--calib FILE.json] [--plane-z-mm 100] [--image image_dn|image] [--no-figure] [--force]

Reads the frame's ``image_dn`` when present (else ``image``), the filter set named by the frame
record (``record.filter_set.spec``: rgb, ms8 or a recorded file) unless ``--filters`` is given, and
the frame's calibration unless ``--calib`` is given. Writes DIR/spots.csv, DIR/decode.json (with the
paper's detection and identification metrics when the frame has truth) and DIR/decode.png,
atomically. Bad input prints one line ``slrecon: error: <file>: <field>: ...`` and exits with 2.

(Console script, for pyproject.toml's [project.scripts]: ``slrecon = "slrecon.cli:main"``; until
then ``python -m slrecon.cli``.)
"""
from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from slrecon.decode import METHOD_ALIASES, DecodeError, decode_frame, write_outputs
from slrecon.filters import FilterError, resolve_filter_set
from slrecon.geometry import CalibrationError, load_calibration
from slrecon.io import FrameReadError, read_frame

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, status 2
        self.exit(2, f"slrecon: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="slrecon", description="Decode structured-light frames (spot segmentation and identification).")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    d = sub.add_parser("decode", help="decode one frame directory")
    d.add_argument("frame", type=Path, help="frame directory (frame.json + arrays.npz, as written by slsim render)")
    d.add_argument("--method", choices=("ncut", "fast", "ncut_components"), default="ncut",
                   help="segmentation: ncut (the paper's normalized cut) or fast (watershed); default ncut")
    d.add_argument("--out", type=Path, required=True, help="output directory (replaced atomically)")
    d.add_argument("--filters", default=None,
                   help="filter curves: CSV (wavelength_nm + one column per channel), TOML band list, rgb or ms8 "
                        "(default: the frame record's filter set)")
    d.add_argument("--calib", type=Path, default=None, help="calibration JSON (default: the frame's calibration)")
    d.add_argument("--plane-z-mm", type=float, default=100.0, help="reference plane depth, mm (default 100)")
    d.add_argument("--image", choices=("image_dn", "image"), default="image_dn",
                   help="which array to decode: image_dn (the camera's, when present) or image (noise-free)")
    d.add_argument("--no-figure", action="store_true", help="do not write decode.png")
    d.add_argument("--force", action="store_true", help="replace --out if it exists")
    return p


def _fmt(x: float) -> str:
    return "n/a" if x != x else f"{100 * x:.1f} %"


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.out.exists() and not args.force:
            raise FileExistsError(f"{args.out}: already exists (use --force to replace it)")
        if not args.plane_z_mm > 0:
            raise ValueError(f"--plane-z-mm: expected a positive depth, got {args.plane_z_mm}")
        fd = read_frame(args.frame, prefer=args.image)
        filters = resolve_filter_set(args.filters) if args.filters else None
        calibration = load_calibration(args.calib) if args.calib else None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # recorded in decode.json instead
            res = decode_frame(fd, method=METHOD_ALIASES[args.method], filters=filters, calibration=calibration,
                               plane_z_mm=args.plane_z_mm)
        res = type(res)(**{**res.__dict__, "method": args.method})
        write_outputs(res, args.out, figure=not args.no_figure)
    except (FrameReadError, FilterError, CalibrationError, DecodeError, FileExistsError, ValueError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"slrecon: error: {msg}", file=sys.stderr)
        return 2
    line = f"wrote {args.out}: {res.n_spots} spots, {res.identification.n_identified} identified"
    if res.metrics is not None:
        m = res.metrics
        line += (f"; detection Sen {_fmt(m.sen_d)} Pre {_fmt(m.pre_d)}, identification Sen {_fmt(m.sen_i)} "
                 f"Pre {_fmt(m.pre_i)}")
    print(line + f" ({res.timings_s['total']:.2f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
