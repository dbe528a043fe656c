"""Ablation studies: one-at-a-time sweeps of a base suite's fields (filter set, FWHM, noise, working
distance, tissue preset, ...), each point a full ``slbench run`` (cached renders shared), scored and
plotted against the swept value.

An ablation file::

    name = "filters"
    suite = "../suites/ablation_base.toml"   # the base suite (relative paths in it stay relative to it)
    method = "fast"                          # optional: the decoder whose scores are plotted (default: the
                                             # base suite's first method)
    [[axis]]
    name = "filter set"
    field = "cameras"                        # dotted path into the base suite's table (slbench.suite.apply_overrides)
    values = [["rgb"], ["ms8"], ["equal:3"], ["equal:16"]]
    labels = ["RGB", "8-band", "3", "16"]    # optional; default the values as text

Each axis point is the base suite with ``field = value``; the metrics of a point are the mean (and
std) over all its frames (scenes x poses x cameras x seeds) of the chosen decoder. Results
(``run_ablation``, JSON-ready): {"format": "slbench-ablation/1", "ablation": config, "axes": [{name,
field, points: [{label, value, n_frames, metrics: {metric: {mean, std, n}}, aggregate}]}], "versions",
"timings_s"}. ``plot_ablation`` draws one row per axis: identification Sen/Pre (%) and the mean
surface error after ICP (mm) against the swept value.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slbench.run import FrameCounter, flat_metrics, run_suite
from slbench.suite import Suite, apply_overrides, suite_from_table
from slio.atomic import write_file_atomic
from slio.errors import InputError
from slio.validate import ConfigError, check_keys, read_toml

__all__ = ["Axis", "Ablation", "load_ablation", "run_ablation", "plot_ablation", "write_ablation_report",
           "PLOTTED_METRICS", "ABLATION_FORMAT"]

ABLATION_FORMAT = "slbench-ablation/1"

#: The metrics of an ablation point (slbench.run.FLAT_METRICS names).
POINT_METRICS = ("sen_d", "pre_d", "sen_i", "pre_i", "n_points", "surface_mean_mm", "surface_max_mm", "decode_s")
#: What plot_ablation draws: (metric, label, percent?).
PLOTTED_METRICS = (("sen_i", "Ident. Sen", True), ("pre_i", "Ident. Pre", True), ("sen_d", "Det. Sen", True),
                   ("surface_mean_mm", "mean error after ICP (mm)", False))


@dataclass(frozen=True)
class Axis:
    """One swept field: ``suites[k]`` is the base suite with ``field = values[k]``."""

    name: str
    field: str
    values: tuple[Any, ...]
    labels: tuple[str, ...]
    suites: tuple[Suite, ...]


@dataclass(frozen=True)
class Ablation:
    name: str
    source: Path
    base: Path
    method: str
    axes: tuple[Axis, ...]
    description: str = ""

    @property
    def n_frames(self) -> int:
        return sum(s.n_frames for a in self.axes for s in a.suites)

    def to_dict(self) -> dict:
        return {"name": self.name, "source": str(self.source), "suite": str(self.base), "method": self.method,
                "description": self.description,
                "axes": [{"name": a.name, "field": a.field, "values": list(a.values), "labels": list(a.labels)}
                         for a in self.axes]}


def _label(value: Any) -> str:
    if isinstance(value, list) and len(value) == 1:
        value = value[0]
    return value if isinstance(value, str) else json.dumps(value)


def _axis(table: Any, base_table: dict, base_path: Path, *, source: str, field: str) -> Axis:
    check_keys(table, source=source, section=field, required=("name", "field", "values"), optional=("labels",))
    values = table["values"]
    if not isinstance(values, list) or not values:
        raise ConfigError(f"{source}: {field}.values: expected a non-empty list, got {values!r}")
    labels = table.get("labels", [_label(v) for v in values])
    if not isinstance(labels, list) or len(labels) != len(values) or not all(isinstance(x, str) for x in labels):
        raise ConfigError(f"{source}: {field}.labels: expected {len(values)} strings (one per value), got {labels!r}")
    if len(set(labels)) != len(labels):
        raise ConfigError(f"{source}: {field}.labels: labels must be unique, got {labels}")
    suites = []
    for k, value in enumerate(values):
        where = f"{field}.values[{k}]"
        variant = apply_overrides(base_table, [(str(table["field"]), value)], source=source, field=where)
        variant["name"] = f"{base_table.get('name', base_path.stem)}-{table['name']}-{labels[k]}"
        try:
            suites.append(suite_from_table(variant, base_path))
        except InputError as exc:
            raise ConfigError(f"{source}: {where} ({table['field']} = {value!r}): {exc}") from None
    return Axis(name=str(table["name"]), field=str(table["field"]), values=tuple(values), labels=tuple(labels),
                suites=tuple(suites))


def load_ablation(path: str | Path) -> Ablation:
    """Read and validate an ablation TOML file (module docstring); every variant suite is validated now."""
    path = Path(path)
    src = str(path)
    data = read_toml(path, what="ablation file")
    check_keys(data, source=src, section="", required=("name", "suite", "axis"), optional=("method", "description"))
    base = Path(str(data["suite"]))
    base = base if base.is_absolute() else path.parent / base
    base_table = read_toml(base, what="base suite file", where=f"{src}: suite")
    if not isinstance(data["axis"], list) or not data["axis"]:
        raise ConfigError(f"{src}: axis: expected one or more [[axis]] tables")
    axes = tuple(_axis(t, base_table, base, source=src, field=f"axis[{i}]") for i, t in enumerate(data["axis"]))
    if len({a.name for a in axes}) != len(axes):
        raise ConfigError(f"{src}: axis: axis names must be unique, got {[a.name for a in axes]}")
    methods = axes[0].suites[0].methods
    method = str(data.get("method", methods[0]))
    for a in axes:
        for label, s in zip(a.labels, a.suites, strict=True):
            if method not in s.methods:
                raise ConfigError(f"{src}: method: {method!r} is not a decoder of axis {a.name!r} point {label!r} "
                                  f"(its methods: {', '.join(s.methods)})")
    return Ablation(name=str(data["name"]), source=path, base=base, method=method, axes=axes,
                    description=str(data.get("description", "")))


def _point_metrics(frames: list[dict], method: str) -> dict:
    rows = [flat_metrics(f["decoders"][method]) for f in frames if method in f["decoders"]]
    out = {}
    for m in POINT_METRICS:
        v = np.asarray([r[m] for r in rows if math.isfinite(r[m])], dtype=np.float64)
        out[m] = {"mean": float(v.mean()) if len(v) else None, "std": float(v.std()) if len(v) else None,
                  "n": len(v)}
    return out


def run_ablation(ablation: Ablation, cache_dir: str | Path, *, progress: FrameCounter | None = None) -> dict:
    """Run every axis point's suite (renders cached and shared in cache_dir) and collect its metrics."""
    from slsim.pipeline import package_versions

    progress = progress or FrameCounter(ablation.n_frames)
    t0 = time.perf_counter()
    axes, render_s = [], 0.0
    for axis in ablation.axes:
        points = []
        for label, value, suite in zip(axis.labels, axis.values, axis.suites, strict=True):
            res = run_suite(suite, cache_dir, progress=progress)
            render_s += res["timings_s"]["render"]
            points.append({"label": label, "value": value, "n_frames": len(res["frames"]),
                           "metrics": _point_metrics(res["frames"], ablation.method), "aggregate": res["aggregate"]})
        axes.append({"name": axis.name, "field": axis.field, "points": points})
    return {"format": ABLATION_FORMAT, "ablation": ablation.to_dict(), "axes": axes, "versions": package_versions(),
            "timings_s": {"total": time.perf_counter() - t0, "render": render_s}}


