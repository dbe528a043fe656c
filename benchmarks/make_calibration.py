"""An estimated calibration of the realistic profile (benchmarks/suites/heart_realistic.toml), reproducibly.

Renders the calibration set in the realistic profile (``slsim calibration-set``: the 8-band camera ms8,
1024 x 768, the icx204 CCD through the rigid endoscope (depth of field, blur, lateral colour, field
stop, vignetting), the realistic probe (transmission spread, damaged fibres), 8 spot-carrying + 8 field
board poses: the project's default, the paper gives no number; 8 spp), with the board of
benchmarks/calibrations/board_realistic.toml (printed 0.2 % large: a modelled printing scale error;
bowed 0.15 mm, its centre proud of its corners: a modelled unflatness), then calibrates it as a user
would (``slrecon calibrate``: the decoder's spots, not the truth's; the nominal 5.0 mm squares;
``--zero-tangent``, as docs/calibration.md recommends for a centred endoscope lens) and writes

  benchmarks/calibrations/heart_realistic_ms8.json   the calibration (slbench suites' ``calibration``)
  benchmarks/calibrations/heart_realistic_ms8.md     its errors against the simulator's truth

For attribution only, the same set is also calibrated with the board's true square size (5.01 mm)
and with the truth correspondences; those are reported, not written.

    .venv/bin/python benchmarks/make_calibration.py [--work DIR] [--spp 8]

The rendered set is kept in ``--work`` (default ~/.cache/slbench/calibration/<digest of the settings>),
so a second run only calibrates (~20 s a calibration on 2 cores; the render ~2.5 min).
No parameter is tuned towards the paper's numbers.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
from importlib import metadata
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CALIBRATIONS = REPO / "benchmarks" / "calibrations"
BOARD = CALIBRATIONS / "board_realistic.toml"
NOMINAL_SQUARE_MM = 5.0
RENDER = {"camera": "ms8", "sensor": "icx204_rigid_endoscope", "probe": "realistic", "poses": 8, "field_poses": 8}
CALIBRATE = ["--zero-tangent", "--board", "9x6", "--hollow-fraction", "0.5"]


def set_directory(spp: int, *, sensor: str = RENDER["sensor"], probe: str = RENDER["probe"],
                  board: Path = BOARD) -> Path:
    """Where the board set of these settings is kept: ~/.cache/slbench/calibration/<digest>, the digest of
    what the named probe, camera and board files say (not only their names) and the slsim version."""
    from slsim.camera import camera_file
    from slsim.projector import load_probe

    key = hashlib.sha256(json.dumps({**RENDER, "sensor": sensor, "probe": probe, "spp": spp, "board": board.read_text(),
                                     "probe_config": load_probe(probe).to_dict(),
                                     "camera_file": camera_file(sensor).read_text(),
                                     "slsim": metadata.version("slsim")}, sort_keys=True).encode()).hexdigest()[:16]
    return Path.home() / ".cache" / "slbench" / "calibration" / f"heart_realistic_ms8-{key}"


def render_set(work: Path, spp: int, *, sensor: str = RENDER["sensor"], probe: str = RENDER["probe"],
               board: Path = BOARD) -> list[Path]:
    """The rendered board poses (``slsim calibration-set``; poses on disk are kept)."""
    from slsim.cli import main as slsim_main

    argv = ["calibration-set", "--out", str(work), "--camera", RENDER["camera"], "--sensor", sensor,
            "--probe", probe, "--poses", str(RENDER["poses"]), "--field-poses", str(RENDER["field_poses"]),
            "--spp", str(spp), "--scene", str(board)]
    if slsim_main(argv) != 0:
        raise SystemExit(f"slsim {' '.join(argv)} failed")
    return sorted(work.glob("pose*"), key=lambda p: int(p.name[4:]))


def estimate(out: Path, *, sensor: str = RENDER["sensor"], probe: str = RENDER["probe"], board: Path = BOARD,
             spp: int = 8) -> list[Path]:
    """The calibration a user would estimate through this camera (``sensor``: a camera name or file) and
    probe (a name or file) from this board (a calibration scene file): the board set rendered (or kept
    from an earlier run) and ``slrecon calibrate`` on its decoded spots with the nominal board, written to
    ``out``. Returns the pose directories."""
    poses = render_set(set_directory(spp, sensor=sensor, probe=probe, board=board), spp, sensor=sensor, probe=probe,
                       board=board)
    calibrate(poses, out, "--square-mm", str(NOMINAL_SQUARE_MM))
    return poses


def calibrate(poses: list[Path], out: Path, *extra: str) -> None:
    from slrecon.cli import main as slrecon_main

    argv = ["calibrate", *map(str, poses), "--out", str(out), "--force", *CALIBRATE, *extra]
    if slrecon_main(argv) != 0:
        raise SystemExit(f"slrecon {' '.join(argv)} failed: see the error above (a board not found, too few poses)")


def errors(path: Path, truth) -> dict:
    """The calibration at ``path`` against the simulator's ``truth`` (docs/calibration.md's quantities)."""
    from slrecon.geometry import load_calibration

    cal = load_calibration(path)
    rows = truth.ray_index(cal.fibre_id)
    cos = np.clip(np.sum(cal.ray_direction * truth.ray_direction[rows], axis=1), -1.0, 1.0)
    q = cal.quality or {}
    return {"focal_error_pct": [100 * (cal.K[i, i] / truth.K[i, i] - 1) for i in (0, 1)],
            "principal_point_error_px": [float(cal.K[i, 2] - truth.K[i, 2]) for i in (0, 1)],
            "projector_centre_error_mm": float(np.linalg.norm(cal.projector_centre_mm - truth.projector_centre_mm)),
            "projector_centre_mm": cal.projector_centre_mm.tolist(),
            "true_projector_centre_mm": truth.projector_centre_mm.tolist(),
            "median_ray_direction_error_deg": float(np.degrees(np.median(np.arccos(cos)))),
            "max_ray_direction_error_deg": float(np.degrees(np.max(np.arccos(cos)))),
            "ray_fit_rms_mm": q.get("centre_fit_rms_mm"), "camera_rms_px": q.get("camera_rms_px"),
            "n_rays": int(cal.n_fibres), "uncalibrated_fibres": q.get("uncalibrated_fibres"),
            "skipped_poses": q.get("skipped_poses"), "n_rejected_points": q.get("n_rejected_points")}


def markdown(runs: dict[str, dict], spp: int, board: dict) -> str:
    cols = list(runs)
    r = [runs[c] for c in cols]

    def row(name, cell):
        return f"| {name} | " + " | ".join(cell(x) for x in r) + " |"

    bow_mm = board.get("bow_mm", 0.0)
    lines = ["# Estimated calibration of the realistic profile (ms8, 1024 x 768)", "",
             f"`.venv/bin/python benchmarks/make_calibration.py` (spp {spp}): `slsim calibration-set --camera ms8 "
             f"--sensor icx204_rigid_endoscope --probe realistic --poses 8 --field-poses 8 --scene "
             f"benchmarks/calibrations/board_realistic.toml`, then `slrecon calibrate POSES --zero-tangent --board 9x6 "
             f"--square-mm 5.0 --hollow-fraction 0.5`. 8 spot-carrying + 8 field poses: the project's default (the "
             f"paper gives no number of poses). The board is printed 0.2 % large (5.01 mm squares, calibrated as "
             f"5.0 mm: a modelled printing scale error) and bowed {bow_mm} mm (its centre proud of its corners; "
             f"calibrated as a plane: a modelled unflatness). Errors against the "
             f"simulator's truth; the first column is the committed `heart_realistic_ms8.json`, the others "
             f"calibrate the same rendered set differently, for attribution.", "",
             "| | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols),
             row("focal length error (fx, fy)", lambda x: ", ".join(f"{v:+.3f} %" for v in x["focal_error_pct"])),
             row("principal point error (cx, cy)",
                 lambda x: ", ".join(f"{v:+.2f} px" for v in x["principal_point_error_px"])),
             row("projector centre error", lambda x: f"{x['projector_centre_error_mm']:.3f} mm"),
             row("median (max) ray direction error",
                 lambda x: f"{x['median_ray_direction_error_deg']:.3f} ({x['max_ray_direction_error_deg']:.2f}) deg"),
             row("ray fit RMS (per point)", lambda x: f"{x['ray_fit_rms_mm']:.3f} mm"),
             row("camera reprojection RMS", lambda x: f"{x['camera_rms_px']:.3f} px"),
             row("rays (fibres without one)", lambda x: f"{x['n_rays']} ("
                 + (", ".join(str(u["fibre_id"]) for u in x["uncalibrated_fibres"]) or "none") + ")"),
             row("poses skipped (board not found)", lambda x: str(len(x["skipped_poses"] or []))), "",
             "Ideal profile for comparison (docs/calibration.md: icx204 without the endoscope optics, the paper's "
             "probe, an exact board): focal 0.004 / 0.011 %, principal point 0.16 / 0.20 px, projector centre "
             "0.25 mm, median ray direction 0.039 deg, ray fit RMS 0.15 mm (decoded spots).", ""]
    return "\n".join(lines)


def main() -> int:
    from slio.atomic import write_file_atomic
    from slio.validate import read_toml
    from slrecon.calibrate import truth_calibration

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=None, help="where the rendered set is kept")
    parser.add_argument("--spp", type=int, default=8)
    parser.add_argument("--out", type=Path, default=CALIBRATIONS / "heart_realistic_ms8.json")
    args = parser.parse_args()
    work = args.work or set_directory(args.spp)
    poses = render_set(work, args.spp)
    truth = truth_calibration(poses[0])
    runs = {}
    calibrate(poses, args.out, "--square-mm", str(NOMINAL_SQUARE_MM))
    runs["decoded spots, nominal 5.0 mm board (committed)"] = errors(args.out, truth)
    board = read_toml(BOARD, what="calibration board")["shape"][0]
    with tempfile.TemporaryDirectory() as tmp:
        board_mm = board["square_mm"]
        calibrate(poses, Path(tmp) / "exact_board.json", "--square-mm", str(board_mm))
        runs[f"decoded spots, true {board_mm} mm board"] = errors(Path(tmp) / "exact_board.json", truth)
        calibrate(poses, Path(tmp) / "manual.json", "--square-mm", str(NOMINAL_SQUARE_MM), "--truth-correspondences")
        runs["truth correspondences, nominal board"] = errors(Path(tmp) / "manual.json", truth)
    text = markdown(runs, args.spp, board)
    print(text)
    write_file_atomic(args.out.with_suffix(".md"), text)
    write_file_atomic(args.out.with_name(args.out.stem + "_errors.json"),
                      json.dumps({"render": {**RENDER, "spp": args.spp, "board": BOARD.name}, "calibrate": CALIBRATE,
                                  "runs": runs}, indent=1) + "\n")
    print(f"wrote {args.out} (.md, _errors.json); the rendered set is in {work}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
