"""Writing .npz archives on every core: each member deflated on its own thread, a repeated array once.

numpy's ``savez_compressed`` (and zipfile) deflate the members one after another on one core; a
frame's arrays are ~60 MB, and zlib releases the GIL while it deflates and checksums, so here each
member's .npy bytes (numpy's format header, then the array's bytes) are deflated in a thread pool
and the archive is written around them: a ZIP file (PKWARE APPNOTE 6.3) with a ZIP64 extra field on
every member, which ``np.load`` (zipfile) reads as any .npz. An array given twice (the same object:
an 8-band frame's ``image_dn`` is its ``raw_dn``) is deflated once and its bytes written twice. Every
member's timestamp is 1980-01-01 00:00, so the same arrays give the same file.
"""
from __future__ import annotations

import io
import os
import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

__all__ = ["write_npz"]

_VERSION = 45           # ZIP64 (APPNOTE 4.4.3)
_DEFLATE = 8
_DOS_DATE = (1 << 5) | 1  # 1980-01-01; DOS time 00:00:00 is 0
_UNKNOWN32 = 0xFFFFFFFF  # "see the ZIP64 extra field"
_LOCAL = struct.Struct("<4sHHHHHIIIHH")
_LOCAL_ZIP64 = struct.Struct("<HHQQ")
_CENTRAL = struct.Struct("<4sHHHHHHIIIHHHHHII")
_CENTRAL_ZIP64 = struct.Struct("<HHQQQ")
_END64 = struct.Struct("<4sQHHIIQQQQ")
_END64_LOCATOR = struct.Struct("<4sIQI")
_END = struct.Struct("<4sHHHHIIH")


def _npy_parts(array: np.ndarray) -> tuple[bytes, memoryview]:
    """(.npy format header (version 1.0, as np.save writes it), the array's C-order bytes)."""
    if not array.flags.c_contiguous:
        array = array.copy(order="C")  # (np.ascontiguousarray would make a 0-d array 1-d)
    if array.dtype.hasobject:
        raise ValueError(f"write_npz: {array.dtype} arrays hold Python objects; only plain data is written")
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, np.lib.format.header_data_from_array_1_0(array))
    return header.getvalue(), memoryview(array.reshape(-1).view(np.uint8))


def _deflated(array: np.ndarray, level: int) -> tuple[bytes, int, int]:
    """(raw deflate stream of the member's .npy bytes, their CRC-32, their length)."""
    header, data = _npy_parts(array)
    compressor = zlib.compressobj(level, zlib.DEFLATED, -15)
    stream = compressor.compress(header) + compressor.compress(data) + compressor.flush()
    return stream, zlib.crc32(data, zlib.crc32(header)), len(header) + data.nbytes


def write_npz(path: Path, arrays: dict[str, np.ndarray], *, level: int, threads: int | None = None) -> None:
    """An .npz archive of ``arrays`` (name -> array; member ``name.npy``), deflated at zlib ``level``
    on ``threads`` threads (default: one per CPU)."""
    names = list(arrays)
    encoded = [name.encode("utf-8") for name in (f"{n}.npy" for n in names)]
    workers = max(1, min(len(names), threads or os.cpu_count() or 1))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        jobs: dict[int, object] = {}  # id(array) -> its future: an array given twice is deflated once
        futures = [jobs.setdefault(id(arrays[n]), pool.submit(_deflated, np.asanyarray(arrays[n]), level))
                   for n in names]
        with open(path, "wb") as f:
            central = []
            for name, future in zip(encoded, futures, strict=True):
                stream, crc, size = future.result()
                offset = f.tell()
                f.write(_LOCAL.pack(b"PK\x03\x04", _VERSION, 0, _DEFLATE, 0, _DOS_DATE, crc, _UNKNOWN32, _UNKNOWN32,
                                    len(name), _LOCAL_ZIP64.size))
                f.write(name)
                f.write(_LOCAL_ZIP64.pack(1, 16, size, len(stream)))
                f.write(stream)
                central.append(_CENTRAL.pack(b"PK\x01\x02", _VERSION, _VERSION, 0, _DEFLATE, 0, _DOS_DATE, crc,
                                             _UNKNOWN32, _UNKNOWN32, len(name), _CENTRAL_ZIP64.size, 0, 0, 0, 0,
                                             _UNKNOWN32)
                               + name + _CENTRAL_ZIP64.pack(1, 24, size, len(stream), offset))
            start = f.tell()
            f.write(b"".join(central))
            end64 = f.tell()
            f.write(_END64.pack(b"PK\x06\x06", _END64.size - 12, _VERSION, _VERSION, 0, 0, len(central),
                                len(central), end64 - start, start))
            f.write(_END64_LOCATOR.pack(b"PK\x06\x07", 0, end64, 1))
            f.write(_END.pack(b"PK\x05\x06", 0, 0, 0xFFFF, 0xFFFF, _UNKNOWN32, _UNKNOWN32, 0))
