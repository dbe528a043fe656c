"""Dataset throughput: frames per hour of ``run_sweep`` per configuration and worker count, memory per worker.

Configurations (icx204 endoscope sensor, auto-exposure, 4 spp, varied distance and probe roll):
  1024x768 ms8         white plane at 90-115 mm, the 8-band filter wheel (8 exposures)
  1024x768 rgb         the same with the Bayer RGB camera
  1024x768 ms8 heart   scenes/heart_phantom.toml: silicone heart phantom, diffusion subsurface tissue
  64x48 small    sweeps/example_small.toml (plane/sphere, rgb/ms8, varied pose, damaged fibres),
                 its 100 frames, 2 spp
Each runs with 1 worker x 1 render thread (the per-core figure), 1 worker x 2 threads and
2 workers x 1 thread, each a fresh local process pool writing a fresh Zarr store; with repeats
(interleaved) the best of them is reported, all of them kept in the JSON. Throughput is
measured at steady state: from the completion of frame #workers (every worker has started and
compiled its kernels) to the last completion; the wall time includes the pool start. Scaling
efficiency = throughput(2 workers) / (2 x throughput(1 worker x 1 thread)). On a shared machine
wall-clock throughput follows the other jobs' load, so the CPU seconds each frame costs its
worker process (all threads, render + truth + sensor + checksums + write; each worker's first
frame excluded) are measured too: frames per hour per core = 3600 / CPU s per frame with 2
workers, and CPU efficiency = CPU s per frame (1 worker) / CPU s per frame (2 workers) is the
parallel overhead alone. Peak memory is the largest resident set of any worker process
(ru_maxrss, recorded in each frame's ``run``).

    .venv/bin/python benchmarks/dataset_throughput.py [--big-frames 6] [--repeats 1] [--small-repeats 3]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

from slsim.dataset import run_sweep
from slio.atomic import write_file_atomic
from slsim.sweep import load_sweep, sweep_from_dict

REPO = Path(__file__).resolve().parents[1]
RUNS = ((1, 1), (1, 2), (2, 1))  # (workers, render threads per worker)


def full_size_sweep(scene: str, filters: str, frames: int) -> dict:
    return {"name": f"bench-1024x768-{scene}-{filters}", "seed": 11, "frames": frames,
            "scene": [{"file": f"scenes/{scene}.toml"}],
            "camera": {"filters": filters, "sensor": "icx204_endoscope", "width_px": 1024, "height_px": 768},
            "render": {"spp": 4},
            "parameter": [{"path": "scene.shape[0].center_mm[2]", "uniform": [100.0, 115.0]},
                          {"path": "scene.rig.projector_roll_deg", "uniform": [-180.0, 180.0]}]}


def measure(sweep, workers: int, threads: int, scratch: Path) -> dict:
    store = scratch / f"{sweep.name}-{workers}x{threads}"
    finished_s: list[float] = []
    load_before = os.getloadavg()[0]
    started = time.perf_counter()
    summary = run_sweep(sweep, store, workers=workers, threads_per_worker=threads, force=True,
                        progress=lambda fraction, message: finished_s.append(time.perf_counter() - started))
    wall_s = time.perf_counter() - started
    assert summary.complete == sweep.frames, summary
    runs = sorted((json.loads((p / "zarr.json").read_text())["attributes"]["run"]
                   for p in (store / "frames").iterdir() if p.is_dir()), key=lambda run: run["started_unix_s"])
    peak_by_pid: dict[int, float] = {}
    warm = []  # frames after each worker's first (which imports the renderer and compiles its kernels)
    for run in runs:
        if run["pid"] in peak_by_pid:
            warm.append(run)
        peak_by_pid[run["pid"]] = max(peak_by_pid.get(run["pid"], 0.0), run["peak_rss_mb"])
    cpu_s = sum(run["cpu_seconds"] for run in warm) / len(warm)
    steady = finished_s[workers - 1:]
    steady_fph = 3600 * (len(steady) - 1) / (steady[-1] - steady[0])
    size_mb = sum(f.stat().st_size for f in (store / "frames").rglob("*") if f.is_file()) / 1e6
    shutil.rmtree(store)
    return {"sweep": sweep.name, "frames": sweep.frames, "workers": workers, "threads_per_worker": threads,
            "wall_s": wall_s, "wall_frames_per_hour": 3600 * sweep.frames / wall_s,
            "steady_frames_per_hour": steady_fph, "first_frame_s": finished_s[0],
            "cpu_s_per_frame": cpu_s, "cpu_frames_per_hour_per_core": 3600 / cpu_s,
            "render_s_per_frame": sum(run["render_seconds"] for run in warm) / len(warm),
            "write_s_per_frame": sum(run["seconds"] - run["render_seconds"] for run in warm) / len(warm),
            "peak_rss_mb_per_worker": max(peak_by_pid.values()), "worker_processes": len(peak_by_pid),
            "store_mb_per_frame": size_mb / sweep.frames, "load_avg_1min_before": load_before,
            "load_avg_1min_after": os.getloadavg()[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--big-frames", type=int, default=6, help="frames per 1024x768 run (default 6)")
    parser.add_argument("--repeats", type=int, default=1, help="repeats of each 1024x768 run (default 1)")
    parser.add_argument("--small-repeats", type=int, default=3, help="repeats of each small-sweep run (default 3)")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "dataset_throughput.json")
    args = parser.parse_args()
    configs = {name: (sweep_from_dict(full_size_sweep(scene, filters, args.big_frames), source="benchmark",
                                      base_dir=REPO), args.repeats)
               for name, scene, filters in (("1024x768 ms8", "plane", "ms8"), ("1024x768 rgb", "plane", "rgb"),
                                            ("1024x768 ms8 heart", "heart_phantom", "ms8"))}
    configs["64x48 small (100 frames)"] = (load_sweep(REPO / "sweeps" / "example_small.toml"), args.small_repeats)
    rows, scaling = [], {}
    with tempfile.TemporaryDirectory(prefix="slsim-dataset-bench-") as tmp:
        for config, (sweep, repeats) in configs.items():
            samples: dict[tuple[int, int], list[dict]] = {run: [] for run in RUNS}
            for _ in range(repeats):  # interleaved, so a burst of load on the shared machine hits every run
                for workers, threads in RUNS:
                    row = {"configuration": config, **measure(sweep, workers, threads, Path(tmp))}
                    samples[workers, threads].append(row)
                    print(f"{config:<26} {workers} x {threads}: {row['steady_frames_per_hour']:8.0f} frames/h "
                          f"steady, {row['wall_s']:6.1f} s wall, {row['cpu_s_per_frame']:6.2f} CPU s/frame, "
                          f"{row['peak_rss_mb_per_worker']:5.0f} MB/worker, load {row['load_avg_1min_before']:.1f}",
                          flush=True)
            best = {}
            for run, found in samples.items():  # best of the repeats: the least disturbed by other jobs
                best[run] = {**max(found, key=lambda r: r["steady_frames_per_hour"]),
                             "steady_frames_per_hour_samples": [r["steady_frames_per_hour"] for r in found]}
                rows.append(best[run])
            one, threaded, two = (best[run]["steady_frames_per_hour"] for run in RUNS)
            cpu_one, cpu_two = (min(r["cpu_s_per_frame"] for r in samples[run]) for run in (RUNS[0], RUNS[2]))
            scaling[config] = {"efficiency_2_workers": two / (2 * one),
                               "speedup_2_workers_over_1_worker_2_threads": two / threaded,
                               "cpu_efficiency_2_workers": cpu_one / cpu_two,
                               "cpu_s_per_frame_2_workers": cpu_two,
                               "frames_per_hour_per_core": 3600 / cpu_two,
                               "peak_rss_mb_per_worker": max(r["peak_rss_mb_per_worker"] for r in best.values())}
    print()
    print("| configuration | workers x threads | frames/h (steady) | frames/h (wall) | wall (s) | CPU s/frame "
          "| MB/worker | MB/frame |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['configuration']} | {r['workers']} x {r['threads_per_worker']} "
              f"| {r['steady_frames_per_hour']:.0f} | {r['wall_frames_per_hour']:.0f} | {r['wall_s']:.1f} "
              f"| {r['cpu_s_per_frame']:.2f} | {r['peak_rss_mb_per_worker']:.0f} | {r['store_mb_per_frame']:.2f} |")
    print()
    for config, s in scaling.items():
        print(f"{config}: scaling efficiency {100 * s['efficiency_2_workers']:.0f} % (wall), "
              f"{100 * s['cpu_efficiency_2_workers']:.0f} % (CPU per frame), "
              f"{s['frames_per_hour_per_core']:.0f} frames/h per core, {s['peak_rss_mb_per_worker']:.0f} MB per worker")
    result = {"machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                          "python": platform.python_version()},
              "command": f"python benchmarks/dataset_throughput.py --big-frames {args.big_frames} "
                         f"--repeats {args.repeats} --small-repeats {args.small_repeats}",
              "rows": rows, "scaling": scaling}
    write_file_atomic(args.out, json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
