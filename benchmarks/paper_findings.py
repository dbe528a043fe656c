"""The paper's qualitative findings, checked on the realistic profile (issue 18, acceptance).

The paper (Section 3, Fig. 5 and Fig. 3) states four things about its cameras; each is measured here on
the realistic-profile suites (benchmarks/suites/heart_realistic.toml: the heart phantom, with the
estimated calibration; bowel_realistic.toml: the in-vivo bowel, true calibration), our decoder
``fast`` and the paper's ``paper``, and stated as holding or not:

1. phantom: RGB has the higher identification sensitivity, 8-band the higher precision;
2. in vivo (bowel): 8-band is better on both;
3. RGB wavelength estimates fail at the blue end (only one channel responds there): the median
   |estimated - true| wavelength of matched spots, per wavelength band, per camera;
4. blue spots are darker: the noise-free signal at each visible spot's centre (electrons, all
   channels), per wavelength band, relative to the 520-620 nm band.

Also per band: the fraction of visible, lit fibres detected (matched to a spot), which says why
finding 1 does or does not hold. Frames come from slbench's cache (run error_budget.py first, or
they are rendered: ~5 min).

    .venv/bin/python benchmarks/paper_findings.py [--cache DIR]

Writes results/paper_findings.json and .md.
"""
from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import numpy as np

from slbench.cli import DEFAULT_CACHE
from slbench.run import run_suite
from slbench.suite import load_suite
from slio.atomic import write_file_atomic
from slio.frame import FrameDirectory

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
SUITES = {"heart phantom": REPO / "benchmarks" / "suites" / "heart_realistic.toml",
          "bowel (in vivo)": REPO / "benchmarks" / "suites" / "bowel_realistic.toml"}
#: wavelength bands, nm: the blue end, the middle (the reference of finding 4), the red end
BANDS = {"420-480 nm": (420.0, 480.0), "520-620 nm": (520.0, 620.0), "680-750 nm": (680.0, 750.0)}
METHODS = ("fast", "paper")


def _band_of(wavelength_nm: np.ndarray) -> np.ndarray:
    """(N,) nm -> (N,) index into BANDS, -1 outside every band."""
    out = np.full(len(wavelength_nm), -1)
    for k, (lo, hi) in enumerate(BANDS.values()):
        out[(wavelength_nm >= lo) & (wavelength_nm < hi)] = k
    return out


