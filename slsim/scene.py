"""Scenes: procedural shapes, their materials and the probe-camera rig, read from TOML.

Coordinates are the camera frame (x right, y down, z forward, mm); the camera sits at the origin.
A scene file (see scenes/plane.toml) holds ``name``, ``description``, an optional ``[rig]`` table,
an optional ``[motion]`` table (respiration) and a list of ``[[shape]]`` tables. Every field is
validated with an error naming file and field.
"""
from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import trimesh

from slsim.config import ConfigError, as_float, as_int, as_vector, check_keys


@dataclass(frozen=True)
class Rig:
    """Pose of the projector in the camera frame (paper: baseline ~5 cm, probe-camera angle 10-15 deg)."""

    projector_position_mm: tuple[float, float, float] = (50.0, 0.0, 0.0)
    projector_toe_in_deg: float = 12.5   # rotation about camera y, turning the probe towards the camera axis
    projector_roll_deg: float = 0.0      # rotation of the spot pattern about the probe axis

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) camera-from-projector rotation: columns are the projector's x, y, z axes."""
        a, r = np.radians(self.projector_toe_in_deg), np.radians(self.projector_roll_deg)
        yaw = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
        roll = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
        return yaw @ roll

    @property
    def centre_mm(self) -> np.ndarray:
        return np.asarray(self.projector_position_mm, dtype=np.float64)


@dataclass(frozen=True)
class Motion:
    """Periodic motion of the tissue (e.g. respiration): d(t) = amplitude sin(2 pi t / period + phase).

    The probe and camera stay fixed; every shape is translated by d(t). Frames of a sequential
    (filter-wheel) stack are taken at different t, so the stack is misregistered as a real one is.
    """

    amplitude_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    period_s: float = 4.0      # ~15 breaths per minute
    phase_deg: float = 0.0

    def displacement_mm(self, time_s: float) -> np.ndarray:
        """(3,) displacement at ``time_s``, camera frame, mm."""
        phase = 2 * np.pi * time_s / self.period_s + np.radians(self.phase_deg)
        return np.asarray(self.amplitude_mm, dtype=np.float64) * np.sin(phase)


@dataclass(frozen=True, eq=False)
class Shape:
    """One surface: a triangle mesh (camera frame, mm) and its Lambertian albedo (0..1, grey)."""

    name: str
    mesh: trimesh.Trimesh
    albedo: float
    smooth: bool  # interpolate vertex normals when shading (curved shapes)


@dataclass(frozen=True, eq=False)
class Scene:
    name: str
    description: str
    rig: Rig
    shapes: tuple[Shape, ...]
    record: dict  # the validated TOML content, enough to rebuild the scene (stored in each frame)
    motion: Motion | None = None

    def at_time(self, time_s: float) -> Scene:
        """The scene with its shapes moved by the motion at ``time_s`` (itself when static)."""
        if self.motion is None:
            return self
        offset = self.motion.displacement_mm(time_s)
        moved = []
        for shape in self.shapes:
            mesh = shape.mesh.copy()
            mesh.apply_translation(offset)
            moved.append(Shape(name=shape.name, mesh=mesh, albedo=shape.albedo, smooth=shape.smooth))
        return Scene(name=self.name, description=self.description, rig=self.rig, shapes=tuple(moved),
                     record=self.record, motion=self.motion)

    def combined_mesh(self) -> trimesh.Trimesh:
        """All shapes as one mesh; ``face_attributes['shape']`` gives each face's shape index."""
        meshes = [s.mesh for s in self.shapes]
        mesh = trimesh.util.concatenate(meshes)
        mesh.face_attributes["shape"] = np.repeat(np.arange(len(meshes)), [len(m.faces) for m in meshes])
        return mesh


