"""Render time, spot noise and peak memory vs samples per pixel, against two baselines.

Methods (all with Mitsuba's path integrator, max_depth 3, on the same scene and camera):
  fibre  the project's ProjectorEmitter + fibre-guided wavelength sampling (slsim default)
  film   the same ProjectorEmitter, wavelengths sampled by Mitsuba's specfilm (its default)
  spots  127 built-in Mitsuba `spot` emitters, specfilm wavelength sampling

Spot noise: relative standard deviation inside the spots, from two renders with different seeds,
    noise = sqrt(mean((X1 - X2)^2) / 2) / mean((X1 + X2) / 2)
over the pixel-channels of the spot cores (truth label >= 0, reference radiance >= 25 % of the
spot's peak, channels carrying >= 10 % of the pixel's strongest channel), the reference being a
64 spp fibre render. A robust variant uses the median absolute relative difference (x 1.4826).
Equal-time comparison: noise^2 x time is constant for an unbiased Monte Carlo estimator, so
efficiency = 1 / (noise^2 x time) and the equal-time noise ratio is sqrt(efficiency ratio).

Indirect noise: over surface pixels lit only by interreflections (more than 2 px from any
beam-lit pixel), sqrt(mean((X1 - X2)^2) / 2) / mean(reference): the fireflies of curved scenes;
``indirect_level`` is that light's mean relative to the spot cores'.

Each (scene, camera, method) group runs in its own process so its peak resident memory is its own.

    .venv/bin/python benchmarks/render_noise.py [--quick] [--out benchmarks/results/render_noise.json]
"""
from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SPP = {"fibre": (2, 4, 8, 16, 32), "film": (4, 16, 64), "spots": (4, 16, 64)}
QUICK_SPP = {"fibre": (4, 16), "film": (16,), "spots": (16,)}


def _spot_mask(reference: np.ndarray, label: np.ndarray) -> np.ndarray:
    """(H, W, C) bool: spot-core pixel-channels that carry the spot's colour (see module docstring)."""
    total = reference.sum(axis=2)
    peak = np.zeros(int(label.max()) + 2)
    np.maximum.at(peak, label.ravel() + 1, total.ravel())
    core = (label >= 0) & (total >= 0.25 * peak[label + 1])
    significant = reference >= 0.1 * reference.max(axis=2, keepdims=True)
    return core[..., None] & significant


def _indirect_mask(label: np.ndarray, depth_mm: np.ndarray, n_channels: int) -> np.ndarray:
    """(H, W, C) bool: surface pixels more than 2 px from any pixel whose centre a beam lights.

    Their light is interreflection only (on the plane: none at all).
    """
    from scipy.ndimage import binary_dilation

    far = ~binary_dilation(label >= 0, iterations=2) & np.isfinite(depth_mm)
    return np.repeat(far[..., None], n_channels, axis=2)


