"""The decoder's outputs of one frame (``slrecon decode``): ``spots.csv`` (one row per detected spot),
``decode.json`` (counts, timings, the pipeline's notes and the metrics against truth) and, unless
``figure=False``, ``decode.png`` (slrecon.figures), written atomically (a temporary directory
renamed into place).

spots.csv columns: spot, u_px, v_px (centroid), area_px, intensity (summed channel sum),
colour_<channel> (unit colour vector, channel-scaled), colour_sigma_rad, halo_fraction (empty
without the halo model), wavelength_nm, wavelength_unc_nm, fibre_id (-1: not identified),
confidence, stage (``slrecon.identify.STAGES``) and, when the frame has truth, truth_fibre_id (-1:
a false detection).
"""
from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from slio.atomic import write_dir_atomic
from slio.jsonable import json_ready
from slrecon.decode import DecodeResult
from slrecon.figures import plot_decode
from slrecon.identify import STAGES

__all__ = ["spots_csv", "decode_summary", "write_outputs", "is_decode_dir"]


def spots_csv(res: DecodeResult) -> str:
    """The text of spots.csv (module docstring)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    ident = res.identification
    head = ["spot", "u_px", "v_px", "area_px", "intensity"] + [f"colour_{c}" for c in res.channels] + \
        ["colour_sigma_rad", "halo_fraction", "wavelength_nm", "wavelength_unc_nm", "fibre_id", "confidence",
         "stage"]
    if res.match is not None:
        head.append("truth_fibre_id")
    w.writerow(head)
    for i in range(res.n_spots):
        row = [i, f"{res.centroids_px[i, 0]:.4f}", f"{res.centroids_px[i, 1]:.4f}", int(res.area_px[i]),
               f"{res.intensity[i]:.6g}"] + [f"{v:.6f}" for v in res.colour[i]] + \
              [f"{res.colour_sigma[i]:.6g}", "" if res.halo_fraction is None else f"{res.halo_fraction[i]:.4g}",
               f"{res.wavelength_nm[i]:.3f}", f"{res.wavelength_unc_nm[i]:.3f}",
               int(ident.fibre_id[i]), f"{ident.confidence[i]:.4f}", STAGES[int(ident.stage[i])]]
        if res.match is not None:
            row.append(int(res.match.truth_fibre[i]))  # truth rows are fibre ids (-1: no true spot)
        w.writerow(row)
    return buf.getvalue()


def decode_summary(res: DecodeResult) -> dict:
    """The content of decode.json: method, channels, counts, timings (s), ``res.info`` and the metrics."""
    ident = res.identification
    out = {"method": res.method, "channels": list(res.channels), "n_spots": res.n_spots,
           "n_identified": ident.n_identified, "n_seeds": int(np.sum(ident.stage == 1)),
           "dropped_small_spots": res.dropped_small, "timings_s": res.timings_s, **res.info}
    out["metrics"] = res.metrics.to_dict() if res.metrics is not None else None
    return json_ready(out)


def write_outputs(res: DecodeResult, out_dir, *, figure: bool = True) -> Path:
    """spots.csv, decode.json and (``figure``) decode.png into ``out_dir``, atomically."""
    def writer(tmp: Path):
        (tmp / "spots.csv").write_text(spots_csv(res))
        (tmp / "decode.json").write_text(json.dumps(decode_summary(res), indent=1))
        if figure:
            plot_decode(res, tmp / "decode.png")

    return write_dir_atomic(out_dir, writer, overwrite=True)


def is_decode_dir(path) -> bool:
    """Whether ``path`` is a decode directory this project wrote (its decode.json a JSON object with
    ``method`` and ``n_spots``): what ``--force`` may replace."""
    try:
        summary = json.loads((Path(path) / "decode.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(summary, dict) and "method" in summary and "n_spots" in summary
