"""The decoder's outputs of one frame (``slrecon decode``): ``spots.csv`` (one row per detected spot),
``decode.json`` (counts, timings, the pipeline's notes and the metrics against truth; what was
decoded: ``frame``, ``image_source``, ``image_sha256``, and ``calibration``, where the calibration
came from), ``calibration.json`` (the calibration the spots were identified with, a calibration
file) and, unless ``figure=False``, ``decode.png`` (slrecon.figures), written atomically (a
temporary directory renamed into place). ``read_decode`` reads them back (``slrecon reconstruct
--decoded``).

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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slio.atomic import write_dir_atomic
from slio.errors import InputError
from slio.jsonable import json_ready
from slio.validate import read_json
from slrecon.decode import DecodeResult
from slrecon.figures import plot_decode
from slrecon.geometry import Calibration, load_calibration
from slrecon.identify import STAGES

__all__ = ["spots_csv", "decode_summary", "write_outputs", "is_decode_dir", "DecodeDirectory", "DecodeDirError",
           "read_decode"]


class DecodeDirError(InputError):
    """A decode directory that cannot be read back; the message names the file and field."""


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
    """spots.csv, decode.json, calibration.json and (``figure``) decode.png into ``out_dir``, atomically."""
    calibration = res.reference.calibration.to_file_dict(created_by="slrecon decode (identified the spots with it)")

    def writer(tmp: Path):
        (tmp / "spots.csv").write_text(spots_csv(res))
        (tmp / "decode.json").write_text(json.dumps(decode_summary(res), indent=1))
        (tmp / "calibration.json").write_text(json.dumps(calibration, indent=1) + "\n")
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


@dataclass(frozen=True, eq=False)
class DecodeDirectory:
    """A decode directory read back (``read_decode``): ``summary`` (decode.json), the spots'
    ``centroids_px`` (N, 2) u, v (spots.csv's 4 decimals) and ``fibre_id`` (N,) (-1: not identified),
    and the ``calibration`` they were identified with (calibration.json)."""

    path: Path
    summary: dict
    centroids_px: np.ndarray
    fibre_id: np.ndarray
    calibration: Calibration

    @property
    def method(self) -> str:
        return self.summary["method"]


def read_decode(path) -> DecodeDirectory:
    """A directory written by ``write_outputs``; DecodeDirError naming the file, line and field otherwise."""
    path = Path(path)
    summary = read_json(path / "decode.json", error=DecodeDirError,
                        not_found=f"not found (is {path} a directory written by slrecon decode?)")
    for key in ("method", "n_spots", "frame", "image_source"):
        if not isinstance(summary, dict) or key not in summary:
            raise DecodeDirError(f"{path / 'decode.json'}: {key}: missing (expected a decode.json of slrecon decode)")
    if "image_sha256" not in summary:
        raise DecodeDirError(f"{path / 'decode.json'}: image_sha256: missing (a decode written before slrecon recorded "
                             f"which image it decoded: decode the frame again)")
    calibration = load_calibration(path / "calibration.json")
    spots = path / "spots.csv"
    try:
        with spots.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DecodeDirError(f"{spots}: cannot read ({exc})") from None
    uv, fibre = np.zeros((len(rows), 2)), np.zeros(len(rows), dtype=np.int64)
    for i, row in enumerate(rows):
        try:
            uv[i] = float(row["u_px"]), float(row["v_px"])
            fibre[i] = int(row["fibre_id"])
        except (KeyError, TypeError, ValueError):
            raise DecodeDirError(f"{spots}: line {i + 2}: u_px, v_px, fibre_id: expected numbers, got "
                                 f"{row.get('u_px')!r}, {row.get('v_px')!r}, {row.get('fibre_id')!r}") from None
    if len(rows) != summary["n_spots"] or not np.isfinite(uv).all():
        raise DecodeDirError(f"{spots}: expected {summary['n_spots']} spots with finite centroids (decode.json's "
                             f"n_spots), got {len(rows)}")
    return DecodeDirectory(path=path, summary=summary, centroids_px=uv, fibre_id=fibre, calibration=calibration)
