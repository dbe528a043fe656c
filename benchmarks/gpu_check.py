"""The renderer on a GPU (cuda_ad_spectral) against the CPU (llvm_ad_spectral): the same images, and how fast.

Renders the heart phantom (1024 x 768, 8 bands, noise-free radiance) with its tissue in
``diffusion`` mode (4 spp) and in ``volumetric`` mode (the physical reference, 2 spp), once per
variant, each in a fresh process (one Mitsuba variant per process), and compares each GPU image
with the CPU one:

* diffusion: the estimator's random streams differ between the devices, so the images agree only
  to the Monte Carlo noise: the summed radiance of each band within 1 % (the frame's spot noise is
  ~1 % per pixel at 4 spp and the sum covers ~30 000 lit pixels), and the spot cores' mean
  relative difference below 5 %;
* volumetric: ~450 % noise per pixel at 2 spp (docs/simulation.md): the band sums within 10 %.

Wall time per render (the process's first render includes the kernels' compilation: each variant
renders twice and the second is timed). Needs a CUDA GPU for the cuda half; ``--variants
llvm_ad_spectral`` runs the CPU half alone (to check the script where no GPU is lent).

    .venv/bin/python benchmarks/gpu_check.py [--variants llvm_ad_spectral cuda_ad_spectral]
        [--out benchmarks/results/gpu_check.json]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MODES = {"diffusion": 4, "volumetric": 2}  # subsurface mode -> spp
#: run in a fresh process: SCENE MODE SPP VARIANT OUT.npy; prints the second render's wall seconds
DRIVER = r"""
import sys, time
import numpy as np
from slsim import backend
mode, spp, variant, out = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
backend.select_variant(variant)
from slio.filters import load_filter_set
from slsim.camera import CameraConfig
from slsim.projector import Projector
from slsim.render import render_image
from slsim.scene import load_scene_table, scene_from_dict
from slsim.settings import RenderSettings
table = load_scene_table("scenes/heart_phantom.toml")
table["shape"][0]["material"] = {**table["shape"][0]["material"], "subsurface": mode}
scene = scene_from_dict(table)
args = (scene, CameraConfig(), load_filter_set("ms8"), Projector(), RenderSettings(spp=spp, seed=5))
render_image(*args)
t0 = time.perf_counter()
image = render_image(*args)
print(time.perf_counter() - t0)
np.save(out, image)
"""


def render(mode: str, variant: str, work: Path) -> tuple[np.ndarray, float]:
    out = work / f"{mode}-{variant}.npy"
    done = subprocess.run([sys.executable, "-c", DRIVER, mode, str(MODES[mode]), variant, str(out)], cwd=REPO,
                          capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"{mode} on {variant}: exit {done.returncode}\n{done.stderr}")
    return np.load(out), float(done.stdout.strip().splitlines()[-1])


def compare(cpu: np.ndarray, gpu: np.ndarray) -> dict:
    """Band sums' relative differences and the spot cores' mean relative difference (GPU vs CPU)."""
    sums = gpu.sum(axis=(0, 1)) / np.maximum(cpu.sum(axis=(0, 1)), 1e-30) - 1.0
    total = cpu.sum(axis=2)
    core = total > 0.3 * np.percentile(total[total > 0], 99) if (total > 0).any() else np.zeros_like(total, bool)
    relative = np.abs(gpu.sum(axis=2)[core] - total[core]) / total[core]
    return {"band_sum_rel_diff": sums.tolist(), "max_band_sum_rel_diff": float(np.max(np.abs(sums))),
            "core_pixels": int(core.sum()), "core_mean_rel_diff": float(relative.mean()) if len(relative) else None}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", nargs="+", default=["llvm_ad_spectral", "cuda_ad_spectral"])
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "gpu_check.json")
    args = parser.parse_args(argv)
    limits = {"diffusion": (0.01, 0.05), "volumetric": (0.10, None)}
    result, ok = {"variants": args.variants, "modes": {}}, True
    with tempfile.TemporaryDirectory() as tmp:
        for mode in MODES:
            images = {}
            entry = result["modes"].setdefault(mode, {"spp": MODES[mode], "seconds": {}})
            for variant in args.variants:
                print(f"{mode} on {variant} ...", file=sys.stderr, flush=True)
                images[variant], entry["seconds"][variant] = render(mode, variant, Path(tmp))
            if len(images) == 2:
                cpu, gpu = images.values()
                entry["comparison"] = compare(cpu, gpu)
                sums_limit, core_limit = limits[mode]
                entry["agrees"] = (entry["comparison"]["max_band_sum_rel_diff"] <= sums_limit and
                                   (core_limit is None or entry["comparison"]["core_mean_rel_diff"] <= core_limit))
                ok &= entry["agrees"]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print("| mode | spp | " + " | ".join(f"{v} s" for v in args.variants) + " | band sums | cores | agrees |")
    print("|---|---:|" + "---:|" * len(args.variants) + "---:|---:|---|")
    for mode, entry in result["modes"].items():
        c = entry.get("comparison", {})
        print(f"| {mode} | {entry['spp']} | " + " | ".join(f"{entry['seconds'][v]:.2f}" for v in args.variants)
              + f" | {c.get('max_band_sum_rel_diff', float('nan')):.2%} | "
              f"{c.get('core_mean_rel_diff') if c.get('core_mean_rel_diff') is not None else float('nan'):.2%} | "
              f"{entry.get('agrees', '-')} |")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
