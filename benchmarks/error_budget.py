"""The error budget (issue 18, part 3): what each modelled imperfection costs the decoders.

A realistic-profile suite (benchmarks/suites/heart_realistic.toml, the heart phantom, or
bowel_realistic.toml, the in-vivo bowel: every effect on) is run through slbench, then again with each
effect it has turned off in turn, and once with all of them off (the ideal profile on the same views).
Per run, camera and decoder (ours ``fast``, the paper's as written ``paper``, and manual = the truth
correspondences): detection and identification Sen / Pre and the surface error after ICP, means over
the frames; beside the paper's Table 1 for the heart phantom (the paper tabulates no in-vivo figures).
An effect's cost is the realistic run's score minus the run without it. An effect the suite does not
have (the bowel suite has no estimated calibration: its rig differs from the board set's) is skipped.

Effects (``EFFECTS``: name -> the suite fields that turn it off):
  endoscope optics         sensor = "icx204_endoscope" (the same CCD without cameras/icx204_rigid_endoscope.toml's
                           depth of field, blur, lateral colour and field stop, slsim.optics; cos^4 vignetting
                           is in both: the geometry's there, the optics' here)
  camera depth of field    optics_set.defocus = false (the endoscope's optics otherwise kept)
  oblique incidence        render.oblique_incidence = false (slsim.render.DiffusionTerm)
  fibre imperfections      probe_set: no transmission spread, no damaged fibres (probes/realistic.toml's)
  probe pupil aberration   probe_set: grin_pupil_aberration_mm = 0 (all beams from one centre again)
  background light         render.illumination = "sl" (the endoscope's white light left on)
  estimated calibration    no ``calibration`` field: each frame's true calibration instead of
                           benchmarks/calibrations/heart_realistic_ms8.json (benchmarks/make_calibration.py:
                           the realistic profile's rendered board set, ``slrecon calibrate`` on decoded spots),
                           used to decode (epipolar identification) and reconstruct both cameras' frames. A run
                           that keeps it but turns off a device effect (optics, fibres, aberration) is
                           calibrated again through its own camera and probe (``own_calibration``)

    .venv/bin/python benchmarks/error_budget.py [--cache DIR] [--suite benchmarks/suites/heart_realistic.toml]

Writes results/error_budget_NAME.json, .md (the table) and .png (identification Sen / Pre and surface
error per run, as bars), NAME the suite's name without "_realistic" (heart, bowel).
Frames are cached (slbench's cache, default ~/.cache/slbench/frames): a second run decodes only.
No parameter is tuned towards the paper's numbers: the distance is what it is.
"""
from __future__ import annotations

import argparse
import copy
import hashlib
import json
import platform
import sys
import time
from pathlib import Path

from slbench.cli import DEFAULT_CACHE
from slbench.run import run_suite
from slbench.suite import suite_from_table
from slio.atomic import write_file_atomic
from slio.validate import read_toml

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
DEFAULT_SUITE = REPO / "benchmarks" / "suites" / "heart_realistic.toml"

#: effect -> the suite fields (top-level key -> value, or (table, key) -> value; None: the key removed)
#: that turn it off
EFFECTS = {
    "endoscope optics": {"sensor": "icx204_endoscope"},
    "camera depth of field": {("optics_set", "defocus"): False},
    "oblique incidence": {("render", "oblique_incidence"): False},
    "fibre imperfections": {("probe_set", "transmission_spread"): 0.0, ("probe_set", "damaged_fibres"): []},
    "probe pupil aberration": {("probe_set", "grin_pupil_aberration_mm"): 0.0},
    "background light": {("render", "illumination"): "sl"},
    "estimated calibration": {"calibration": None},
}
#: the paper's Table 1 (real heart phantom, multispectral camera, 8 frames), means over frames: shown beside
#: the suites of PAPER_SUITES only
PAPER_SUITES = ("heart_realistic",)
PAPER = {"automatic": {"sen_i": 0.6874, "pre_i": 0.9670, "surface_mean_mm": 0.88},
         "manual": {"sen_i": 1.0, "pre_i": 1.0, "surface_mean_mm": 0.64}}
#: how to read the other effects' costs when the realistic run has an estimated calibration
CALIBRATION_NOTE = (
    "Each run that keeps the estimated calibration but changes the device (the camera's optics, the probe) is "
    "decoded and reconstructed with a calibration estimated again through that run's own camera and probe "
    "(benchmarks/make_calibration.py's board set and `slrecon calibrate`, as for the realistic run), so an "
    "effect's cost is not a calibration that no longer fits its frames. The runs that change only the scene's "
    "light (oblique incidence, the white light) keep the realistic calibration: the board set does not depend "
    "on them.")
