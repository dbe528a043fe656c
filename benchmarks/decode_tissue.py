"""Whole-decode cost on tissue, one CPU core: every stage of ``slrecon.decode`` (pre-processing,
segmentation, colour with the halo model, identification) per 1024 x 768 frame, fast and ncut.

Frames: the heart-phantom and bowel suites' frames of one camera (default ms8), taken from the
slbench frame cache (rendered there first when missing, as ``slbench run`` would).

    .venv/bin/python benchmarks/decode_tissue.py [--camera ms8] [--cache DIR] [--runs 1]

Prints a table (median and max over each scene's frames of each frame's median over --runs; and of
each frame's fastest run, the cost without the load of a shared machine) and writes
benchmarks/results/decode_tissue.json atomically. Targets (issue 5): fast <= 50 ms, ncut <= 2 s per
frame, peak memory <= 1 GB (ru_maxrss of the run); and the two methods' agreement (issue 5: same
spots, centroids within 0.1 px for >= 99 %),
with each method's median centroid error against the ray-cast truth (visible spots within 3 px).
Scoring (the truth set, metrics) is not timed: it is the harness's work, not the decoder's.
The process's first decode of each method (its first page faults and one-time tables) is timed
apart (``first_decode_s``) and left out of the figures, as a stream decoder pays it once.
Freed memory is kept in the process (slrecon.memory, as a stream decoder would run; the JSON says
so); ``--no-retain-memory`` measures glibc's default, where each frame page-faults its arrays again.
A machine speed probe (``machine_probe_ms``) is taken before and after: on a shared host compare
runs only next to their probes, or interleave the versions being compared.
"""
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"  # one core: must be set before numpy is imported (hence the late imports)

import argparse
import json
import platform
import resource
import sys
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from slbench.cli import DEFAULT_CACHE
from slbench.run import cache_name, frame_spec_of, render_frame
from slbench.suite import load_suite
from slrecon.calibrate import truth_calibration
from slrecon.decode import decode_image
from slio.filters import filter_set_from_record
from slrecon.inputs import read_frame
from slrecon.memory import retain_freed_memory
from slrecon.reference import ReferencePattern
from slio.atomic import write_file_atomic

cv2.setNumThreads(1)
TARGET_S = {"fast": 0.050, "ncut": 2.0}
TARGET_MAXRSS_MB = 1024.0
STAGES = ("preprocess", "segment", "colour", "identify", "total")
SUITES = ("heart_phantom", "bowel")


def suite_frames(name: str, camera: str, cache: Path) -> list[Path]:
    """The suite's frame directories for ``camera`` (rendered into the cache when missing)."""
    suite = load_suite(ROOT / "benchmarks" / "suites" / f"{name}.toml")
    out = []
    for scene in suite.scenes:
        for pose in scene.poses:
            spec = frame_spec_of(suite, scene, pose, camera, suite.seeds[0])
            path = cache / cache_name(scene.name, pose.name, camera, suite.seeds[0], spec)
            if not (path / "frame.json").is_file():
                print(f"rendering {path.name} ...", flush=True)
                render_frame(spec, path)
            out.append(path)
    return out


def time_frame(path: Path, method: str, runs: int) -> dict:
    """Median over ``runs`` of each stage's seconds (decode_image's own timings, as decode_frame calls it),
    the spot count and the centroids (N, 2) px."""
    fd = read_frame(path)
    filters = filter_set_from_record(fd.record.get("filter_set"))
    reference = ReferencePattern.from_calibration(truth_calibration(path), filters)
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(runs):
            res = decode_image(fd.image, reference, channel_scale=fd.channel_scale, method=method, filters=filters)
            rows.append(res.timings_s)
    return {stage: float(np.median([r[stage] for r in rows])) for stage in STAGES} | \
        {"total_best": float(min(r["total"] for r in rows)), "n_spots": res.n_spots, "centroids_px": res.centroids_px}


def agreement(path: Path, fast_px: np.ndarray, ncut_px: np.ndarray) -> dict:
    """Fast vs ncut centroids (fraction of max(N_fast, N_ncut) within 0.1 px of the other method's
    nearest) and each method's median distance to the nearest true visible spot (within 3 px)."""
    from scipy.spatial import cKDTree

    spots = read_frame(path).truth["spots"]
    visible = np.asarray(spots["status"]) == "visible"
    truth = np.stack([spots["u_px"], spots["v_px"]], axis=1).astype(np.float64)[visible]
    d, _ = cKDTree(ncut_px).query(fast_px)
    out = {"within_0p1px": float((d <= 0.1).sum() / max(len(fast_px), len(ncut_px)))}
    for name, uv in (("fast", fast_px), ("ncut", ncut_px)):
        e, _ = cKDTree(uv).query(truth)
        out[f"{name}_truth_err_median_px"] = float(np.median(e[e < 3.0]))
    return out


