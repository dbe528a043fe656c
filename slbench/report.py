"""Markdown report of one ``slbench run``: configuration and versions, the paper's Table 1 per scene
and camera (median / mean / max over frames of identification Sen/Pre and of the per-frame mean,
std and max surface error after ICP; manual vs automatic) beside the paper's numbers, and a
Fig. 5-style bar chart (detection and identification Sen/Pre, mean +- std over frames, per scene
and camera) as a PNG beside the Markdown file.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from slbench.run import group_key

__all__ = ["PAPER_TABLE1", "PAPER_FIG5_TEXT", "table1_rows", "write_report", "plot_fig5"]

#: The paper's Table 1 (heart phantom, 8 frames; multispectral camera): (decoding, statistic) ->
#: (Sen_i %, Pre_i %, mean, std, max error mm).
PAPER_TABLE1 = {
    ("Manual", "Median"): (100.00, 100.00, 0.65, 0.32, 2.52),
    ("Manual", "Mean"): (100.00, 100.00, 0.64, 0.35, 2.78),
    ("Manual", "Max"): (100.00, 100.00, 0.72, 0.44, 5.04),
    ("Automatic", "Median"): (70.51, 98.33, 0.71, 0.40, 3.08),
    ("Automatic", "Mean"): (68.74, 96.70, 0.88, 0.67, 5.58),
    ("Automatic", "Max"): (90.76, 100.00, 2.17, 2.65, 23.76),
}
#: What the paper says of Fig. 5 in words (its bars carry no printed values).
PAPER_FIG5_TEXT = ("Paper, Fig. 5 / Sect. 3.1: detection Sen > 75 % and Pre > 80 % on average for every image set; "
                   "identification Pre > 95 % on average for both cameras; multispectral average Pre > 97 %, "
                   "Sen > 62 %; phantom: RGB higher Sen_i, multispectral higher Pre_i; in vivo bowel: multispectral "
                   "higher in both, especially Pre_i.")
_COLUMNS = ("sen_i", "pre_i", "surface_mean_mm", "surface_std_mm", "surface_max_mm")
_STATS = (("Median", "median"), ("Mean", "mean"), ("Max", "max"))


def _cell(value, percent: bool) -> str:
    if value is None:
        return "-"
    return f"{100 * value:.2f} %" if percent else f"{value:.2f}"


def table1_rows(results: dict, scene: str, camera: str, *, paper: bool = False) -> list[str]:
    """Markdown rows of Table 1 for one scene and camera: manual, each decoder method (then, with
    ``paper``, the paper's heart-phantom rows)."""
    agg = results["aggregate"]
    decoders = (["manual"] if results["suite"].get("manual", True) else []) + list(results["suite"]["methods"])
    rows = []
    for decoder in decoders:
        group = agg.get(group_key(scene, camera, decoder))
        if group is None:
            continue
        label = "Manual" if decoder == "manual" else f"Automatic ({decoder})"
        for title, stat in _STATS:
            cells = [_cell(group[c][stat], c in ("sen_i", "pre_i")) for c in _COLUMNS]
            rows.append(f"| {label} | {title} | {' | '.join(cells)} | {group['sen_i']['n']} |")
    for (label, title), values in PAPER_TABLE1.items() if paper else ():
        cells = [f"{v:.2f} %" if i < 2 else f"{v:.2f}" for i, v in enumerate(values)]
        rows.append(f"| *Paper: {label}* | {title} | {' | '.join(cells)} | 8 |")
    return rows


def plot_fig5(results: dict, path: Path) -> Path:
    """Fig. 5-style bars: Sen_d, Pre_d, Sen_i, Pre_i (mean +- std over frames), per scene x camera, for
    the suite's first decoder method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suite = results["suite"]
    method = suite["methods"][0]
    scenes = [s["name"] for s in suite["scenes"]]
    cameras = suite["cameras"]
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.4), sharey=True)
    width = 0.8 / max(len(cameras), 1)
    for ax, (metric, title) in zip(axes, (("sen_d", "Detection Sen"), ("pre_d", "Detection Pre"),
                                          ("sen_i", "Identification Sen"), ("pre_i", "Identification Pre")),
                                   strict=True):
        for k, camera in enumerate(cameras):
            stats = [results["aggregate"].get(group_key(s, camera, method), {}).get(metric, {}) for s in scenes]
            mean = [100 * (st.get("mean") or 0.0) for st in stats]
            std = [100 * (st.get("std") or 0.0) for st in stats]
            ax.bar(np.arange(len(scenes)) + (k - (len(cameras) - 1) / 2) * width, mean, width, yerr=std,
                   capsize=3, label=Path(camera).stem)
        ax.set_xticks(np.arange(len(scenes)), scenes, rotation=15, fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.set_ylim(0, 105)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("%")
    axes[-1].legend(fontsize=8, loc="lower right")
    fig.suptitle(f"slbench {suite['name']}: decoder '{method}', mean +- std over frames", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(results: dict, path: str | Path) -> Path:
    """Write the Markdown report to ``path`` and its figure to ``<stem>_fig5.png`` beside it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suite = results["suite"]
    figure = plot_fig5(results, path.with_name(f"{path.stem}_fig5.png"))
    n = len(results["frames"])
    t = results["timings_s"]
    lines = [f"# slbench report: suite `{suite['name']}`", "",
             f"{n} frames ({len(suite['scenes'])} scenes x poses x {len(suite['cameras'])} cameras x "
             f"{len(suite['seeds'])} seeds), {suite['width_px'] or 'sensor'} x {suite['height_px'] or 'sensor'} px, "
             f"{suite['spp']} spp, sensor {suite['sensor']}, decoders {', '.join(suite['methods'])}; "
             f"{t['total']:.0f} s in all ({t['render']:.0f} s rendering, {sum(f['cached'] for f in results['frames'])} "
             f"frames from the cache).", "",
             "Surface errors (mm) are point-to-surface distances to the ground-truth mesh after rigid ICP, as in the "
             "paper; the reconstruction uses the frame's true calibration. Manual = the truth correspondences (exact "
             "image positions: their error is the triangulation's alone, ~0). The paper's rows (heart phantom, "
             "multispectral camera, 8 frames) are shown under the heart-phantom tables.", ""]
    for scene in (s["name"] for s in suite["scenes"]):
        for camera in suite["cameras"]:
            lines += [f"## Table 1: {scene}, camera {Path(camera).stem}", "",
                      "| Decoding | Statistic | Ident. Sen | Ident. Pre | Mean error (mm) | Std error (mm) | "
                      "Max error (mm) | Frames |",
                      "|---|---|---|---|---|---|---|---|",
                      *table1_rows(results, scene, camera, paper="heart" in scene), ""]
    lines += ["## Fig. 5: detection and identification", "", f"![Fig. 5]({figure.name})", "", PAPER_FIG5_TEXT, "",
              "| Scene / camera / decoder | Det. Sen | Det. Pre | Ident. Sen | Ident. Pre | Points | "
              "Error without ICP (mm) | Decode (s) |", "|---|---|---|---|---|---|---|---|"]
    for group, g in results["aggregate"].items():
        cells = [_cell(g[m]["mean"], m in ("sen_d", "pre_d", "sen_i", "pre_i"))
                 for m in ("sen_d", "pre_d", "sen_i", "pre_i", "n_points", "surface_true_mean_mm", "decode_s")]
        lines.append(f"| {group} | {' | '.join(cells)} |")
    lines += ["", "(means over frames)", "", "## Configuration", "", "```json",
              json.dumps(suite, indent=1), "```", "", "## Versions", "", "```json",
              json.dumps(results["versions"], indent=1), "```", ""]
    path.write_text("\n".join(lines))
    return path
