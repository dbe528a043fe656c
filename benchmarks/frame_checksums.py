"""Checksums of reference frames rendered from the command line: the check that a change which should
not alter the output (a refactor, a faster path) leaves every frame bit for bit as it was.

Renders, each in a fresh process as a user would:

* ``demo``: ``make demo``'s frame (``slsim render scenes/plane.toml --camera ms8 --spp 16 --seed 1``);
* ``heart``: ``slsim render scenes/heart_phantom.toml --camera ms8 --sensor icx204_endoscope --spp 4``;
* the CI suite's frames (``slbench run benchmarks/suites/ci.toml``), named scene/pose/camera/seed,
  with the suite's scores.

and records per frame the sha256 of every array in ``arrays.npz`` (dtype, shape and bytes: the
archive's own bytes hold zip timestamps and the codec's choices), of ``frame.json`` without the
package versions, and of the other files; then decodes each frame from the command line
(``slrecon decode --method fast`` and ``ncut``) and records the sha256 of its ``spots.csv`` and of
its ``decode.json`` without the timings and paths. ``--against OLD.json`` prints what differs (exit 1 if
anything does); ``--keep DIR`` keeps the rendered frames (e.g. to ``slsim rerender`` one later).

    .venv/bin/python benchmarks/frame_checksums.py --out benchmarks/results/frame_checksums.json \\
        [--against OLD.json] [--keep DIR]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
FRAMES = {
    "demo": ["scenes/plane.toml", "--camera", "ms8", "--spp", "16", "--seed", "1"],
    "heart": ["scenes/heart_phantom.toml", "--camera", "ms8", "--sensor", "icx204_endoscope", "--spp", "4"],
}
#: files of a frame directory hashed as they are (frame.json and arrays.npz are hashed by content)
PLAIN_FILES = ("spots.csv", "scene.ply", "preview.png", "labels.png", "preview_dn.png", "white.png")


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def frame_checksums(frame_dir: Path) -> dict[str, str]:
    """{member: sha256 (16 hex)} of one frame directory (module docstring)."""
    out = {}
    with np.load(frame_dir / "arrays.npz", allow_pickle=False) as arrays:
        for name in sorted(arrays.files):
            a = np.ascontiguousarray(arrays[name])
            out[f"arrays/{name}"] = _sha(f"{a.dtype.str}{a.shape}".encode() + a.tobytes())
    meta = json.loads((frame_dir / "frame.json").read_text())
    meta.get("record", {}).pop("versions", None)
    out["frame.json"] = _sha(json.dumps(meta, sort_keys=True).encode())
    for name in PLAIN_FILES:
        if (frame_dir / name).is_file():
            out[name] = _sha((frame_dir / name).read_bytes())
    return out


#: decode.json keys that differ between runs of the same decode (wall times, where the frame and its
#: calibration were)
DECODE_VOLATILE = ("timings_s", "frame", "calibration")


def decode_checksums(frame_dir: Path, work: Path) -> dict[str, str]:
    """{"decode/<method>/<file>": sha256} of the frame decoded by ``slrecon decode`` with each method."""
    out = {}
    for method in ("fast", "ncut"):
        target = work / f"{frame_dir.name}-decoded-{method}"
        _run([BIN / "slrecon", "decode", frame_dir, "--method", method, "--no-figure", "--out", target, "--force"])
        out[f"decode/{method}/spots.csv"] = _sha((target / "spots.csv").read_bytes())
        summary = json.loads((target / "decode.json").read_text())
        out[f"decode/{method}/decode.json"] = _sha(json.dumps(
            {k: v for k, v in summary.items() if k not in DECODE_VOLATILE}, sort_keys=True).encode())
    return out


def _run(args: list) -> None:
    done = subprocess.run([str(a) for a in args], cwd=REPO, capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"{' '.join(map(str, args))}: exit {done.returncode}\n{done.stderr}")


def render_all(work: Path) -> dict:
    """Render the reference frames into ``work``: {"frames": {name: checksums}, "ci_scores": ...}."""
    frames = {}
    for name, args in FRAMES.items():
        print(f"rendering {name} ...", file=sys.stderr)
        _run([BIN / "slsim", "render", *args, "--out", work / name])
        frames[name] = {**frame_checksums(work / name), **decode_checksums(work / name, work)}
    print("rendering and scoring the CI suite ...", file=sys.stderr)
    results_path = work / "ci.json"
    _run([BIN / "slbench", "run", "benchmarks/suites/ci.toml", "--cache", work / "ci_cache", "--out", results_path])
    results = json.loads(results_path.read_text())
    for f in results["frames"]:
        frame_dir = work / "ci_cache" / f["frame"]
        frames[f"ci/{f['scene']}/{f['pose']}/{f['camera']}/s{f['seed']}"] = {**frame_checksums(frame_dir),
                                                                           **decode_checksums(frame_dir, work)}
    scores = {group: {m: v["mean"] for m, v in metrics.items() if not m.endswith("_s")}
              for group, metrics in results["aggregate"].items()}
    return {"frames": frames, "ci_scores": scores}


def differences(old: dict, new: dict) -> list[str]:
    """Lines naming every frame member or CI score that differs between two results."""
    lines = []
    for frame in sorted(set(old["frames"]) | set(new["frames"])):
        a, b = old["frames"].get(frame), new["frames"].get(frame)
        if a is None or b is None:
            lines.append(f"{frame}: only in the {'new' if a is None else 'old'} results")
            continue
        lines += [f"{frame}: {m}: {a.get(m)} -> {b.get(m)}" for m in sorted(set(a) | set(b)) if a.get(m) != b.get(m)]
    if old["ci_scores"] != new["ci_scores"]:
        lines.append(f"CI scores differ: {old['ci_scores']} -> {new['ci_scores']}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "frame_checksums.json")
    parser.add_argument("--against", type=Path, default=None, help="earlier results to compare with")
    parser.add_argument("--keep", type=Path, default=None, help="keep the rendered frames in this directory")
    args = parser.parse_args(argv)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    with tempfile.TemporaryDirectory() as tmp:
        result = {"commit": commit, **render_all(Path(tmp))}
        if args.keep is not None:
            shutil.rmtree(args.keep, ignore_errors=True)
            shutil.copytree(tmp, args.keep)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print("| frame | members | digest of all |\n|---|---:|---|")
    for frame, sums in result["frames"].items():
        print(f"| {frame} | {len(sums)} | {_sha(json.dumps(sums, sort_keys=True).encode())} |")
    if args.against is None:
        return 0
    lines = differences(json.loads(args.against.read_text()), result)
    print("\n".join(lines) if lines else f"identical to {args.against} (every array, file and CI score)")
    return 1 if lines else 0


if __name__ == "__main__":
    sys.exit(main())
