"""The scene library: every scene in scenes/ builds, renders with both cameras, and its truth lies on its mesh."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from slsim.camera import CameraConfig
from slio.validate import ConfigError
from slio.filters import load_filter_set
from slsim.pipeline import make_frame
from slsim.scene import load_scene, scene_from_dict
from slsim.settings import RenderSettings
from tests.conftest import spec_of

SCENES = sorted((Path(__file__).resolve().parents[2] / "scenes").glob("*.toml"))
TINY = CameraConfig(width_px=96, height_px=72)


def test_the_library_has_the_paper_scenes():
    names = {p.stem for p in SCENES}
    assert {"plane", "calibration", "heart_phantom", "bowel_lumen", "polyp", "liver"} <= names


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
@pytest.mark.parametrize("camera", ["rgb", "ms8"])
def test_scene_renders_and_its_truth_lies_on_the_mesh(variant, projector, path, camera):
    scene = load_scene(path)
    frame = make_frame(spec_of(scene, TINY, load_filter_set(camera), RenderSettings(spp=1), projector=projector))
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


def test_a_mesh_file_is_scaled_rotated_and_moved(tmp_path):
    """A mesh shape: scale, then rotate_deg about the file's axes through its origin (R = Rz Ry Rx),
    then translate_mm, as for the procedural shapes' own poses."""
    box = trimesh.creation.box(extents=(2.0, 4.0, 6.0))
    box.apply_translation([1.0, 0.0, 0.0])
    box.export(tmp_path / "box.ply")
    shape = {"type": "mesh", "file": "box.ply", "scale": 2.0, "rotate_deg": [0.0, 90.0, 0.0],
             "translate_mm": [0.0, 0.0, 100.0], "albedo": 0.5}
    (tmp_path / "scene.toml").write_text("")
    scene = scene_from_dict({"name": "m", "shape": [shape]}, source=str(tmp_path / "scene.toml"))
    vertices = scene.shapes[0].mesh.vertices
    # about y by +90 deg: (x, y, z) -> (z, y, -x); the box's centre (2, 0, 0) after scaling -> (0, 0, -2)
    np.testing.assert_allclose(vertices.mean(axis=0), [0.0, 0.0, 98.0], atol=1e-9)
    np.testing.assert_allclose(np.ptp(vertices, axis=0), [12.0, 8.0, 4.0], atol=1e-9)
    with pytest.raises(ConfigError, match=r"shape\[0\]\.rotate_deg: expected a list of 3 numbers"):
        scene_from_dict({"name": "m", "shape": [{**shape, "rotate_deg": [90.0]}]}, source=str(tmp_path / "s.toml"))


def test_a_scene_pose_moves_every_shape_rigidly_about_its_centre():
    """[pose]: rotate_deg about the camera axes through center_mm (default: the shapes' bounding-box
    centre), then translate_mm; the rig (probe and camera) stays."""
    table = {"name": "p", "shape": [{"type": "plane", "center_mm": [0.0, 0.0, 100.0], "normal": [0.0, 0.0, -1.0],
                                     "size_mm": [40.0, 40.0], "albedo": 0.8}]}
    flat = scene_from_dict(table).shapes[0].mesh.vertices
    posed = scene_from_dict({**table, "pose": {"rotate_deg": [0.0, 30.0, 0.0], "translate_mm": [1.0, 2.0, 3.0]}})
    a = np.radians(30.0)
    rotation = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    centre = np.array([0.0, 0.0, 100.0])
    expected = (flat - centre) @ rotation.T + centre + [1.0, 2.0, 3.0]
    np.testing.assert_allclose(posed.shapes[0].mesh.vertices, expected, atol=1e-9)
    assert posed.rig == scene_from_dict(table).rig
    still = scene_from_dict({**table, "pose": {"rotate_deg": [0.0, 0.0, 0.0]}})
    np.testing.assert_array_equal(still.shapes[0].mesh.vertices, flat)
