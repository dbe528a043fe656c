"""Frames on disk: round trip, and atomic writes that never leave a partial frame."""
from __future__ import annotations

import numpy as np
import pytest

from slio.atomic import OutputError
from slio.frame import Frame, load_frame, save_frame


def _frame() -> Frame:
    rng = np.random.default_rng(0)
    return Frame(image=rng.random((6, 8, 3), dtype=np.float32), channels=("blue", "green", "red"),
                 depth_mm=np.full((6, 8), 100.0, np.float32), normal=np.zeros((6, 8, 3), np.float32),
                 label=np.full((6, 8), -1, np.int16),
                 spots={"fibre_id": np.arange(127), "status": np.array(["visible"] * 127),
                        "u_px": rng.random(127)},
                 calibration={"K": np.eye(3).tolist()}, record={"render": {"seed": 1}})


def test_round_trip(tmp_path):
    frame = _frame()
    save_frame(frame, tmp_path / "f")
    loaded = load_frame(tmp_path / "f")
    np.testing.assert_array_equal(loaded.image, frame.image)
    np.testing.assert_array_equal(loaded.spots["u_px"], frame.spots["u_px"])
    assert loaded.spots["status"][0] == "visible" and loaded.record == frame.record
    assert (tmp_path / "f" / "spots.csv").read_text().splitlines()[0] == "fibre_id,status,u_px"


def test_failed_write_leaves_nothing_and_keeps_the_old_frame(tmp_path):
    def broken(path):
        raise OSError("disk full")

    # a file-system error is the user's to fix (a full disk): an OutputError naming the output
    with pytest.raises(OutputError, match=r"f: cannot write \(disk full\); nothing was written"):
        save_frame(_frame(), tmp_path / "f", extra_files={"preview.png": broken})
    assert list(tmp_path.iterdir()) == []
    save_frame(_frame(), tmp_path / "f")
    with pytest.raises(FileExistsError):
        save_frame(_frame(), tmp_path / "f")
    with pytest.raises(OutputError):
        save_frame(_frame(), tmp_path / "f", overwrite=True, extra_files={"preview.png": broken})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]  # the old frame survives intact
    load_frame(tmp_path / "f")
