"""Shared fixtures: the Mitsuba variant (once per session) and small rendered frames."""
from __future__ import annotations

import pytest

from slsim.camera import CameraConfig
from slsim.filters import load_filter_set
from slsim.projector import Projector
from slsim.scene import scene_from_dict

# 256 x 192 keeps the 60 deg field of view: spots are ~3 px in radius, enough for sub-pixel tests.
SMALL_CAMERA = CameraConfig(width_px=256, height_px=192)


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
    return load_filter_set("ms8")
