"""Decoding quality with the paper's metrics (Section 3.1): detection and identification
sensitivity/precision, RGB vs 8-band camera, normalized cut vs the fast watershed, on rendered frames.

Frames: scenes/plane.toml and scenes/sphere.toml, 1024 x 768, with the icx204_endoscope sensor
(EMVA 1288 noise, RGGB Bayer for RGB, filter-wheel sequential capture for 8 bands), rendered with
``slsim render`` (--spp 8) for each --seed into --frames (kept there and reused on a second run).
Each frame is decoded by ``slrecon.decode.decode_frame`` (its ``image_dn``, its recorded filter set
and calibration) and scored against its truth (slrecon.metrics: matching rule and truth set are in
that module's docstring). Counts are pooled over the seeds (T_dc summed, then divided), and the
per-frame range is given too. Decode time: median over --runs of pre-processing + segmentation +
colour + identification (no file I/O, no figure).

    .venv/bin/python benchmarks/decode_metrics.py [--frames out/bench_frames] [--seeds 0 1 2] [--runs 3]

Prints a table and writes benchmarks/results/decode_metrics.json atomically (temporary file, then
rename). Targets (issue 5): detection Sen >= 95 % and Pre >= 98 %; identification Pre >= 99 % and
Sen >= 90 % for the 8-band camera (the paper's phantom, 8-band: identification Pre ~96.7 %, Sen ~68.7 %).
A third, harder scene ("bumps", three small spheres before a tilted plane; its TOML is written into
--frames) is reported beside them and is not part of the targets (--no-stress skips it).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from slrecon.decode import decode_frame  # noqa: E402
from slrecon.inputs import read_frame  # noqa: E402

SCENES = {"plane": ROOT / "scenes" / "plane.toml", "sphere": ROOT / "scenes" / "sphere.toml"}
#: A harder scene, not part of the targets (written into --frames): three small spheres (r 7-12 mm)
#: before a tilted backdrop, so beams are cut by occluding edges (split spots) and neighbourhoods
#: are torn apart along the epipolar lines.
STRESS_SCENE = """name = "bumps"
description = "Three small spheres before a tilted plane (decode_metrics stress scene)"
[[shape]]
type = "plane"
name = "back"
center_mm = [0.0, 0.0, 115.0]
normal = [0.2, -0.1, -1.0]
size_mm = [300.0, 300.0]
albedo = 0.6
[[shape]]
type = "sphere"
name = "s1"
center_mm = [20.0, -8.0, 100.0]
radius_mm = 9.0
albedo = 0.7
[[shape]]
type = "sphere"
name = "s2"
center_mm = [32.0, 10.0, 95.0]
radius_mm = 12.0
albedo = 0.7
[[shape]]
type = "sphere"
name = "s3"
center_mm = [40.0, -14.0, 105.0]
radius_mm = 7.0
albedo = 0.7
"""
CAMERAS = ("rgb", "ms8")
METHODS = ("ncut", "fast")
TARGETS = {"sen_d": 0.95, "pre_d": 0.98, "sen_i": 0.90, "pre_i": 0.99}  # identification targets: 8-band
PAPER = {"phantom_ms8": {"pre_i": 0.967, "sen_i": 0.687}}


def render(scene: str, camera: str, seed: int, frames: Path, spp: int) -> Path:
    out = frames / f"{scene}_{camera}_s{seed}"
    if (out / "frame.json").is_file():
        return out
    cmd = [sys.executable, "-m", "slsim.cli", "render", str(SCENES[scene]), "--camera", camera,
           "--sensor", "icx204_endoscope", "--spp", str(spp), "--seed", str(seed), "--out", str(out)]
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=Path, default=ROOT / "out" / "bench_frames")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--spp", type=int, default=8)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "decode_metrics.json")
    ap.add_argument("--no-stress", action="store_true", help="skip the harder 'bumps' scene (not in the targets)")
    args = ap.parse_args(argv)
    args.frames.mkdir(parents=True, exist_ok=True)
    if not args.no_stress:
        stress = args.frames / "bumps.toml"
        if not stress.is_file() or stress.read_text() != STRESS_SCENE:
            stress.write_text(STRESS_SCENE)
        SCENES["bumps"] = stress
    rows = []
    for scene in SCENES:
        for camera in CAMERAS:
            paths = [render(scene, camera, s, args.frames, args.spp) for s in args.seeds]
            datas = [read_frame(p) for p in paths]
            for method in METHODS:
                per_frame, times = [], []
                counts = np.zeros(6, dtype=np.int64)
                for seed, fd in zip(args.seeds, datas):
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        runs = [decode_frame(fd, method=method) for _ in range(args.runs)]
                    res = runs[0]
                    m = res.metrics
                    t = float(np.median([r.timings_s["total"] for r in runs]))
                    times.append(t)
                    counts += [m.T_da, m.T_dm, m.T_dc, m.T_ia, m.T_im, m.T_ic]
                    per_frame.append({"seed": seed, **m.to_dict(), "decode_s": t,
                                      "n_seeds": int(np.sum(res.identification.stage == 1)),
                                      "n_propagated": int(np.sum(res.identification.stage == 2)),
                                      "timings_s": res.timings_s})
                T_da, T_dm, T_dc, T_ia, T_im, T_ic = (int(c) for c in counts)
                pooled = {"sen_d": T_dc / T_dm, "pre_d": T_dc / T_da, "sen_i": T_ic / T_im, "pre_i": T_ic / T_ia}
                meets = {k: pooled[k] >= TARGETS[k] for k in ("sen_d", "pre_d")}
                if camera == "ms8":
                    meets.update({k: pooled[k] >= TARGETS[k] for k in ("sen_i", "pre_i")})
                if scene == "bumps":
                    meets = {}  # stress scene: reported, not a target
                row = {"scene": scene, "camera": camera, "method": method, "frames": len(per_frame),
                       "counts": {"T_da": T_da, "T_dm": T_dm, "T_dc": T_dc, "T_ia": T_ia, "T_im": T_im, "T_ic": T_ic},
                       **pooled,
                       "min_per_frame": {k: min(f[k] for f in per_frame) for k in pooled},
                       "decode_s_median": float(np.median(times)), "decode_s_max": float(np.max(times)),
                       "meets_targets": meets, "per_frame": per_frame}
                rows.append(row)
                print(f"{scene:6s} {camera:3s} {method:4s}  Sen_d {100 * pooled['sen_d']:5.1f}  Pre_d "
                      f"{100 * pooled['pre_d']:5.1f}  Sen_i {100 * pooled['sen_i']:5.1f}  Pre_i "
                      f"{100 * pooled['pre_i']:5.1f}  {np.median(times):.2f} s", flush=True)
    lines = ["| scene | camera | method | frames | det. Sen | det. Pre | id. Sen | id. Pre | decode (s) |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['camera']} | {r['method']} | {r['frames']} | {100 * r['sen_d']:.1f} % | "
                     f"{100 * r['pre_d']:.1f} % | {100 * r['sen_i']:.1f} % | {100 * r['pre_i']:.1f} % | "
                     f"{r['decode_s_median']:.2f} |")
    print()
    print("\n".join(lines))
    result = {"description": "slrecon decode metrics (paper Section 3.1) on rendered frames, icx204_endoscope sensor",
              "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                          "python": platform.python_version(), "numpy": np.__version__},
              "settings": {"seeds": args.seeds, "runs": args.runs, "spp": args.spp, "size": [1024, 768],
                           "sensor": "icx204_endoscope",
                          "scenes": {k: (str(v.relative_to(ROOT)) if v.is_relative_to(ROOT) else str(v))
                                     for k, v in SCENES.items()},
                          "stress_scene_toml": None if args.no_stress else STRESS_SCENE},
              "targets": {"detection": {"sen_d": TARGETS["sen_d"], "pre_d": TARGETS["pre_d"]},
                          "identification_ms8": {"sen_i": TARGETS["sen_i"], "pre_i": TARGETS["pre_i"]}},
              "paper": PAPER, "rows": rows, "table_markdown": "\n".join(lines),
              "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{args.out.name}.", dir=args.out.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(result, f, indent=1)
    os.chmod(tmp, 0o644)
    os.replace(tmp, args.out)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
