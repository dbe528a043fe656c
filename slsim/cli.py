"""Command line: ``slsim render SCENE.toml --camera rgb|ms8|FILTERS.toml --spp N --seed S --out DIR``.

Errors in the input print one line ``slsim: error: <file>: <field>: ...`` and exit with status 2;
no output directory is created unless the frame is complete.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from slsim.backend import BackendError
from slsim.config import ConfigError
from slsim.frame import FrameFormatError, load_frame


class ProgressBar:
    """One self-overwriting line on stderr: ``[#####-----]  50%  rendering rows ...  1.2 s``."""

    def __init__(self, stream=sys.stderr, width: int = 30):
        self.stream, self.width, self.start = stream, width, time.monotonic()

    def __call__(self, fraction: float, message: str) -> None:
        filled = int(round(self.width * fraction))
        elapsed = time.monotonic() - self.start
        self.stream.write(f"\r[{'#' * filled}{'-' * (self.width - filled)}] {100 * fraction:3.0f}%  "
                          f"{message:<40.40} {elapsed:6.1f} s")
        if fraction >= 1.0:
            self.stream.write("\n")
        self.stream.flush()


def _int_at_least(minimum: int):
    """argparse type: an integer >= ``minimum``, with an error that says so."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value
    return parse


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="slsim", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render one labelled SL frame of a scene")
    r.add_argument("scene", type=Path, help="scene TOML file (see scenes/)")
    r.add_argument("--camera", default="ms8", help="rgb, ms8, or a filter set file (.toml bands or .csv curves)")
    r.add_argument("--spp", type=_int_at_least(1), default=16, help="samples per pixel (default 16)")
    r.add_argument("--seed", type=_int_at_least(0), default=0, help="random seed (default 0)")
    r.add_argument("--out", type=Path, required=True, help="output frame directory")
    r.add_argument("--width", type=_int_at_least(1), default=None,
                   help="image width in pixels (default 1024, or the --sensor camera's)")
    r.add_argument("--height", type=_int_at_least(1), default=None,
                   help="image height in pixels (default 768, or the --sensor camera's)")
    r.add_argument("--estimator", choices=("fibre", "film"), default="fibre",
                   help="spectral sampling: fibre-guided (default) or Mitsuba's film sampling (baseline)")
    r.add_argument("--capture", choices=("auto", "snapshot", "sequential"), default="auto",
                   help="one exposure, or one per band at 30 fps (filter wheel); auto: snapshot for rgb only")
    r.add_argument("--sensor", default=None,
                   help="camera sensor model: a name in cameras/ (e.g. icx204_endoscope) or a TOML file; "
                        "default: none (noise-free radiance only)")
    r.add_argument("--exposure-ms", type=float, default=None,
                   help="exposure per frame in ms (default: auto-exposure below saturation)")
    r.add_argument("--variant", default=None, help="Mitsuba variant (default: cuda, else llvm, else scalar)")
    r.add_argument("--force", action="store_true", help="replace --out if it exists")
    rr = sub.add_parser("rerender", help="render a frame again from its own record, into a new directory")
    rr.add_argument("frame", type=Path, help="frame directory written by 'slsim render'")
    rr.add_argument("--out", type=Path, required=True)
    rr.add_argument("--force", action="store_true")
    return parser


def _render(args: argparse.Namespace) -> None:
    from slsim.camera import CameraConfig, load_camera_geometry
    from slsim.filters import load_filter_set
    from slsim.pipeline import make_frame, write_frame
    from slsim.projector import Projector
    from slsim.scene import load_scene
    from slsim.sensor import load_sensor
    from slsim.settings import CaptureSettings, RenderSettings

    if args.out.exists() and not args.force:
        raise ConfigError(f"{args.out}: output directory already exists (use --force to replace it)")
    scene = load_scene(args.scene)
    filter_set = load_filter_set(args.camera)
    size = {k: v for k, v in (("width_px", args.width), ("height_px", args.height)) if v is not None}
    camera = load_camera_geometry(args.sensor, **size) if args.sensor else CameraConfig(**size)
    settings = RenderSettings(spp=args.spp, seed=args.seed, spectral_sampling=args.estimator)
    sensor = None if args.sensor is None else load_sensor(args.sensor)
    if args.exposure_ms is not None and not args.exposure_ms > 0:
        raise ConfigError(f"--exposure-ms: expected a positive number, got {args.exposure_ms}")
    frame = make_frame(scene, camera, filter_set, Projector(), settings, capture=CaptureSettings(mode=args.capture),
                       sensor=sensor, exposure_s=None if args.exposure_ms is None else args.exposure_ms * 1e-3,
                       variant=args.variant, progress=ProgressBar())
    write_frame(frame, args.out, overwrite=args.force, scene=scene, peak_wavelength_nm=filter_set.peak_wavelength_nm)
    n_visible = int(frame.visible.sum())
    print(f"wrote {args.out}: {camera.width_px}x{camera.height_px}, {filter_set.n_channels} channels "
          f"({', '.join(filter_set.names)}), {n_visible}/127 spots visible; "
          f"picture {args.out / 'preview.png'}, labels {args.out / 'labels.png'}")


def _rerender(args: argparse.Namespace) -> None:
    from slsim.pipeline import render_record, write_frame
    from slsim.scene import scene_from_dict

    if args.out.exists() and not args.force:
        raise ConfigError(f"{args.out}: output directory already exists (use --force to replace it)")
    record = load_frame(args.frame).record
    frame = render_record(record, progress=ProgressBar())
    write_frame(frame, args.out, overwrite=args.force, scene=scene_from_dict(record["scene"]))
    print(f"wrote {args.out}")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        {"render": _render, "rerender": _rerender}[args.command](args)
    except (ConfigError, BackendError, FrameFormatError, FileExistsError) as exc:
        print(f"slsim: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
