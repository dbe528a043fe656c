"""Verifying a store: every array and attribute of every frame against its checksums and the manifest."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from slsim.dataset.store import check_codecs, check_frame, dataset_attributes, frame_name, read_attributes

@dataclass(frozen=True)
class VerifyReport:
    """``verify``: what was checked, and every problem by frame name."""

    frames_total: int
    complete: int
    failed: dict[str, str]                                    # name -> recorded error
    missing: tuple[str, ...]                                  # neither complete nor failed
    mismatched: dict[str, str] = field(default_factory=dict)  # name -> what differs
    leftovers: tuple[str, ...] = ()                           # partial/ entries (an interrupted run)

    @property
    def ok(self) -> bool:
        """No frame missing, no checksum mismatch (recorded failures are not errors of the store)."""
        return not self.missing and not self.mismatched


def verify(store: str | Path) -> VerifyReport:
    """Recompute the checksum of every array (and the attributes) of every frame and compare them
    with the frame's own record and the manifest; report missing frames."""
    import zarr

    store = Path(store)
    attrs = dataset_attributes(store)
    check_codecs(store)
    frames_total = attrs["sweep"]["frames"]
    manifest = (attrs.get("manifest") or {}).get("frames", {})
    root = zarr.open_group(store, mode="r")
    failed, missing, mismatched, complete = {}, [], {}, 0
    names = {frame_name(i, frames_total) for i in range(frames_total)}
    for index in range(frames_total):
        name = frame_name(index, frames_total)
        if (store / "frames" / name).is_dir():
            problem = check_frame(root, store, name, manifest.get(name))
            if problem:
                mismatched[name] = problem
            else:
                complete += 1
        elif (store / "failed" / name).is_dir():
            failed[name] = read_attributes(store / "failed" / name)["error"]
        else:
            missing.append(name)
    for stray in sorted(p.name for p in (store / "frames").iterdir() if p.is_dir() and p.name not in names):
        mismatched[stray] = "not a frame of this sweep"
    leftovers = tuple(sorted(p.name for p in (store / "partial").iterdir() if p.name != "zarr.json"))
    return VerifyReport(frames_total=frames_total, complete=complete, failed=failed, missing=tuple(missing),
                        mismatched=mismatched, leftovers=leftovers)