def _indirect_noise(a: np.ndarray, b: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(relative noise of the indirect light, its level relative to the spot cores' mean)."""
    level = float(np.mean(reference[mask]))
    return float(np.sqrt(np.mean((a - b)[mask] ** 2) / 2) / level), level


def _noise(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    diff, mean = (a - b)[mask], 0.5 * (a + b)[mask]
    rms = float(np.sqrt(np.mean(diff**2) / 2) / np.mean(mean))
    robust = float(1.4826 * np.median(np.abs(diff) / np.maximum(mean, 1e-30)) / np.sqrt(2))
    return rms, robust


def run_group(scene_name: str, camera_name: str, method: str, spp_list: tuple[int, ...], width: int,
              height: int) -> dict:
    """Render one group in this process; returns timings, noise and peak memory."""
    from slsim import backend

    backend.select_variant()
    from slsim.camera import CameraConfig
    from slio.filters import load_filter_set
    from slsim.projector import Projector
    from slsim.render import render_image
    from slsim.scene import load_scene
    from slsim.settings import RenderSettings
    from slsim.truth import pixel_truth

    scene = load_scene(REPO / "scenes" / f"{scene_name}.toml")
    camera = CameraConfig(width_px=width, height_px=height)
    filters = load_filter_set(camera_name)
    projector = Projector()
    pixels = pixel_truth(scene, camera, projector)
    label = pixels.label
    reference = render_image(scene, camera, filters, projector, RenderSettings(spp=64, seed=999))
    mask = _spot_mask(reference, label)
    indirect = _indirect_mask(label, pixels.depth_mm, filters.n_channels)
    indirect &= reference.sum(axis=2, keepdims=True) > 0  # pixels some interreflection reaches at 64 spp
    estimator, emitter = {"fibre": ("fibre", "projector"), "film": ("film", "projector"),
                          "spots": ("film", "spots")}[method]

    def render(spp: int, seed: int) -> np.ndarray:
        return render_image(scene, camera, filters, projector, RenderSettings(
            spp=spp, seed=seed, spectral_sampling=estimator, emitter=emitter))

    render(1, 0)  # compile the kernels once; the timings below are warm
    rows = []
    for spp in spp_list:
        t0 = time.perf_counter()
        a = render(spp, 1)
        seconds = time.perf_counter() - t0
        b = render(spp, 2)
        rms, robust = _noise(a, b, mask)
        bias = float(np.mean(0.5 * (a + b)[mask]) / np.mean(reference[mask]) - 1)
        row = {"spp": spp, "seconds": seconds, "noise": rms, "noise_robust": robust, "mean_vs_reference": bias}
        if indirect.any():
            row["noise_indirect"], level = _indirect_noise(a, b, reference, indirect)
            row["indirect_level"] = level / float(np.mean(reference[mask]))
        rows.append(row)
    return {"scene": scene_name, "camera": camera_name, "method": method, "width": width, "height": height,
            "rows": rows, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def _efficiency(rows: list[dict]) -> float:
    """1 / (noise^2 x seconds) at the largest spp measured (the least warm-up dominated point)."""
    r = rows[-1]
    return 1.0 / (r["noise"] ** 2 * r["seconds"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer spp values (a smoke run)")
    parser.add_argument("--width", type=int, default=1024)
    parser.add_argument("--height", type=int, default=768)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "render_noise.json")
    parser.add_argument("--group", nargs=3, metavar=("SCENE", "CAMERA", "METHOD"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    spp = QUICK_SPP if args.quick else SPP
    if args.group:
        result = run_group(*args.group, spp[args.group[2]], args.width, args.height)
        print(json.dumps(result))
        return
    groups = []
    for scene in ("plane", "sphere"):
        for camera in ("ms8", "rgb"):
            for method in ("fibre", "film", "spots"):
                print(f"... {scene} {camera} {method}", file=sys.stderr, flush=True)
                cmd = [sys.executable, __file__, "--group", scene, camera, method, "--width", str(args.width),
                       "--height", str(args.height)] + (["--quick"] if args.quick else [])
                out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
                groups.append(json.loads(out.strip().splitlines()[-1]))
    print(f"\n{'scene':7} {'cam':4} {'method':6} {'spp':>4} {'time s':>7} {'noise':>7} {'robust':>7} "
          f"{'mean err':>8} {'indirect':>9} {'RSS MB':>7}")
    for g in groups:
        for r in g["rows"]:
            indirect = f"{100 * r['noise_indirect']:8.1f}%" if "noise_indirect" in r else f"{'-':>9}"
            print(f"{g['scene']:7} {g['camera']:4} {g['method']:6} {r['spp']:4d} {r['seconds']:7.2f} "
                  f"{100 * r['noise']:6.1f}% {100 * r['noise_robust']:6.1f}% {100 * r['mean_vs_reference']:+7.1f}% "
                  f"{indirect} {g['peak_rss_mb']:7.0f}")
    summary = []
    print("\nequal-time noise ratio (baseline noise / fibre noise at the same render time):")
    for scene in ("plane", "sphere"):
        for camera in ("ms8", "rgb"):
            by = {g["method"]: g for g in groups if g["scene"] == scene and g["camera"] == camera}
            eff = {m: _efficiency(g["rows"]) for m, g in by.items()}
            ratios = {m: float(np.sqrt(eff["fibre"] / eff[m])) for m in ("film", "spots")}
            summary.append({"scene": scene, "camera": camera, "equal_time_noise_ratio": ratios})
            print(f"  {scene:7} {camera:4} vs film {ratios['film']:6.1f}x   vs spots {ratios['spots']:6.1f}x")
    result = {"benchmark": "render_noise", "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, "
              f"{__import__('os').cpu_count()} cores", "python": platform.python_version(),
              "date": time.strftime("%Y-%m-%d"), "groups": groups, "summary": summary}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(args.out)
    _plot(groups, args.out.with_suffix(".png"))
    print(f"\nwrote {args.out} and {args.out.with_suffix('.png')}")


def _plot(groups: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    styles = {"fibre": "o-", "film": "s--", "spots": "^:"}
    for ax, scene in zip(axes, ("plane", "sphere"), strict=True):
        for g in (g for g in groups if g["scene"] == scene):
            t = [r["seconds"] for r in g["rows"]]
            n = [100 * r["noise"] for r in g["rows"]]
            ax.loglog(t, n, styles[g["method"]], label=f"{g['method']} {g['camera']}")
        ax.axhline(5, color="grey", lw=0.8)
        ax.axvline(2, color="grey", lw=0.8)
        ax.set_title(f"{scene}, {groups[0]['width']}x{groups[0]['height']}")
        ax.set_xlabel("render time per frame (s, 2-core CPU)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("spot noise (relative std, %)")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
