"""How much the realistic profile's results move when each modelled assumption is varied over its
plausible range (issue 18, part 3: the error budget's sensitivity to what is assumed, not measured).

Base: a realistic suite (default benchmarks/suites/heart_realistic.toml) decoded and reconstructed
with each frame's true calibration: the estimated calibration was estimated with the base
assumptions (benchmarks/make_calibration.py), so with it a changed camera or probe would measure the
mismatch, not the assumption. The calibration board's own assumption (its bow) is the exception: it
acts only through the estimated calibration, so each of its values is calibrated again
(make_calibration.estimate on a board file with that bow) and compared with the suite's own estimated
calibration. Each assumption is set to its low and to its high value in turn, every other value at
the base; the suite is run through slbench (frames cached: a second run decodes only).

``ASSUMPTIONS``: the modelled values of the realistic profile that can move a decoder's result, each
with its base and a plausible range, and why that range (none of them is a measurement of the
paper's device; the ranges are the project's judgement of what such a device could have):
  residual aberration blur   cameras/icx204_rigid_endoscope.toml [optics] aberration_sigma_um
  lateral colour             the same file, lateral_ca_per_nm
  camera focus distance      the same file, focus_distance_mm (the depth of field's sharp depth)
  axial colour               the same file, axial_ca_per_nm
  fibre transmission spread  probes/realistic.toml transmission_spread
  GRIN pupil aberration      probes/realistic.toml grin_pupil_aberration_mm
  white light left on        render.white_light_power_w (the endoscope light during SL capture)
  read noise                 the sensor's read_noise_e (sensor_set)
  optics transmission        the endoscope + coupler transmission (sensor_set optics_transmission)
  calibration board bow      benchmarks/calibrations/board_realistic.toml bow_mm (with the estimated calibration)

    .venv/bin/python benchmarks/assumption_sweep.py [--suite S] [--cache DIR] [--work DIR]

Writes results/assumption_sweep_NAME.json and .md (NAME: the suite's name without "_realistic");
the varied camera and probe files are written to ``--work`` (default ~/.cache/slbench/sweep).
No value is tuned towards the paper's numbers: the table shows how far each range moves the result.
"""
from __future__ import annotations

import argparse
import copy
import json
import platform
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from error_budget import METRICS, RESULTS, means  # noqa: E402

from slbench.cli import DEFAULT_CACHE  # noqa: E402
from slbench.run import run_suite  # noqa: E402
from slbench.suite import suite_from_table  # noqa: E402
from slio.atomic import write_file_atomic  # noqa: E402
from slio.validate import read_toml  # noqa: E402

DEFAULT_SUITE = REPO / "benchmarks" / "suites" / "heart_realistic.toml"


@dataclass(frozen=True)
class Assumption:
    """One modelled value: where it lives (``where``: "optics" = the suite's camera file's [optics],
    "probe" = the suite's probe file's [probe], "render" = the suite's render table, "sensor_set" =
    the sensor's fields, "board" = make_calibration's board file), its key, its base value, the values
    tried and why that range."""

    name: str
    where: str
    key: str
    base: float
    values: tuple[float, ...]
    why: str