def machine_probe_ms(repeats: int = 20) -> float:
    """The machine's speed now: the fastest of ``repeats`` channel sums of a 1024 x 768 x 8 float32
    frame by one BLAS matrix-vector product (the decoder's own channel sum is compiled now; the probe
    stays this fixed operation so that probes of all runs compare), ms. On a shared host the decode
    times move with it (here 2.0 ms quiet, up to ~5 ms loaded); the JSON keeps it before and after
    the run."""
    frame = np.random.default_rng(0).random((768, 1024, 8), dtype=np.float32).reshape(-1, 8)
    ones = np.ones(8, dtype=np.float32)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        (frame @ ones).astype(np.float64)
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--camera", default="ms8")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "decode_tissue.json")
    parser.add_argument("--no-retain-memory", action="store_true",
                        help="glibc's default: freed memory goes back to the kernel (page faults every frame)")
    args = parser.parse_args()
    retained = False if args.no_retain_memory else retain_freed_memory()
    probe_before = machine_probe_ms()
    # A stream decoder's first frame pays the process's first page faults (its arrays' memory, kept
    # for the frames after it: slrecon.memory) and one-time tables; timed apart, not in the figures
    first = suite_frames(SUITES[0], args.camera, args.cache)[0]
    cold_s = {method: time_frame(first, method, 1)["total"] for method in ("fast", "ncut")}
    print(f"first decodes in this process (not in the figures): fast {1e3 * cold_s['fast']:.0f} ms, "
          f"ncut {1e3 * cold_s['ncut']:.0f} ms")
    results = {"threads": 1, "runs": args.runs, "camera": args.camera, "targets_s": TARGET_S,
               "retain_freed_memory": retained, "first_decode_s": cold_s,
               "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                           "python": platform.python_version(), "numpy": np.__version__, "opencv": cv2.__version__},
               "suites": {}}
    print(f"freed memory {'kept in the process' if retained else 'returned to the kernel (glibc default)'}")
    print(f"{'suite':<14} {'method':<6} {'frames':>6} " + " ".join(f"{s + ' med/max ms':>22}" for s in STAGES))
    for name in SUITES:
        frames = suite_frames(name, args.camera, args.cache)
        results["suites"][name] = {}
        centroids = {}
        for method in ("fast", "ncut"):
            per_frame = [{"frame": p.name, **time_frame(p, method, args.runs)} for p in frames]
            centroids[method] = [f.pop("centroids_px") for f in per_frame]
            summary = {s: {"median": float(np.median([f[s] for f in per_frame])),
                           "max": float(np.max([f[s] for f in per_frame]))} for s in STAGES}
            # the fastest of each frame's runs: the cost without the load of this shared machine
            summary["total_best"] = {"median": float(np.median([f["total_best"] for f in per_frame])),
                                     "max": float(np.max([f["total_best"] for f in per_frame]))}
            summary["meets_target"] = bool(summary["total"]["median"] <= TARGET_S[method])
            results["suites"][name][method] = {"frames": per_frame, "summary": summary}
            print(f"{name:<14} {method:<6} {len(frames):>6} " + " ".join(
                f"{1e3 * summary[s]['median']:>10.0f} / {1e3 * summary[s]['max']:<9.0f}" for s in STAGES) +
                f"  (best of runs {1e3 * summary['total_best']['median']:.0f} / "
                f"{1e3 * summary['total_best']['max']:.0f})", flush=True)
        agree = [agreement(p, f, c) for p, f, c in zip(frames, centroids["fast"], centroids["ncut"], strict=True)]
        results["suites"][name]["agreement"] = agree
        print(f"{name:<14} fast vs ncut: centroids within 0.1 px for "
              f"{100 * np.mean([a['within_0p1px'] for a in agree]):.1f} % (mean over frames); median error to the "
              f"truth fast {np.median([a['fast_truth_err_median_px'] for a in agree]):.2f} px, ncut "
              f"{np.median([a['ncut_truth_err_median_px'] for a in agree]):.2f} px", flush=True)
    results["maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB
    results["machine_probe_ms"] = {"before": probe_before, "after": machine_probe_ms()}
    results["target_maxrss_mb"] = TARGET_MAXRSS_MB
    write_file_atomic(args.out, json.dumps(results, indent=1) + "\n")
    print(f"targets: fast <= {1e3 * TARGET_S['fast']:.0f} ms, ncut <= {TARGET_S['ncut']:.0f} s (total, median)")
    print(f"machine speed probe (one-core channel sum of a frame, fastest of 20): "
          f"{results['machine_probe_ms']['before']:.2f} ms before, {results['machine_probe_ms']['after']:.2f} ms after")
    print(f"peak memory of the whole run (ru_maxrss, frames loaded one at a time): {results['maxrss_mb']:.0f} MB "
          f"(target <= {TARGET_MAXRSS_MB:.0f} MB)")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
