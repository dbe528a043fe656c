"""slio.npz.write_npz: the archives numpy reads, bit for bit the arrays given, the same bytes on any
number of threads."""
from __future__ import annotations

import zipfile

import numpy as np
import pytest

from slio.npz import write_npz


def _arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(4)
    image = rng.random((48, 64, 8), dtype=np.float32)
    image[0, 0, 0] = np.nan
    raw = rng.integers(0, 4096, (48, 64, 8), dtype=np.uint16)
    return {"image": image, "raw_dn": raw, "image_dn": raw,  # the same object twice, as in an 8-band frame
            "strided": np.arange(24.0).reshape(4, 6)[:, ::2], "fortran": np.asfortranarray(np.arange(6).reshape(2, 3)),
            "scalar": np.array(3.5), "empty": np.zeros((0, 3)), "status": np.array(["visible", "missed"]),
            "mask": np.array([True, False])}


def test_numpy_reads_every_array_back_exactly(tmp_path):
    """np.load returns each array with its dtype, shape and values (NaN where NaN was); zipfile's CRC
    check passes on every member. Exact: the arrays are stored, not computed."""
    arrays = _arrays()
    write_npz(tmp_path / "a.npz", arrays, level=1)
    assert zipfile.ZipFile(tmp_path / "a.npz").testzip() is None
    with np.load(tmp_path / "a.npz") as back:
        assert back.files == list(arrays)
        for name, array in arrays.items():
            assert back[name].dtype == array.dtype and back[name].shape == array.shape, name
            np.testing.assert_array_equal(back[name], array, err_msg=name)


def test_the_same_arrays_give_the_same_bytes_on_any_number_of_threads(tmp_path):
    """Members are deflated independently and written in order with a fixed timestamp: 1 and 3
    threads, and a second run, write identical files (a project promise: the same frame, the same file)."""
    arrays = _arrays()
    for threads, name in ((1, "one.npz"), (3, "three.npz"), (None, "default.npz")):
        write_npz(tmp_path / name, arrays, level=1, threads=threads)
    one = (tmp_path / "one.npz").read_bytes()
    assert one == (tmp_path / "three.npz").read_bytes() == (tmp_path / "default.npz").read_bytes()


def test_python_objects_are_refused(tmp_path):
    with pytest.raises(ValueError, match="hold Python objects"):
        write_npz(tmp_path / "o.npz", {"o": np.array([{"a": 1}], dtype=object)}, level=1)
