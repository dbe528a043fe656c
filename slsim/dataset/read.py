"""Reading a store: ``open_dataset`` -> ``Dataset`` (indexing, iteration and batches of ``slio.frame.Frame``s).

Reads are verified by default: every array read is checked against the checksum its frame
recorded when it was written, and a frame's arrays may use only the codecs this project writes
(slsim.dataset.store.ALLOWED_CODECS), so a damaged or foreign store raises a StoreError naming the
frame instead of returning wrong data (a chunk deleted by hand reads as zeros without this). The
check costs a sha256 pass over the data read (measured in benchmarks/dataset_throughput.py);
``open_dataset(store, verify=False)`` skips it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from slio.frame import Frame
from slsim.dataset.store import (StoreError, array_digest, attributes_digest, check_codecs, dataset_attributes,
                                 frame_name, read_attributes)


class Dataset:
    """A dataset store opened for reading: ``len``, indexing and iteration give ``slsim.Frame``s.

    Position k is the k-th complete frame in sweep order (``indices[k]`` is its sweep index);
    ``frame.record["dataset"]`` holds the sweep name, the index and the frame's configuration.
    Picklable (PyTorch DataLoader workers reopen the store). ``verify``: check each array read
    against its checksum (module docstring).
    """

    def __init__(self, store: str | Path, *, verify: bool = True):
        self.store, self.verify = Path(store), verify
        attrs = dataset_attributes(self.store)
        self.sweep: dict = attrs["sweep"]
        self.manifest: dict | None = attrs.get("manifest")
        self.versions: dict = attrs["versions"]
        total = self.sweep["frames"]
        present = {p.name for p in (self.store / "frames").iterdir() if p.is_dir()}
        self.indices = np.array([i for i in range(total) if frame_name(i, total) in present], dtype=np.int64)
        self._names = [frame_name(int(i), total) for i in self.indices]
        self._root = None
        self._codecs_checked: set[str] = set()

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_root": None}

    @property
    def failed(self) -> dict[int, str]:
        """Sweep index -> error of each frame that failed."""
        return {int(p.name): read_attributes(p)["error"] for p in sorted((self.store / "failed").iterdir())
                if p.is_dir()}

    def _group(self, position: int):
        if self._root is None:
            import zarr

            self._root = zarr.open_group(self.store, mode="r")
        name = self._names[position]
        if name not in self._codecs_checked:
            check_codecs(self.store / "frames" / name)
            self._codecs_checked.add(name)
        return self._root[f"frames/{name}"]

    def _read_checked(self, group, attrs: dict, path: str) -> np.ndarray:
        """One array of a frame, checked against its recorded checksum when ``verify``."""
        values = _read(group, path)
        if self.verify and array_digest(values) != attrs["checksums"].get(path):
            raise StoreError(f"{self.store}: frame {attrs['name']}: array {path}: checksum mismatch (the store is "
                             f"damaged; 'slsim dataset render SWEEP --out {self.store} --resume' renders it again)")
        return values

    def _position(self, position: int) -> int:
        if not -len(self) <= position < len(self):
            raise IndexError(f"dataset position {position} outside 0..{len(self) - 1}")
        return position % len(self)

    def __len__(self) -> int:
        return len(self._names)

    def __getitem__(self, position: int) -> Frame:
        group = self._group(self._position(position))
        attrs = group.attrs.asdict()
        if self.verify and attributes_digest(attrs) != attrs["checksums"]["attributes"]:
            raise StoreError(f"{self.store}: frame {attrs['name']}: attributes differ from their checksum (the store "
                             f"is damaged; resume its sweep to render the frame again)")
        arrays = {path: self._read_checked(group, attrs, path) for path in attrs["checksums"] if path != "attributes"}
        spots = {column: arrays.pop(f"spots/{column}") for column in attrs["spot_columns"]}
        record = {**attrs["record"], "dataset": {"sweep": self.sweep["name"], "index": attrs["index"],
                                                 "config": attrs["config"]}}
        return Frame(channels=tuple(attrs["channels"]), spots=spots, calibration=attrs["calibration"], record=record,
                     image_units=attrs["image_units"], **arrays)

    def __iter__(self) -> Iterator[Frame]:
        for position in range(len(self)):
            yield self[position]

    def read(self, position: int, keys: Sequence[str]) -> dict[str, np.ndarray]:
        """The arrays ``keys`` (store paths: "image", "label", "spots/u_px", ...) of one frame."""
        group = self._group(self._position(position))
        attrs = group.attrs.asdict()
        return {key: self._read_checked(group, attrs, key) for key in keys}

    def batches(self, batch_size: int, *, keys: Sequence[str] = ("image", "label"), shuffle: bool = False,
                seed: int = 0, drop_last: bool = False) -> Iterator[dict[str, np.ndarray]]:
        """Dicts of stacked arrays: ``"index"`` (B,) sweep indices and each key (B, ...) (e.g. image
        (B, H, W, C) float32). ``shuffle``: a permutation drawn from ``seed``. Framework-agnostic:
        ``torch.from_numpy(batch["image"])`` in a training loop. Frames of a batch must agree in
        shape (a sweep over several cameras: batch per camera, or choose keys that agree)."""
        if batch_size < 1:
            raise ValueError(f"batch_size: expected an integer >= 1, got {batch_size}")
        order = np.random.default_rng(seed).permutation(len(self)) if shuffle else np.arange(len(self))
        for start in range(0, len(order), batch_size):
            chunk = order[start:start + batch_size]
            if drop_last and len(chunk) < batch_size:
                return
            items = [self.read(int(k), keys) for k in chunk]
            batch = {"index": self.indices[chunk]}
            for key in keys:
                shapes = {item[key].shape for item in items}
                if len(shapes) > 1:
                    raise ValueError(f"batches: key {key!r}: frames of one batch differ in shape {sorted(shapes)}")
                batch[key] = np.stack([item[key] for item in items])
            yield batch

    def __repr__(self) -> str:
        return (f"Dataset({str(self.store)!r}: {len(self)} of {self.sweep['frames']} frames complete, "
                f"sweep {self.sweep['name']!r})")


def _read(group, path: str) -> np.ndarray:
    values = group[path][...]
    return np.array(values.tolist(), dtype=str) if values.dtype.kind == "T" else values


def open_dataset(store: str | Path, *, verify: bool = True) -> Dataset:
    """Open a dataset store written by ``slsim dataset render`` (layout: slsim.dataset.store); reads are
    verified against the frames' checksums unless ``verify`` is False."""
    return Dataset(store, verify=verify)