ASSUMPTIONS = (
    Assumption("residual aberration blur", "optics", "aberration_sigma_um", 4.65, (2.325, 9.3),
               "0.5-2 px (2.3-9.3 um) Gaussian sigma: a sharp to a soft standard-definition rod-lens endoscope"),
    Assumption("lateral colour", "optics", "lateral_ca_per_nm", 1.5e-5, (0.0, 3.0e-5),
               "0 to 1 % magnification difference over 420-750 nm: a corrected to a poorly corrected relay"),
    Assumption("camera focus distance", "optics", "focus_distance_mm", 100.0, (80.0, 130.0),
               "80-130 mm: the coupler focused anywhere from in front of the phantom to behind its far side"),
    Assumption("axial colour", "optics", "axial_ca_per_nm", 7e-7, (0.0, 2.2e-5),
               "0 to an uncorrected singlet's (its power's dispersion f / V, V = 64 over the F-C lines)"),
    Assumption("fibre transmission spread", "probe", "transmission_spread", 0.15, (0.05, 0.30),
               "5-30 % relative std of fibre throughput in an incoherent multimode bundle"),
    Assumption("GRIN pupil aberration", "probe", "grin_pupil_aberration_mm", 2.5, (0.0, 10.0),
               "0-10 mm per tan^2(theta): beams from one point to field-edge crossings 0.4 mm off the centre"),
    Assumption("white light left on", "render", "white_light_power_w", 0.5, (0.1, 2.0),
               "0.1-2 W at the tip: a dimmed to a full xenon/LED endoscope light"),
    Assumption("read noise", "sensor_set", "read_noise_e", 12.0, (8.0, 20.0),
               "8-20 e- rms: the range of 2012-era interline CCD cameras"),
    Assumption("optics transmission", "sensor_set", "optics_transmission", 0.4, (0.2, 0.6),
               "0.2-0.6: a long, many-lens rigid endoscope and coupler to a short one"),
    Assumption("calibration board bow", "board", "bow_mm", 0.15, (0.0, 0.3),
               "0-0.3 mm over the 60 x 45 mm board: a flat (glass) target to a printed sheet on a warped board"),
)


def _replaced(text: str, key: str, value: float, source: Path) -> str:
    """``text`` (a TOML file) with the one line ``key = ...`` set to ``value`` (its comment kept)."""
    pattern = re.compile(rf"^({re.escape(key)}\s*=\s*)([^#\n]*?)(\s*(#.*)?)$", re.M)
    new, n = pattern.subn(lambda m: f"{m.group(1)}{value!r}{m.group(3)}", text)
    if n != 1:
        raise SystemExit(f"{source}: expected one line '{key} = ...', found {n}")
    return new


def varied(table: dict, suite_path: Path, assumption: Assumption, value: float, work: Path) -> dict:
    """The suite table with ``assumption`` set to ``value`` and the true calibration (no ``calibration``);
    a varied camera or probe file is written to ``work``. A board assumption instead keeps an estimated
    calibration: the one make_calibration.estimate makes from a board file with ``value``."""
    from slsim.camera import camera_file
    from slsim.projector import probe_file

    table = copy.deepcopy(table)
    if assumption.where == "board":
        import make_calibration

        board = work / f"board_{assumption.key}_{value!r}.toml"
        text = _replaced(make_calibration.BOARD.read_text(), assumption.key, value, make_calibration.BOARD)
        if not board.is_file() or board.read_text() != text:
            write_file_atomic(board, text)
        calibration = work / f"calibration_{assumption.key}_{value!r}.json"
        if not calibration.is_file():
            make_calibration.estimate(calibration, board=board)
        table["calibration"] = str(calibration)
        return table
    table.pop("calibration", None)
    if assumption.where in ("optics", "probe"):
        suite = suite_from_table(table, suite_path)  # the camera and probe files, resolved as the suite does
        field = "sensor" if assumption.where == "optics" else "probe"
        source = camera_file(suite.sensor) if field == "sensor" else probe_file(suite.probe or "paper")
        out = work / f"{source.stem}_{assumption.key}_{value!r}.toml"
        text = _replaced(source.read_text(), assumption.key, value, source)
        if not out.is_file() or out.read_text() != text:
            write_file_atomic(out, text)
        table[field] = str(out)
    else:
        table.setdefault(assumption.where, {})[assumption.key] = value
    return table


