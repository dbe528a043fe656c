"""Shared fixtures: the Mitsuba variant (once per session) and small rendered frames; damaged archives."""
from __future__ import annotations

import zipfile
from pathlib import Path

import pytest

from slio.filters import load_filter_set
from slsim.camera import CameraConfig
from slsim.projector import Projector
from slsim.scene import scene_from_dict

#: the provenance header a filter or data CSV must start with (slio.datafile), for files the tests write
CSV_PROVENANCE = "# source: test\n# units: transmission, fraction 0-1\n# licence: CC0-1.0\n# kind: measured\n"

# 256 x 192 keeps the 60 deg field of view: spots are ~3 px in radius, enough for sub-pixel tests.
SMALL_CAMERA = CameraConfig(width_px=256, height_px=192)


def image_moments(plane):
    """(total, centroid (u, v), variance along u, variance along v) of a 2-D image, in float64."""
    import numpy as np

    v, u = np.mgrid[0:plane.shape[0], 0:plane.shape[1]]
    p = plane.astype(np.float64)
    total = p.sum()
    cu, cv = (p * u).sum() / total, (p * v).sum() / total
    return total, (cu, cv), (p * (u - cu) ** 2).sum() / total, (p * (v - cv) ** 2).sum() / total


def spec_of(scene, camera, filter_set, settings, *, projector=None, sensor=None, **fields):
    """The slsim FrameSpec of a built Scene (its table), a CameraConfig, a FilterSet and RenderSettings."""
    from slsim.spec import FrameSpec

    return FrameSpec(scene=scene.record, camera=camera, filter_set=filter_set.record, render=settings, sensor=sensor,
                     **({} if projector is None else {"probe": projector.config}), **fields)


def damage_npz(npz: Path, how: str, member: str | None = None) -> None:
    """Damage an .npz archive in place: "truncated" (its second half cut off, as by a full disk or an
    interrupted copy) or "corrupted" (64 bytes inside ``member``'s compressed data inverted, as by a bad
    disk block: the archive opens, that member fails to inflate or its CRC does not match)."""
    data = bytearray(npz.read_bytes())
    if how == "truncated":
        npz.write_bytes(bytes(data[:len(data) // 2]))
        return
    with zipfile.ZipFile(npz) as archive:
        info = archive.getinfo(f"{member}.npy")
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra) + 200  # past the local header
    assert start + 64 < info.header_offset + info.compress_size
    data[start:start + 64] = bytes(b ^ 0xFF for b in data[start:start + 64])
    npz.write_bytes(bytes(data))


def slbench_refused(capsys, argv, *needles: str, nothing_at: tuple[Path, ...] = ()) -> str:
    """Run ``slbench ARGV``: exit 2, exactly one stderr line ``slbench: error: ...`` (besides the
    progress line) holding every needle, and none of ``nothing_at`` written nor a hidden sibling of
    it left. Returns the line."""
    from slbench.cli import main

    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and not ln.lstrip().startswith("[")]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("slbench: error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    for out in nothing_at:
        assert not out.exists()
        assert not [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
    return lines[0]


def plane_scene(*, tilt_deg: float = 0.0, z_mm: float = 100.0, albedo: float = 0.8):
    """A plane through (0, 0, z), its normal tilted about the camera y axis by ``tilt_deg``."""
    import numpy as np

    t = np.radians(tilt_deg)
    return scene_from_dict({
        "name": "test-plane",
        "shape": [{"type": "plane", "center_mm": [0.0, 0.0, z_mm], "normal": [float(np.sin(t)), 0.0, -float(np.cos(t))],
                   "size_mm": [400.0, 400.0], "albedo": albedo}],
    }, source="test-plane")


@pytest.fixture(scope="session")
def variant() -> str:
    from slsim import backend

    return backend.select_variant()


@pytest.fixture(scope="session")
def projector() -> Projector:
    return Projector()


@pytest.fixture(scope="session")
def ms8():
    """The 8-band set on the simulator's wavelength grid (as the renderer and the sensor take it)."""
    from slsim.grid import on_grid

    return on_grid(load_filter_set("ms8"))
