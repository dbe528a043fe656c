"""The scene library: every scene in scenes/ builds, renders with both cameras, and its truth lies on its mesh."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from slsim.camera import CameraConfig
from slsim.config import ConfigError
from slsim.filters import load_filter_set
from slsim.pipeline import make_frame
from slsim.scene import load_scene, scene_from_dict
from slsim.settings import RenderSettings

SCENES = sorted((Path(__file__).resolve().parents[1] / "scenes").glob("*.toml"))
TINY = CameraConfig(width_px=96, height_px=72)


def test_the_library_has_the_paper_scenes():
    names = {p.stem for p in SCENES}
    assert {"plane", "calibration", "heart_phantom", "bowel_lumen", "polyp", "liver"} <= names


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
@pytest.mark.parametrize("camera", ["rgb", "ms8"])
def test_scene_renders_and_its_truth_lies_on_the_mesh(variant, projector, path, camera):
    scene = load_scene(path)
    frame = make_frame(scene, TINY, load_filter_set(camera), projector, RenderSettings(spp=1))
    assert np.all(np.isfinite(frame.image)) and frame.image.max() > 0
    assert frame.visible.sum() >= 40  # the spot pattern falls on the surface the camera sees
    mesh = scene.combined_mesh()
    hits = np.column_stack([frame.spots[k] for k in ("x_mm", "y_mm", "z_mm")])[frame.visible]
    _, distance, _ = trimesh.proximity.closest_point(mesh, hits)
    assert distance.max() < 1e-3  # the acceptance: truth points on the exported mesh within 1e-3 mm


def test_volumetric_needs_a_closed_mesh():
    open_plane = {"name": "p", "shape": [{"type": "plane", "center_mm": [0, 0, 100], "normal": [0, 0, -1],
                                          "size_mm": [100, 100],
                                          "material": {"preset": "liver", "subsurface": "volumetric"}}]}
    with pytest.raises(ConfigError, match=r"t.toml: shape\[0\]: subsurface 'volumetric' .* \(watertight\)"):
        scene_from_dict(open_plane, source="t.toml")
    open_plane["shape"][0]["thickness_mm"] = 20.0  # a closed slab is fine
    assert scene_from_dict(open_plane, source="t.toml").shapes[0].mesh.is_watertight


def test_mesh_files_and_generator_arguments_are_checked(tmp_path):
    missing = {"name": "m", "shape": [{"type": "mesh", "file": "nowhere.ply", "albedo": 0.5}]}
    with pytest.raises(ConfigError, match=r"shape\[0\].file: mesh file not found: .*nowhere.ply"):
        scene_from_dict(missing, source=str(tmp_path / "s.toml"))
    trimesh.creation.icosphere(radius=10).export(tmp_path / "ball.ply")
    ok = {"name": "m", "shape": [{"type": "mesh", "file": "ball.ply", "translate_mm": [0, 0, 100],
                                  "material": {"preset": "liver", "subsurface": "volumetric"}}]}
    assert scene_from_dict(ok, source=str(tmp_path / "s.toml")).shapes[0].mesh.bounds[0, 2] == pytest.approx(90.0)
    bad = {"name": "h", "shape": [{"type": "heart", "size_mm": -5.0, "albedo": 0.5}]}
    with pytest.raises(ConfigError, match=r"s.toml: shape\[0\].size_mm"):
        scene_from_dict(bad, source="s.toml")
    both = {"name": "h", "shape": [{"type": "heart", "albedo": 0.5, "material": "liver"}]}
    with pytest.raises(ConfigError, match="exactly one of 'albedo'"):
        scene_from_dict(both, source="s.toml")