def plot_ablation(results: dict, path: Path) -> Path:
    """One row per axis: identification Sen/Pre and detection Sen (%, left) and the mean surface
    error after ICP (mm, right) vs the swept value; error bars are the std over the point's frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes_data = results["axes"]
    fig, rows = plt.subplots(len(axes_data), 1, figsize=(max(7.0, 0.55 * max(len(a["points"]) for a in axes_data)),
                                                          3.0 * len(axes_data)), squeeze=False)
    for ax, axis in zip(rows[:, 0], axes_data, strict=True):
        x = np.arange(len(axis["points"]))
        right = ax.twinx()
        for metric, title, percent in PLOTTED_METRICS:
            st = [p["metrics"][metric] for p in axis["points"]]
            mean = np.array([np.nan if s["mean"] is None else s["mean"] for s in st]) * (100 if percent else 1)
            std = np.array([np.nan if s["std"] is None else s["std"] for s in st]) * (100 if percent else 1)
            target = ax if percent else right
            target.errorbar(x, mean, yerr=std, marker="o" if percent else "s", ms=4, capsize=2, lw=1.2,
                            label=title, color=None if percent else "k", ls="-" if percent else "--")
        ax.set_xticks(x, [p["label"] for p in axis["points"]], rotation=30 if len(x) > 8 else 0, fontsize=8)
        ax.set_ylim(0, 105)
        ax.set_ylabel("%")
        right.set_ylabel("mean error after ICP (mm)")
        right.set_ylim(bottom=0)
        ax.set_title(f"{axis['name']} ({axis['field']})", fontsize=9)
        ax.grid(alpha=0.3)
        lines = ax.get_legend_handles_labels()
        more = right.get_legend_handles_labels()
        ax.legend(lines[0] + more[0], lines[1] + more[1], fontsize=7, loc="lower left")
    fig.suptitle(f"slbench ablation {results['ablation']['name']}: decoder '{results['ablation']['method']}', "
                 f"mean +- std over each point's frames", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.25 / fig.get_figheight()))  # room for the suptitle
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _cell(stat: dict, metric: str) -> str:
    if stat["mean"] is None:
        return "-"
    if metric in ("sen_d", "pre_d", "sen_i", "pre_i"):
        return f"{100 * stat['mean']:.1f} %"
    return f"{stat['mean']:.0f}" if metric == "n_points" else f"{stat['mean']:.3f}"


def write_ablation_report(results: dict, path: str | Path) -> Path:
    """Markdown tables (one per axis) and the figure ``<stem>_ablation.png`` beside ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure = plot_ablation(results, path.with_name(f"{path.stem}_ablation.png"))
    a = results["ablation"]
    t = results["timings_s"]
    lines = [f"# slbench ablation `{a['name']}`", "", a.get("description", ""), "",
             f"Base suite `{a['suite']}`, decoder '{a['method']}'; {t['total']:.0f} s in all ({t['render']:.0f} s "
             f"rendering). Each point: mean over its frames.", "", f"![ablation]({figure.name})", ""]
    for axis in results["axes"]:
        lines += [f"## {axis['name']} (`{axis['field']}`)", "",
                  "| Value | Frames | Det. Sen | Det. Pre | Ident. Sen | Ident. Pre | Points | Mean error (mm) | "
                  "Max error (mm) | Decode (s) |", "|---|---|---|---|---|---|---|---|---|---|"]
        for p in axis["points"]:
            m = p["metrics"]
            cells = [_cell(m[k], k) for k in POINT_METRICS]
            lines.append(f"| {p['label']} | {p['n_frames']} | {' | '.join(cells)} |")
        lines.append("")
    lines += ["## Configuration", "", "```json", json.dumps(a, indent=1), "```", "", "## Versions", "", "```json",
              json.dumps(results["versions"], indent=1), "```", ""]
    write_file_atomic(path, "\n".join(lines))
    return path