def _plane(table: dict, source: str, field: str) -> tuple[trimesh.Trimesh, bool]:
    check_keys(table, source=source, section=field, required=("type", "center_mm", "normal", "size_mm", "albedo"),
               optional=("name",))
    centre = np.array(as_vector(table["center_mm"], source=source, field=f"{field}.center_mm", length=3))
    normal = np.array(as_vector(table["normal"], source=source, field=f"{field}.normal", length=3))
    size = as_vector(table["size_mm"], source=source, field=f"{field}.size_mm", length=2)
    if np.linalg.norm(normal) == 0 or min(size) <= 0:
        raise ConfigError(f"{source}: {field}: expected a non-zero normal and positive size_mm")
    n = normal / np.linalg.norm(normal)
    helper = np.array([0.0, 1.0, 0.0]) if abs(n[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(helper, n)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    corners = np.array([centre + sx * size[0] / 2 * e1 + sy * size[1] / 2 * e2
                        for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    mesh = trimesh.Trimesh(corners, [[0, 1, 2], [0, 2, 3]], process=False)
    if np.dot(mesh.face_normals[0], n) < 0:
        mesh.invert()
    return mesh, False


def _sphere(table: dict, source: str, field: str) -> tuple[trimesh.Trimesh, bool]:
    check_keys(table, source=source, section=field, required=("type", "center_mm", "radius_mm", "albedo"),
               optional=("name", "subdivisions"))
    centre = as_vector(table["center_mm"], source=source, field=f"{field}.center_mm", length=3)
    radius = as_float(table["radius_mm"], source=source, field=f"{field}.radius_mm", minimum=0, strict_min=True)
    subdivisions = as_int(table.get("subdivisions", 5), source=source, field=f"{field}.subdivisions", minimum=1)
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    mesh.apply_translation(centre)
    return mesh, True


#: Shape builders by ``type``: (table, file, field) -> (mesh, smooth shading).
SHAPE_TYPES: dict[str, Callable[[dict, str, str], tuple[trimesh.Trimesh, bool]]] = {
    "plane": _plane,
    "sphere": _sphere,
}


def scene_from_dict(data: dict[str, Any], *, source: str = "<scene>") -> Scene:
    """Validate a parsed scene table and build it. ``source`` names the file in error messages."""
    check_keys(data, source=source, section="", required=("name", "shape"),
               optional=("description", "rig", "motion"))
    rig_table = data.get("rig", {})
    check_keys(rig_table, source=source, section="rig", required=(),
               optional=("projector_position_mm", "projector_toe_in_deg", "projector_roll_deg"))
    defaults = Rig()
    rig = Rig(
        projector_position_mm=as_vector(rig_table.get("projector_position_mm", defaults.projector_position_mm),
                                        source=source, field="rig.projector_position_mm", length=3),
        projector_toe_in_deg=as_float(rig_table.get("projector_toe_in_deg", defaults.projector_toe_in_deg),
                                      source=source, field="rig.projector_toe_in_deg", minimum=-45, maximum=45),
        projector_roll_deg=as_float(rig_table.get("projector_roll_deg", defaults.projector_roll_deg),
                                    source=source, field="rig.projector_roll_deg"),
    )
    tables = data["shape"]
    if not isinstance(tables, list) or not tables:
        raise ConfigError(f"{source}: shape: expected at least one [[shape]] table, got {tables!r}")
    shapes = []
    for i, table in enumerate(tables):
        field = f"shape[{i}]"
        if not isinstance(table, dict) or table.get("type") not in SHAPE_TYPES:
            got = table.get("type") if isinstance(table, dict) else table
            raise ConfigError(f"{source}: {field}.type: expected one of {', '.join(SHAPE_TYPES)}, got {got!r}")
        mesh, smooth = SHAPE_TYPES[table["type"]](table, source, field)
        albedo = as_float(table["albedo"], source=source, field=f"{field}.albedo", minimum=0, maximum=1)
        shapes.append(Shape(name=str(table.get("name", f"{table['type']}{i}")), mesh=mesh, albedo=albedo,
                            smooth=smooth))
    return Scene(name=str(data["name"]), description=str(data.get("description", "")), rig=rig,
                 shapes=tuple(shapes), record=copy.deepcopy(data), motion=_motion(data.get("motion"), source))


def _motion(table: dict | None, source: str) -> Motion | None:
    if table is None:
        return None
    check_keys(table, source=source, section="motion", required=("amplitude_mm", "period_s"),
               optional=("phase_deg",))
    return Motion(amplitude_mm=as_vector(table["amplitude_mm"], source=source, field="motion.amplitude_mm", length=3),
                  period_s=as_float(table["period_s"], source=source, field="motion.period_s", minimum=0,
                                    strict_min=True),
                  phase_deg=as_float(table.get("phase_deg", 0.0), source=source, field="motion.phase_deg"))


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene TOML file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: scene file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from exc
    return scene_from_dict(data, source=str(path))