def _visible_spots(frame_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frame's visible, lit fibres: (fibre id (V,), centre wavelength nm (V,), noise-free signal at
    the spot's truth pixel, summed over channels (V,), electrons with a sensor)."""
    fd = FrameDirectory(frame_dir)
    sp = {name: fd.array(f"spot_{name}") for name in ("fibre_id", "status", "power_w", "centre_wavelength_nm",
                                                        "u_px", "v_px")}
    seen = (sp["status"] == "visible") & (sp["power_w"] > 0)
    image = fd.array("image")
    u = np.clip(np.round(sp["u_px"][seen]).astype(int), 0, image.shape[1] - 1)
    v = np.clip(np.round(sp["v_px"][seen]).astype(int), 0, image.shape[0] - 1)
    return sp["fibre_id"][seen], sp["centre_wavelength_nm"][seen], image[v, u].sum(axis=1)


def measure(results: dict, cache: Path) -> dict:
    """Per camera: median spot signal per band relative to 520-620 nm; per camera and method: ident.
    Sen / Pre means, per band the fraction of visible lit fibres detected and the median |wavelength
    error| of the matched spots."""
    out = {}
    for camera in results["suite"]["cameras"]:
        frames = [f for f in results["frames"] if f["camera"] == camera]
        spots = [_visible_spots(cache / f["frame"]) for f in frames]
        band = _band_of(np.concatenate([wl for _, wl, _ in spots]))
        signal = np.concatenate([s for _, _, s in spots])
        middle = np.median(signal[band == 1])
        entry = {"signal_vs_middle": {name: float(np.median(signal[band == k]) / middle)
                                      for k, name in enumerate(BANDS)}, "methods": {}}
        for method in METHODS:
            agg = results["aggregate"][f"{frames[0]['scene']}/{camera}/{method}"]
            n_seen, n_found = np.zeros(len(BANDS)), np.zeros(len(BANDS))
            err = {name: [] for name in BANDS}
            for f, (fibre, wl, _) in zip(frames, spots, strict=True):
                w = f["decoders"][method]["wavelengths"]  # the matched detections, by true fibre id
                found = np.isin(fibre, w["fibre"])
                for k in range(len(BANDS)):
                    n_seen[k] += np.sum(_band_of(wl) == k)
                    n_found[k] += np.sum(found & (_band_of(wl) == k))
                true, est = np.asarray(w["true_nm"]), np.asarray(w["estimated_nm"])
                for k, name in enumerate(BANDS):
                    sel = _band_of(true) == k
                    err[name].extend(np.abs(est[sel] - true[sel]).tolist())
            entry["methods"][method] = {
                "sen_i": agg["sen_i"]["mean"], "pre_i": agg["pre_i"]["mean"],
                "detected_fraction": {name: float(n_found[k] / max(n_seen[k], 1)) for k, name in enumerate(BANDS)},
                "median_abs_wavelength_error_nm": {n: float(np.median(e)) if e else float("nan")
                                                   for n, e in err.items()}}
        out[camera] = entry
    return out


def _red_response_at(wavelength_nm: float) -> float:
    """The RGB camera's red channel at ``wavelength_nm``, relative to its peak (the rgb filter set)."""
    from slio.filters import load_filter_set

    rgb = load_filter_set("rgb")
    red = rgb.transmission[rgb.names.index("red")] if "red" in rgb.names else rgb.transmission[0]
    return float(np.interp(wavelength_nm, rgb.wavelength_nm, red) / red.max())


def _precision_verdict(scene: dict) -> str:
    """'not distinguishable (...)' when the cameras' precisions are equal for every method, else 'does not hold'."""
    pre = {c: [scene[c]["methods"][mth]["pre_i"] for mth in METHODS] for c in ("rgb", "ms8")}
    if pre["rgb"] == pre["ms8"]:
        return f"not distinguishable (both {', '.join(f'{100 * p:.1f}' for p in pre['rgb'])} %)"
    return "does not hold"


def verdicts(m: dict) -> list[tuple[str, str]]:
    """(finding, what was measured and whether it holds) for the four findings."""
    heart, bowel = m["heart phantom"], m["bowel (in vivo)"]

    def pair(scene, metric, method):
        return scene["rgb"]["methods"][method][metric], scene["ms8"]["methods"][method][metric]

    def compared(scene) -> str:
        """Each method's identification Sen and Pre, RGB vs 8-band."""
        parts = []
        for method in METHODS:
            (rgb_s, ms8_s), (rgb_p, ms8_p) = pair(scene, "sen_i", method), pair(scene, "pre_i", method)
            parts.append(f"`{method}`: Sen RGB {100 * rgb_s:.1f} vs 8-band {100 * ms8_s:.1f} %, "
                         f"Pre {100 * rgb_p:.1f} vs {100 * ms8_p:.1f} %")
        return "; ".join(parts)

    lines = []
    rgb_red = heart["rgb"]["methods"]["fast"]["detected_fraction"]["680-750 nm"]
    ms8_red = heart["ms8"]["methods"]["fast"]["detected_fraction"]["680-750 nm"]
    red_at_680 = _red_response_at(680.0)
    holds_sen = all(pair(heart, "sen_i", mth)[0] > pair(heart, "sen_i", mth)[1] for mth in METHODS)
    holds_pre = all(pair(heart, "pre_i", mth)[1] > pair(heart, "pre_i", mth)[0] for mth in METHODS)
    lines.append(("phantom: RGB the higher identification sensitivity, 8-band the higher precision",
                  compared(heart) + f". Sensitivity: {'holds' if holds_sen else 'does not hold'} "
                  f"(the RGB camera detects {100 * rgb_red:.0f} % of the visible 680-750 nm spots, the "
                  f"8-band {100 * ms8_red:.0f} %: only the RGB red channel responds there, and the stand-in "
                  f"curve, a DSLR's behind its IR-cut filter, is {100 * red_at_680:.0f} % of its peak at 680 nm). "
                  f"Precision: {'holds' if holds_pre else _precision_verdict(heart)}."))
    sen_holds = all(pair(bowel, "sen_i", mth)[1] > pair(bowel, "sen_i", mth)[0] for mth in METHODS)
    pre_holds = all(pair(bowel, "pre_i", mth)[1] > pair(bowel, "pre_i", mth)[0] for mth in METHODS)
    pre_gap = max(abs(pair(bowel, "pre_i", mth)[1] - pair(bowel, "pre_i", mth)[0]) for mth in METHODS)
    lines.append(("in vivo: 8-band better on both", compared(bowel) + f". Sensitivity: "
                  f"{'holds' if sen_holds else 'does not hold'}; precision: "
                  f"{'holds' if pre_holds else 'does not hold'} (the cameras' precisions differ by at most "
                  f"{100 * pre_gap:.1f} points)."))
    rows = []
    for camera, name in (("rgb", "RGB"), ("ms8", "8-band")):
        e = heart[camera]["methods"]["fast"]["median_abs_wavelength_error_nm"]
        rows.append(f"{name} " + ", ".join(f"{b} {v:.1f} nm" for b, v in e.items()))
    e = heart["rgb"]["methods"]["fast"]["median_abs_wavelength_error_nm"]
    blue_worst = e["420-480 nm"] > e["520-620 nm"]
    lines.append(("RGB wavelength estimates fail at the blue end",
                  "median |error| of matched spots (heart, `fast`): " + "; ".join(rows)
                  + f". {'Holds in direction' if blue_worst else 'Does not hold'} (blue worse than the middle; "
                    "whether it is a failure is a matter of size against the fibres' 2.6 nm spacing)"
                  + ("; the RGB red end is worse still: the few red spots it detects are read from one channel."
                     if e["680-750 nm"] > e["420-480 nm"] else ".")))
    rows = []
    for camera, name in (("rgb", "RGB"), ("ms8", "8-band")):
        s = heart[camera]["signal_vs_middle"]
        rows.append(f"{name}: 420-480 nm {s['420-480 nm']:.2f}x, 680-750 nm {s['680-750 nm']:.2f}x")
    darker = all(heart[c]["signal_vs_middle"]["420-480 nm"] < 1 for c in ("rgb", "ms8"))
    lines.append(("blue spots are darker",
                  "median noise-free spot-centre signal against the 520-620 nm spots (heart): " + "; ".join(rows)
                  + f": {'holds' if darker else 'does not hold'} (the supercontinuum's and the CCD's blue "
                    "response, both modelled)."))
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    args = parser.parse_args()
    measured = {}
    for scene, path in SUITES.items():
        results = run_suite(load_suite(path), args.cache, progress=lambda message: print(f"  {scene}: {message}"))
        measured[scene] = measure(results, args.cache)
    lines = verdicts(measured)
    text = "\n".join(f"- **{finding}**: {verdict}" for finding, verdict in lines)
    print(text)
    out = RESULTS / "paper_findings.json"
    write_file_atomic(out, json.dumps({"format": "paper-findings/1", "suites": {k: str(v.relative_to(REPO))
                                                                               for k, v in SUITES.items()},
                                       "measured": measured, "verdicts": dict(lines),
                                       "machine": platform.platform()}, indent=1) + "\n")
    write_file_atomic(out.with_suffix(".md"), "# The paper's qualitative findings on the realistic profile\n\n"
                      "`.venv/bin/python benchmarks/paper_findings.py` (heart_realistic.toml, bowel_realistic.toml; "
                      "ours `fast` and the paper's decoder `paper`):\n\n" + text + "\n")
    print(f"wrote {out} (.md)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