METRICS = ("sen_d", "pre_d", "sen_i", "pre_i", "surface_mean_mm")
#: the suite fields that change the device a calibration is estimated through (camera optics, probe)
DEVICE_FIELDS = ("sensor", "optics_set", "probe", "probe_set")


def variant(table: dict, off: list[str]) -> dict:
    """The suite table with the effects ``off`` turned off (``EFFECTS``)."""
    table = copy.deepcopy(table)
    for effect in off:
        for key, value in EFFECTS[effect].items():
            if isinstance(key, tuple):
                table.setdefault(key[0], {})[key[1]] = value
            elif value is None:
                table.pop(key, None)
            else:
                table[key] = value
    return table


def _calibration_note(table: dict) -> str:
    """What the realistic run calibrates with (the runs without the effect: each frame's true calibration)."""
    calib = table.get("calibration")
    if calib is None:
        return "each frame's true calibration"
    return f"the estimated calibration `{calib}` (both cameras; each frame's true one where it is off)"


def means(results: dict) -> dict:
    """{camera/decoder: {metric: mean over frames}} of one slbench result."""
    out = {}
    for key, group in results["aggregate"].items():
        _, camera, decoder = key.split("/")
        out[f"{camera}/{decoder}"] = {m: group[m]["mean"] for m in METRICS if m in group}
    return out


def toml_tables(tables: dict[str, dict]) -> str:
    """TOML text of flat tables (name -> {key: string, number, bool or list}); JSON's literals are TOML's."""
    return "".join(f"[{name}]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in table.items()) + "\n"
                   for name, table in tables.items())


