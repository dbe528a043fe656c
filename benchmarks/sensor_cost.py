"""Cost of the sensor model on a full 1024 x 768 x 8 frame: the whole stage, expose, electron_rate, auto_exposure.

The figure of issue 4 (<= 50 ms) is the "stage sl" row: what slsim.pipeline does for one filter-wheel
stack, electron_rate, auto_exposure per band, then one expose with the per-band exposures.
Frames (photo-electron rates, e-/s, float32):
  sl     127 smooth spots (sigma 4 px, each in two neighbouring bands) on a dark background,
         auto-exposed as the pipeline does: the typical SL frame (~97 % of the pixels under 0.01 e-,
         where expose draws only the pixels that got electrons)
  dark   no light at the 33 ms frame time: dark current only (Poisson, means ~0.8 e-)
  dim    uniform 10 e- per pixel: the Poisson sampler's costly range
  flat   uniform half full well: the Gaussian regime
Each row: median (and min) wall time of --runs timed calls after one warm-up call, and the median
CPU time of the process (all threads: less sensitive to other jobs on the machine than wall time);
fixed patterns are cached per sensor, so their one-off cost is its own row. expose runs on
sensor.THREADS threads; "expose sl, 1 thread" and the reference row (one pass of uniform random
numbers over the frame) show the machine's own speed, which on a shared virtual machine varies by
up to 2x, and by more under load: the load average before and after is recorded.

    .venv/bin/python benchmarks/sensor_cost.py [--runs 15] [--out benchmarks/results/sensor_cost.json]
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from slsim import sensor
from slsim.camera import CameraConfig
from slio.atomic import write_file_atomic

REPO = Path(__file__).resolve().parents[1]
SHAPE = (768, 1024, 8)
TARGET_MS = 50.0  # issue 4: <= 50 ms per 8-band frame


def sl_frame(rng: np.random.Generator) -> np.ndarray:
    """(H, W, C) e-/s: 127 Gaussian spots of peak 1e9 e-/s in random places, two bands each."""
    h, w, c = SHAPE
    rate = np.zeros(SHAPE, dtype=np.float32)
    y, x = np.mgrid[-12:13, -12:13]
    spot = np.exp(-(x ** 2 + y ** 2) / (2 * 4.0 ** 2)).astype(np.float32) * 1e9
    for _ in range(127):
        v, u, band = rng.integers(12, h - 12), rng.integers(12, w - 12), rng.integers(0, c - 1)
        share = rng.random()
        rate[v - 12:v + 13, u - 12:u + 13, band] += share * spot
        rate[v - 12:v + 13, u - 12:u + 13, band + 1] += (1 - share) * spot
    return rate


def timed(fn, runs: int) -> dict:
    """Wall (median, min) and process CPU (median) time of ``runs`` calls of fn after a warm-up, ms."""
    fn()
    wall, cpu = [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"median_ms": 1e3 * float(np.median(wall)), "min_ms": 1e3 * min(wall),
            "cpu_median_ms": 1e3 * float(np.median(cpu)), "runs": runs}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=15)
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "sensor_cost.json")
    args = parser.parse_args()
    cfg = sensor.SensorConfig()
    camera = CameraConfig()
    sl = sl_frame(np.random.default_rng(0))
    t_sl = sensor.auto_exposure(sl, cfg)
    frames = {"sl": (sl, t_sl), "dark": (np.zeros(SHAPE, np.float32), cfg.exposure_max_s),
              "dim": (np.full(SHAPE, 10 / cfg.exposure_max_s, np.float32), cfg.exposure_max_s),
              "flat": (np.full(SHAPE, 0.5 * cfg.full_well_e / cfg.exposure_max_s, np.float32), cfg.exposure_max_s)}
    load_before = os.getloadavg()
    rows = []
    seeds = itertools.count(1)  # a fresh seed per call, as a sequence of frames would have
    for name, (rate, t) in frames.items():
        rows.append({"name": f"expose {name}", "exposure_s": t,
                     **timed(lambda rate=rate, t=t: sensor.expose(rate, cfg, t, seed=next(seeds)), args.runs)})
    threads, sensor.THREADS = sensor.THREADS, 1
    rows.append({"name": "expose sl, 1 thread", **timed(lambda: sensor.expose(sl, cfg, t_sl, seed=0), args.runs)})
    sensor.THREADS = threads
    reference = np.empty(SHAPE, np.float32)
    rng = np.random.default_rng(0)
    rows.append({"name": "reference: Generator.random, float32, 1 thread",
                 **timed(lambda: rng.random(dtype=np.float32, out=reference), args.runs)})
    rows.append({"name": "fixed_patterns (once per sensor)",
                 **timed(lambda: sensor.fixed_patterns.__wrapped__(cfg, SHAPE[:2]), max(3, args.runs // 5))})
    rows.append({"name": "auto_exposure", **timed(lambda: sensor.auto_exposure(sl, cfg), args.runs)})
    rows.append({"name": "camera.relative_illumination", **timed(camera.relative_illumination, args.runs)})
    rows.append({"name": "electron_rate (incl. relative_illumination)",
                 **timed(lambda: sensor.electron_rate(sl, camera, cfg), args.runs)})

    radiance = sl / sensor.electron_rate(np.ones_like(sl), camera, cfg)  # the render whose rates are `sl`

    def stage() -> None:  # what slsim.pipeline does for one filter-wheel stack: AE per band, one expose
        rate = sensor.electron_rate(radiance, camera, cfg)
        sensor.expose(rate, cfg, sensor.auto_exposure(rate, cfg, per_channel=True), seed=0)

    rows.append({"name": "stage sl: electron_rate + auto_exposure per band + expose", **timed(stage, args.runs)})
    rows[-1]["meets_target"] = rows[-1]["median_ms"] <= TARGET_MS
    load_after = os.getloadavg()

    print(f"\n{'step, 1024 x 768 x 8':58} {'median ms':>10} {'min ms':>8} {'cpu ms':>8}  target {TARGET_MS:.0f} ms")
    for r in rows:
        verdict = {True: "met", False: "NOT met"}.get(r.get("meets_target"), "")
        print(f"{r['name']:58} {r['median_ms']:10.1f} {r['min_ms']:8.1f} {r['cpu_median_ms']:8.1f}  {verdict}")
    print(f"\n{sensor.THREADS} threads; load average before {load_before[0]:.2f}, after {load_after[0]:.2f}")
    result = {"benchmark": "sensor_cost", "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, "
              f"{os.cpu_count()} cores", "python": platform.python_version(), "numpy": np.__version__,
              "date": time.strftime("%Y-%m-%d"), "threads": sensor.THREADS, "load_average_before": load_before[0],
              "load_average_after": load_after[0], "frame": list(SHAPE), "target_ms": TARGET_MS, "rows": rows}
    write_file_atomic(args.out, json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
