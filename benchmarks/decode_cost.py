"""Cost of spot segmentation per frame, one CPU core: time (median of runs) and peak memory.

Frames: ``image`` of out/demo/arrays.npz when it exists (a real slsim frame, 1024 x 768 x 8, made
by ``make demo``; or another frame directory/npz given with --frame), and always two synthetic
1024 x 768 8-channel frames of 127 biweight spots of 6 px radius (slrecon.synthetic): separate
spots (like the probe's pattern) and a stress case where every spot touches its neighbours.

    .venv/bin/python benchmarks/decode_cost.py [--frame out/demo] [--runs 7]

Prints a table and writes benchmarks/results/decode_cost.json (atomically: temporary file, then
rename). Targets (issue 5): fast mode <= 50 ms, ncut <= 2 s per frame, peak memory <= 1 GB.
When the frame has truth (an slsim frame), the table also gives the spots matched to the true
visible spots (nearest within 3 px) and their centroid error. Freed memory is kept in the process
(slrecon.memory; ``--no-retain-memory``: glibc's default).
"""
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"  # one core: must be set before numpy is imported (hence the late imports)

import argparse
import json
import platform
import resource
import sys
import tempfile
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from slrecon.memory import retain_freed_memory
from slrecon.segment import SEGMENT_METHODS
from slrecon.synthetic import synthetic_frame

cv2.setNumThreads(1)
TARGET_S = {"watershed": 0.050, "ncut_components": 2.0, "ncut": 2.0}  # issue 5, per frame
TARGET_MAXRSS_MB = 1024.0


def synthetic() -> tuple[np.ndarray, np.ndarray, str]:
    f = synthetic_frame(shape=(768, 1024), n_rings=6, pitch_px=24.0, radius_px=6.0, seed=0)
    return f.image, f.centres_px, "synthetic 1024x768x8, 127 biweight spots, radius 6 px (slrecon.synthetic, seed 0)"


def touching() -> tuple[np.ndarray, np.ndarray, str]:
    """Stress case: 10.5 px pitch for 6 px spots, so every spot overlaps its neighbours and the
    normalized cut has one 2775-node graph to decompose (the other frames' spots are separate)."""
    f = synthetic_frame(shape=(768, 1024), n_rings=6, pitch_px=10.5, radius_px=6.0, jitter_px=0.5, seed=4)
    return f.image, f.centres_px, "synthetic touching 1024x768x8, 127 spots radius 6 px at 10.5 px pitch (seed 4)"


def load_frame(path: Path) -> tuple[np.ndarray, np.ndarray | None, str]:
    """(image, true (u, v) of the visible spots or None, description) of an slsim frame."""
    npz = path / "arrays.npz" if path.is_dir() else path
    with np.load(npz, allow_pickle=False) as arrays:
        image = arrays["image"]
        truth = None
        if "spot_u_px" in arrays and "spot_status" in arrays:
            visible = arrays["spot_status"] == "visible"
            truth = np.stack([arrays["spot_u_px"], arrays["spot_v_px"]], axis=1)[visible]
    h, w, c = image.shape
    try:
        shown = npz.resolve().relative_to(ROOT)
    except ValueError:
        shown = npz
    return image, truth, f"slsim frame {shown} ({w}x{h}x{c})"


def match(found: np.ndarray, truth: np.ndarray, radius_px: float = 3.0) -> tuple[int, float, float]:
    """(matched count, median error px, max error px): each true spot's nearest found centroid."""
    if len(found) == 0 or len(truth) == 0:
        return 0, float("nan"), float("nan")
    d = np.linalg.norm(truth[:, None, :] - found[None, :, :], axis=2)
    err = d.min(axis=1)
    ok = err < radius_px
    return int(ok.sum()), float(np.median(err[ok])), float(err[ok].max())


def bench_frame(image: np.ndarray, truth: np.ndarray | None, runs: int) -> list[dict]:
    rows = []
    for name, fn in SEGMENT_METHODS.items():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            seg = fn(image)  # warm-up (imports, caches)
            times = []
            for _ in range(runs):
                t0 = time.perf_counter()
                seg = fn(image)
                times.append(time.perf_counter() - t0)
        row = {"method": name, "median_s": float(np.median(times)), "min_s": float(np.min(times)),
               "runs": runs, "n_maxima": seg.n_maxima, "n_spots": seg.n_spots,
               "target_s": TARGET_S[name], "meets_target": bool(np.median(times) <= TARGET_S[name]),
               "warnings": sorted({str(w.message) for w in caught})}
        if truth is not None:
            row["truth_spots"] = len(truth)
            row["matched"], row["centroid_err_median_px"], row["centroid_err_max_px"] = match(seg.centroids_px, truth)
        rows.append(row)
    return rows


def print_table(description: str, rows: list[dict], runs: int) -> None:
    print(f"\nframe: {description}; one core, median of {runs} runs")
    print(f"{'method':<16} {'median ms':>10} {'target ms':>10} {'met':>4} {'maxima':>7} {'spots':>6}"
          f" {'matched':>8} {'err med px':>10} {'err max px':>10}")
    for r in rows:
        print(f"{r['method']:<16} {1e3 * r['median_s']:>10.1f} {1e3 * r['target_s']:>10.0f} "
              f"{'yes' if r['meets_target'] else 'NO':>4} {r['n_maxima']:>7} {r['n_spots']:>6}"
              f" {r.get('matched', '-'):>4}/{r.get('truth_spots', '-'):<3} {r.get('centroid_err_median_px', np.nan):>10.4f}"
              f" {r.get('centroid_err_max_px', np.nan):>10.4f}")
        for w in r["warnings"]:
            print(f"    warning: {w}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frame", type=Path, default=None,
                        help="slsim frame directory or arrays.npz (default: out/demo if it exists)")
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "decode_cost.json")
    parser.add_argument("--no-retain-memory", action="store_true",
                        help="glibc's default: freed memory goes back to the kernel (page faults every frame)")
    args = parser.parse_args()
    retained = False if args.no_retain_memory else retain_freed_memory()
    frames = []
    path = args.frame if args.frame is not None else ROOT / "out" / "demo"
    if args.frame is not None or (path / "arrays.npz").exists():
        frames.append(load_frame(path))
    frames += [synthetic(), touching()]
    results = []
    for image, truth, description in frames:
        rows = bench_frame(image, truth, args.runs)
        print_table(description, rows, args.runs)
        results.append({"frame": description, "image_shape": list(image.shape), "methods": rows})
    maxrss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB
    print(f"\npeak memory of the whole run (ru_maxrss): {maxrss_mb:.0f} MB (target <= {TARGET_MAXRSS_MB:.0f} MB)")
    result = {"threads": 1, "runs": args.runs, "retain_freed_memory": retained,
              "machine": {"platform": platform.platform(), "processor": platform.processor(),
                          "cpu_count": os.cpu_count(), "python": platform.python_version(),
                          "numpy": np.__version__, "opencv": cv2.__version__},
              "maxrss_mb": maxrss_mb, "target_maxrss_mb": TARGET_MAXRSS_MB,
              "meets_memory_target": maxrss_mb <= TARGET_MAXRSS_MB, "frames": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f"{args.out.name}.", suffix=".tmp", dir=args.out.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(result, f, indent=1)
        os.replace(tmp, args.out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