def own_calibration(suite, work: Path) -> Path:
    """A calibration estimated through the camera and probe of ``suite`` (a slbench Suite;
    make_calibration.estimate), kept in ``work`` by a digest of them: the suite's probe (with its
    ``probe_set``) is written there as a probe file, and its camera with the ``optics_set`` fields as a
    camera file."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    import make_calibration
    from slsim.camera import camera_file
    from slsim.projector import ProjectorConfig, load_probe

    config = suite.probe_config()  # a ProjectorConfig with probe_set, else the probe's name or file
    config = config if isinstance(config, ProjectorConfig) else load_probe(config or "paper")
    probe_text = toml_tables({"probe": config.to_dict()})
    camera = read_toml(camera_file(suite.sensor), what="camera file")
    if suite.optics_set:
        camera["optics"] = {**camera.get("optics", {}), **dict(suite.optics_set)}
    camera_text = toml_tables(camera)
    key = hashlib.sha256(f"{camera_text}\n{probe_text}".encode()).hexdigest()[:16]
    work.mkdir(parents=True, exist_ok=True)
    probe_file, out = work / f"probe-{key}.toml", work / f"calibration-{key}.json"
    sensor_file = work / f"camera-{key}.toml"
    for path, text in ((probe_file, probe_text), (sensor_file, camera_text)):
        if not path.is_file():
            write_file_atomic(path, text)
    if not out.is_file():
        make_calibration.estimate(out, sensor=str(sensor_file), probe=str(probe_file))
    return out


def effects_of(table: dict) -> list[str]:
    """The effects the suite has on: those whose off-fields change its table."""
    return [effect for effect in EFFECTS if variant(table, [effect]) != table]


def markdown(runs: dict[str, dict], decoders: list[str], cameras: list[str], paper: bool) -> str:
    """One row per run, per camera and decoder: ident. Sen / Pre (%) and mean surface error (mm); with
    ``paper``, the paper's Table 1 beside them."""
    head = ["run"] + [f"{'8-band' if c == 'ms8' else 'RGB'} {d}" for c in cameras for d in decoders]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" + "---:|" * (len(head) - 1)]
    for name, scores in runs.items():
        cells = []
        for c in cameras:
            for d in decoders:
                s = scores.get(f"{c}/{d}")
                cells.append("" if s is None else f"{100 * s['sen_i']:.1f} / {100 * s['pre_i']:.1f} %, "
                                                  f"{s['surface_mean_mm']:.3f} mm")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    for kind, p in (PAPER.items() if paper else ()):
        cells = ["" for _ in head[1:]]
        where = [i for i, (c, d) in enumerate((c, d) for c in cameras for d in decoders)
                 if c == "ms8" and d == ("paper" if kind == "automatic" else "manual")]
        for i in where:
            cells[i] = f"{100 * p['sen_i']:.1f} / {100 * p['pre_i']:.1f} %, {p['surface_mean_mm']:.2f} mm"
        lines.append(f"| *the paper's Table 1, {kind} (real phantom)* | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def cost_markdown(costs: dict, cameras: list[str], decoders: list[str]) -> str:
    """What each effect costs: realistic minus without it, ident. Sen (points) and surface error (mm)."""
    keys = [f"{c}/{d}" for c in cameras for d in decoders if d != "manual"]
    head = ["effect"] + [k.replace("ms8", "8-band").replace("rgb", "RGB") for k in keys]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" + "---:|" * len(keys)]
    for effect, by_key in costs.items():
        cells = [f"{100 * by_key[k]['sen_i']:+.1f} pt, {by_key[k]['surface_mean_mm']:+.3f} mm" for k in keys]
        lines.append(f"| {effect} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(runs: dict[str, dict], decoders: list[str], cameras: list[str], path: Path, title: str) -> None:
    """Bars: identification Sen, Pre and surface error per run, one group per camera/decoder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    keys = [f"{c}/{d}" for c in cameras for d in decoders]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    width = 0.8 / len(runs)
    for ax, metric, label in zip(axes, ("sen_i", "pre_i", "surface_mean_mm"),
                                 ("identification Sen", "identification Pre", "mean surface error (mm)")):
        for i, (name, scores) in enumerate(runs.items()):
            values = [scores.get(k, {}).get(metric, np.nan) for k in keys]
            ax.bar(np.arange(len(keys)) + i * width, values, width, label=name)
        ax.set_xticks(np.arange(len(keys)) + 0.4 - width / 2, [k.replace("ms8", "8-band") for k in keys],
                      rotation=20)
        ax.set_title(label)
        if metric != "surface_mean_mm":
            ax.set_ylim(0.5, 1.01)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(runs), fontsize=8)
    fig.suptitle(f"Error budget, {title}: the realistic profile, each effect off, all off (ideal)")
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", type=Path, default=DEFAULT_SUITE)
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    parser.add_argument("--out", type=Path, help="results JSON (default results/error_budget_NAME.json)")
    args = parser.parse_args()
    suite_path = args.suite.resolve()
    suite_name = str(suite_path.relative_to(REPO)) if suite_path.is_relative_to(REPO) else str(suite_path)
    table = read_toml(suite_path)
    short = str(table.get("name", suite_path.stem)).removesuffix("_realistic")
    args.out = args.out or RESULTS / f"error_budget_{short}.json"
    paper = table.get("name") in PAPER_SUITES
    effects = effects_of(table)
    plan = {"realistic": []}
    plan.update({f"without {effect}": [effect] for effect in effects})
    plan["ideal (all off)"] = effects
    runs, raw = {}, {}
    for name, off in plan.items():
        t0 = time.perf_counter()
        run_table = variant(table, off)
        if "calibration" in run_table and any(run_table.get(f) != table.get(f) for f in DEVICE_FIELDS):
            run_table["calibration"] = str(own_calibration(suite_from_table(run_table, suite_path),
                                                           args.cache.parent / "budget"))
            print(f"{name}: calibrated through its own device: {run_table['calibration']}", flush=True)
        suite = suite_from_table(run_table, suite_path)
        result = run_suite(suite, args.cache, progress=lambda message: print(f"  {name}: {message}", flush=True))
        runs[name], raw[name] = means(result), {"off": off, "timings_s": result["timings_s"],
                                                 "calibration": run_table.get("calibration"),
                                                 "frames": [f["frame"] for f in result["frames"]]}
        print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
    decoders = ["manual"] + [m for m in table["methods"]]
    cameras = list(table["cameras"])
    costs = {effect: {key: {m: runs["realistic"][key][m] - runs[f"without {effect}"][key][m] for m in METRICS
                            if m in runs["realistic"][key]} for key in runs["realistic"]} for effect in effects}
    text = (markdown(runs, decoders, cameras, paper) + "\n\nCost of each effect (the realistic run minus the run "
            "without it; identification Sen in points, mean surface error in mm):\n\n"
            + cost_markdown(costs, cameras, decoders))
    if "calibration" in table:
        text += "\n\n" + CALIBRATION_NOTE
    print(text)
    result = {"format": "error-budget/1", "suite": suite_name, "effects": effects,
              "runs": runs, "cost_of_each_effect": costs, "paper_table1_mean": PAPER if paper else None, "details": raw,
              "machine": platform.platform()}
    write_file_atomic(args.out, json.dumps(result, indent=1) + "\n")
    title = str(table.get("description", short)).split(",")[0]
    write_file_atomic(args.out.with_suffix(".md"), f"# Error budget: {title}\n\n"
                      f"`.venv/bin/python benchmarks/error_budget.py` ({args.suite.name}); identification Sen / Pre "
                      "and mean surface error after ICP, means over frames; decoded and reconstructed with "
                      f"{_calibration_note(table)}.\n\n" + text + "\n")
    figure(runs, decoders, cameras, args.out.with_suffix(".png"), title)
    print(f"wrote {args.out} (.md, .png)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
