"""Command line: ``slsim render SCENE.toml --camera rgb|ms8|FILTERS.toml --spp N --seed S --out DIR``,
``slsim rerender FRAME --out DIR``, ``slsim dataset SWEEP.toml --out STORE`` and ``slsim dataset verify STORE``.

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
    r.add_argument("--camera", default="ms8", help="rgb, ms8, equal:N[:FWHM_NM] (N modelled equal bands), or a "
                   "filter set file (.toml bands or .csv curves)")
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
    r.add_argument("--illumination", choices=("sl", "white", "sl+white"), default="sl",
                   help="what lights the image: the SL projector (default), the endoscope's white light, or both")
    r.add_argument("--white-image", action="store_true",
                   help="also store the scene under white light alone (white_image[_dn]: calibration, texture)")
    r.add_argument("--variant", default=None, help="Mitsuba variant (default: cuda, else llvm, else scalar)")
    r.add_argument("--force", action="store_true", help="replace --out if it exists")
    c = sub.add_parser("calibration-set", help="render the calibration target at its standard poses "
                                               "(SL + white-light image each) for slrecon calibrate")
    c.add_argument("--out", type=Path, required=True, help="output directory (pose0, pose1, ... inside)")
    c.add_argument("--poses", type=_int_at_least(2), default=8,
                   help="spot-carrying board poses, on the projector's side of the image (default 8)")
    c.add_argument("--field-poses", type=_int_at_least(0), default=8,
                   help="more poses spread over the whole field of view, for the camera's intrinsics (default 8)")
    c.add_argument("--camera", default="ms8", help="rgb, ms8, equal:N[:FWHM_NM], or a filter set file")
    c.add_argument("--sensor", default="icx204_endoscope",
                   help="camera sensor model (default icx204_endoscope: realistic noise); 'none' for radiance only")
    c.add_argument("--spp", type=_int_at_least(1), default=8, help="samples per pixel (default 8)")
    c.add_argument("--seed", type=_int_at_least(0), default=0, help="random seed of pose 0 (pose i: seed + i)")
    c.add_argument("--scene", type=Path, default=None, help="calibration scene (default scenes/calibration.toml)")
    rr = sub.add_parser("rerender", help="render a frame again from its own record, into a new directory")
    rr.add_argument("frame", type=Path, help="frame directory written by 'slsim render'")
    rr.add_argument("--out", type=Path, required=True)
    rr.add_argument("--force", action="store_true")
    d = sub.add_parser("dataset", help="render a sweep into a labelled Zarr dataset (or: slsim dataset verify STORE)",
                       epilog="slsim dataset verify STORE: recompute every checksum; exit 1 naming missing or "
                              "mismatched frames")
    d.add_argument("sweep", type=Path, help="sweep TOML file (see sweeps/)")
    d.add_argument("--out", type=Path, required=True, help="dataset store (a Zarr v3 directory)")
    d.add_argument("--workers", type=_int_at_least(1), default=1, help="worker processes (default 1)")
    d.add_argument("--threads-per-worker", type=_int_at_least(1), default=None,
                   help="render threads per worker (default: cores / workers; on a remote cluster, all)")
    d.add_argument("--scheduler", default=None,
                   help="'local-dask' (a dask.distributed LocalCluster of --workers workers) or the address "
                        "of an existing Dask scheduler (tcp://host:8786); default: a local process pool")
    d.add_argument("--resume", action="store_true", help="render only the frames the store lacks (or that failed)")
    d.add_argument("--force", action="store_true", help="replace an existing store")
    return parser


def _verify_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="slsim dataset verify",
                                     description="check every frame of a dataset store against its checksums")
    parser.add_argument("store", type=Path, help="dataset store written by 'slsim dataset'")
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
    settings = RenderSettings(spp=args.spp, seed=args.seed, spectral_sampling=args.estimator,
                              illumination=args.illumination)
    sensor = None if args.sensor is None else load_sensor(args.sensor)
    if args.exposure_ms is not None and not args.exposure_ms > 0:
        raise ConfigError(f"--exposure-ms: expected a positive number, got {args.exposure_ms}")
    frame = make_frame(scene, camera, filter_set, Projector(), settings, capture=CaptureSettings(mode=args.capture),
                       sensor=sensor, exposure_s=None if args.exposure_ms is None else args.exposure_ms * 1e-3,
                       variant=args.variant, white_image=args.white_image, progress=ProgressBar())
    write_frame(frame, args.out, overwrite=args.force, scene=scene, peak_wavelength_nm=filter_set.peak_wavelength_nm)
    n_visible = int(frame.visible.sum())
    print(f"wrote {args.out}: {camera.width_px}x{camera.height_px}, {filter_set.n_channels} channels "
          f"({', '.join(filter_set.names)}), {n_visible}/127 spots visible; "
          f"picture {args.out / 'preview.png'}, labels {args.out / 'labels.png'}")


def _calibration_set(args: argparse.Namespace) -> None:
    from slsim.camera import CameraConfig, load_camera_geometry
    from slsim.filters import load_filter_set
    from slsim.pipeline import CALIBRATION_SCENE, render_calibration_set
    from slsim.sensor import load_sensor
    from slsim.settings import RenderSettings

    with_sensor = args.sensor.lower() != "none"
    camera = load_camera_geometry(args.sensor) if with_sensor else CameraConfig()
    filter_set = load_filter_set(args.camera)
    poses = render_calibration_set(args.out, camera=camera, filter_set=filter_set, n_poses=args.poses,
                                   n_field_poses=args.field_poses,
                                   settings=RenderSettings(spp=args.spp, seed=args.seed),
                                   sensor=load_sensor(args.sensor) if with_sensor else None,
                                   scene_file=args.scene or CALIBRATION_SCENE, progress=ProgressBar())
    print(f"wrote {len(poses)} poses in {args.out} (calibrate with: slrecon calibrate {args.out}/pose* --out "
          f"calib.json)")


def _rerender(args: argparse.Namespace) -> None:
    from slsim.pipeline import render_record, write_frame
    from slsim.scene import scene_from_dict

    if args.out.exists() and not args.force:
        raise ConfigError(f"{args.out}: output directory already exists (use --force to replace it)")
    record = load_frame(args.frame).record
    frame = render_record(record, progress=ProgressBar())
    write_frame(frame, args.out, overwrite=args.force, scene=scene_from_dict(record["scene"]))
    print(f"wrote {args.out}")


def _dataset(args: argparse.Namespace) -> int:
    from slsim.dataset import ProgressLine, run_sweep
    from slsim.sweep import load_sweep

    sweep = load_sweep(args.sweep)
    summary = run_sweep(sweep, args.out, workers=args.workers, scheduler=args.scheduler,
                        threads_per_worker=args.threads_per_worker, resume=args.resume, force=args.force,
                        progress=ProgressLine())
    rate = summary.rendered / summary.seconds if summary.seconds > 0 else 0.0
    print(f"{args.out}: {summary.complete}/{summary.frames_total} frames complete, {len(summary.failed)} failed, "
          f"{len(summary.missing)} missing; this run: {summary.rendered} frames in {summary.seconds:.1f} s "
          f"({rate:.2f} frames/s)")
    for index, error in list(summary.failed.items())[:10]:
        print(f"slsim: frame {index} failed: {error}", file=sys.stderr)
    if summary.interrupted:
        print(f"slsim: error: {args.out}: {summary.interrupted}; {len(summary.missing)} frames not rendered: "
              f"run the same command with --resume", file=sys.stderr)
    return 1 if summary.interrupted or summary.failed or summary.missing else 0


def _verify(argv: list[str]) -> int:
    from slsim.dataset import verify

    args = _verify_parser().parse_args(argv)
    try:
        report = verify(args.store)
    except ConfigError as exc:
        print(f"slsim: error: {exc}", file=sys.stderr)
        return 2
    for name, problem in report.mismatched.items():
        print(f"{args.store}: frame {name}: {problem}", file=sys.stderr)
    if report.missing:
        print(f"{args.store}: {len(report.missing)} frames missing: {', '.join(report.missing)}", file=sys.stderr)
    for name, error in report.failed.items():
        print(f"{args.store}: frame {name}: recorded as failed: {error}", file=sys.stderr)
    if report.leftovers:
        print(f"{args.store}: partial/ holds {len(report.leftovers)} unfinished writes (removed by --resume)",
              file=sys.stderr)
    print(f"{args.store}: {report.complete}/{report.frames_total} frames verified, {len(report.failed)} failed, "
          f"{len(report.missing)} missing, {len(report.mismatched)} mismatched: {'OK' if report.ok else 'FAILED'}")
    return 0 if report.ok else 1


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:2] == ["dataset", "verify"]:
        return _verify(argv[2:])
    args = _parser().parse_args(argv)
    try:
        if args.command == "dataset":
            return _dataset(args)
        {"render": _render, "rerender": _rerender, "calibration-set": _calibration_set}[args.command](args)
    except (ConfigError, BackendError, FrameFormatError, FileExistsError) as exc:
        print(f"slsim: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if args.command != "dataset":
            raise
        print(f"\nslsim: interrupted: {args.out}: the complete frames are kept; run the same command with "
              f"--resume to render the rest", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