def markdown(rows: list[dict], keys: list[str]) -> str:
    """One row per (assumption, value): ident. Sen / Pre and mean surface error per camera/decoder."""
    head = ["assumption", "value"] + [k.replace("ms8", "8-band").replace("rgb", "RGB") for k in keys]
    lines = ["| " + " | ".join(head) + " |", "|---|---:|" + "---:|" * len(keys)]
    for row in rows:
        cells = []
        for k in keys:
            s = row["scores"].get(k)
            cells.append("" if s is None else f"{100 * s['sen_i']:.1f} / {100 * s['pre_i']:.1f} %, "
                                              f"{s['surface_mean_mm']:.3f} mm")
        lines.append(f"| {row['assumption']} | {row['value']:g}{' (base)' if row['base'] else ''} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def spread_markdown(spread: dict, keys: list[str]) -> str:
    """Per assumption: the largest move over its range from the base run (Sen points, surface mm)."""
    head = ["assumption (range)"] + [k.replace("ms8", "8-band").replace("rgb", "RGB") for k in keys]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * len(keys)]
    for name, (values, by_key) in spread.items():
        cells = [f"{100 * by_key[k]['sen_i']:.1f} pt, {by_key[k]['surface_mean_mm']:.3f} mm" for k in keys]
        lines.append(f"| {name} ({values}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", type=Path, default=DEFAULT_SUITE)
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    parser.add_argument("--work", type=Path, default=Path.home() / ".cache" / "slbench" / "sweep")
    args = parser.parse_args()
    suite_path = args.suite.resolve()
    table = read_toml(suite_path)
    short = str(table.get("name", suite_path.stem)).removesuffix("_realistic")
    out = RESULTS / f"assumption_sweep_{short}.json"
    args.work.mkdir(parents=True, exist_ok=True)

    def run(name: str, suite_table: dict) -> dict:
        t0 = time.perf_counter()
        result = run_suite(suite_from_table(suite_table, suite_path), args.cache,
                           progress=lambda message: print(f"  {name}: {message}", flush=True))
        print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
        return means(result)

    base_table = copy.deepcopy(table)
    base_table.pop("calibration", None)
    bases = {"true": run("base", base_table)}
    if any(a.where == "board" for a in ASSUMPTIONS) and "calibration" in table:
        bases["estimated"] = run("base, estimated calibration", table)
    rows, spread = [], {}
    for a in ASSUMPTIONS:
        if a.where == "board" and "estimated" not in bases:
            continue  # a suite without an estimated calibration has no board
        base = bases["estimated" if a.where == "board" else "true"]
        scored = {a.base: base}
        for value in a.values:
            scored[value] = run(f"{a.name} = {value:g}", varied(table, suite_path, a, value, args.work))
        for value in sorted(scored):
            rows.append({"assumption": a.name, "key": a.key, "where": a.where, "value": value,
                         "base": value == a.base, "scores": scored[value],
                         "calibration": "estimated" if a.where == "board" else "true"})
        spread[a.name] = (f"{min(scored):g}-{max(scored):g}", {
            k: {m: max(abs(scored[v][k][m] - base[k][m]) for v in scored) for m in METRICS if m in base[k]}
            for k in base})
    keys = list(bases["true"])
    text = (markdown(rows, keys) + "\n\nLargest move from the base over each range (identification Sen in points, "
            "mean surface error in mm):\n\n" + spread_markdown(spread, keys))
    print(text)
    why = "\n".join(f"- {a.name} (`{a.where}.{a.key}`, base {a.base:g}): {a.why}" for a in ASSUMPTIONS)
    write_file_atomic(out, json.dumps({"format": "assumption-sweep/1", "suite": str(suite_path.relative_to(REPO)),
                                       "calibration": "each frame's true calibration (the board's bow: "
                                                      "estimated at each value)",
                                       "rows": rows,
                                       "largest_move": {n: v for n, (_, v) in spread.items()},
                                       "ranges": {a.name: {"where": a.where, "key": a.key, "base": a.base,
                                                           "values": list(a.values), "why": a.why}
                                                  for a in ASSUMPTIONS},
                                       "machine": platform.platform()}, indent=1) + "\n")
    write_file_atomic(out.with_suffix(".md"),
                      f"# Sensitivity to the modelled assumptions: {short}\n\n"
                      f"`.venv/bin/python benchmarks/assumption_sweep.py --suite {suite_path.relative_to(REPO)}`: "
                      "each assumption at its low and high value, every other at the base; identification Sen / "
                      "Pre and mean surface error after ICP, means over frames, each frame's true calibration "
                      "(the estimated one fits the base assumptions only), but for the calibration board's bow, "
                      "which is calibrated again at each value (the suite's estimated calibration is its base). "
                      "The ranges, and why:\n\n"
                      f"{why}\n\n{text}\n")
    print(f"wrote {out} (.md)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
