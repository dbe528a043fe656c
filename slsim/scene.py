"""Scenes: procedural shapes, their materials and the probe-camera rig, read from TOML.

Coordinates are the camera frame (x right, y down, z forward, mm); the camera sits at the origin.
A scene file (see scenes/plane.toml) holds ``name``, ``description``, an optional ``[rig]`` table,
an optional ``[motion]`` table (respiration), an optional ``[pose]`` table (a rigid move of every
shape: ``rotate_deg`` about the camera's x, y, z axes, R = Rz Ry Rx, through ``center_mm``, by
default the centre of the shapes' bounding box; then ``translate_mm``) and a list of ``[[shape]]``
tables. A shape's ``type``
is one of SHAPE_TYPES: ``plane``, ``sphere``, ``mesh`` (a user file), or a generator of the scene
library (slsim.shapes: ``slab``, ``checkerboard``, ``heart``, ``bowel``, ``polyp``, ``liver``, whose
other fields are the generator's keyword arguments); it is made of a grey paint (``albedo``) or a
tissue (``material``, see slsim.tissue). Every field is validated with an error naming file and field.
"""
from __future__ import annotations

import copy
import inspect
import json
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import trimesh

from slio.validate import ConfigError, as_float, as_int, as_vector, check_keys, read_toml
from slsim import shapes
from slsim.tissue import Material, material_from_value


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
    """One surface: a triangle mesh (camera frame, mm) and what it is made of."""

    name: str
    mesh: trimesh.Trimesh
    material: Material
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
        transform = np.eye(4)
        transform[:3, 3] = self.motion.displacement_mm(time_s)
        return self.transformed(transform)

    def transformed(self, transform: np.ndarray) -> Scene:
        """The scene with every shape moved by the (4, 4) rigid ``transform`` (camera frame, mm); the
        record is kept as it is (it describes the scene before the transform)."""
        moved = []
        for shape in self.shapes:
            mesh = shape.mesh.copy()
            mesh.apply_transform(transform)
            moved.append(Shape(name=shape.name, mesh=mesh, material=shape.material, smooth=shape.smooth))
        return Scene(name=self.name, description=self.description, rig=self.rig, shapes=tuple(moved),
                     record=self.record, motion=self.motion)

    def combined_mesh(self) -> trimesh.Trimesh:
        """All shapes as one mesh; ``face_attributes['shape']`` gives each face's shape index."""
        meshes = [s.mesh for s in self.shapes]
        mesh = trimesh.util.concatenate(meshes)
        mesh.face_attributes["shape"] = np.repeat(np.arange(len(meshes)), [len(m.faces) for m in meshes])
        return mesh


#: Plausibility bound of scene coordinates (camera frame): 10 m, far beyond any endoscopic view, and
#: where float32 vertices (the renderer's) still resolve 1 um.
MAX_SCENE_MM = 1.0e4
MAX_SPHERE_SUBDIVISIONS = 8

#: Fields every [[shape]] table may hold besides its type's own: its name and what it is made of
#: (exactly one of ``albedo``, a grey Lambertian paint, or ``material``, a tissue; see slsim.tissue).
COMMON_KEYS = ("type", "name", "albedo", "material")

#: One part of a shape: (name suffix, mesh, smooth shading, material or None for the shape's own).
Part = tuple[str, trimesh.Trimesh, bool, "Material | None"]


def _keys(table: dict, source: str, field: str, required: tuple, optional: tuple = ()) -> None:
    check_keys(table, source=source, section=field, required=("type", *required),
               optional=(*COMMON_KEYS[1:], *optional))


def _within_scene(values: tuple[float, ...], source: str, field: str) -> tuple[float, ...]:
    """``values`` if every one is within MAX_SCENE_MM of the camera, else ConfigError."""
    if any(abs(v) > MAX_SCENE_MM for v in values):
        raise ConfigError(f"{source}: {field}: expected lengths within {MAX_SCENE_MM:g} mm (an endoscopic scene), "
                          f"got {list(values) if len(values) > 1 else values[0]}")
    return values


def _frame(table: dict, source: str, field: str) -> tuple[np.ndarray, np.ndarray]:
    """centre_mm (3,) and unit normal (3,) of a planar shape's table."""
    centre = np.array(_within_scene(as_vector(table["center_mm"], source=source, field=f"{field}.center_mm", length=3),
                                    source, f"{field}.center_mm"))
    normal = np.array(as_vector(table["normal"], source=source, field=f"{field}.normal", length=3))
    if not np.any(normal):
        raise ConfigError(f"{source}: {field}.normal: expected a non-zero vector, got {normal.tolist()}")
    with np.errstate(over="ignore"):
        overflows = not np.isfinite(np.linalg.norm(normal))
    if overflows:  # huge components: scale before the norm
        normal = normal / np.max(np.abs(normal))
    return centre, normal / np.linalg.norm(normal)


def _size(table: dict, source: str, field: str, key: str = "size_mm") -> tuple[float, float]:
    size = _within_scene(as_vector(table[key], source=source, field=f"{field}.{key}", length=2), source,
                         f"{field}.{key}")
    if min(size) <= 0:
        raise ConfigError(f"{source}: {field}.{key}: expected positive sizes, got {list(size)}")
    return size


def _plane(table: dict, source: str, field: str) -> list[Part]:
    _keys(table, source, field, ("center_mm", "normal", "size_mm"), ("thickness_mm",))
    centre, n = _frame(table, source, field)
    size = _size(table, source, field)
    if "thickness_mm" in table:  # a closed slab (needed for a volumetric medium)
        thickness = as_float(table["thickness_mm"], source=source, field=f"{field}.thickness_mm", minimum=0,
                             strict_min=True, maximum=MAX_SCENE_MM)
        return [("", shapes.slab(center_mm=centre, normal=n, size_mm=size, thickness_mm=thickness), False, None)]
    helper = np.array([0.0, 1.0, 0.0]) if abs(n[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(helper, n)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    corners = np.array([centre + sx * size[0] / 2 * e1 + sy * size[1] / 2 * e2
                        for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    mesh = trimesh.Trimesh(corners, [[0, 1, 2], [0, 2, 3]], process=False)
    if np.dot(mesh.face_normals[0], n) < 0:
        mesh.invert()
    return [("", mesh, False, None)]


def _sphere(table: dict, source: str, field: str) -> list[Part]:
    _keys(table, source, field, ("center_mm", "radius_mm"), ("subdivisions",))
    centre = _within_scene(as_vector(table["center_mm"], source=source, field=f"{field}.center_mm", length=3),
                           source, f"{field}.center_mm")
    radius = as_float(table["radius_mm"], source=source, field=f"{field}.radius_mm", minimum=0, strict_min=True,
                      maximum=MAX_SCENE_MM)
    subdivisions = as_int(table.get("subdivisions", 5), source=source, field=f"{field}.subdivisions", minimum=1)
    if subdivisions > MAX_SPHERE_SUBDIVISIONS:
        raise ConfigError(f"{source}: {field}.subdivisions: expected at most {MAX_SPHERE_SUBDIVISIONS} (an icosphere "
                          f"of 20 x 4^n faces: 1.3 M at 8), got {subdivisions}")
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    mesh.apply_translation(centre)
    return [("", mesh, True, None)]


def _mesh_file(table: dict, source: str, field: str) -> list[Part]:
    """A user's mesh file (PLY, OBJ, STL, ...; path relative to the scene file), camera frame, mm:
    scaled by ``scale``, turned by ``rotate_deg`` (about the file's x, y, z axes through its origin,
    R = Rz Ry Rx), then moved by ``translate_mm``."""
    _keys(table, source, field, ("file",), ("scale", "rotate_deg", "translate_mm", "smooth"))
    path = Path(str(table["file"]))
    if not path.is_absolute():
        path = Path(source).parent / path
    if not path.is_file():
        raise ConfigError(f"{source}: {field}.file: mesh file not found: {path}")
    try:
        raw = trimesh.load_mesh(path, process=False)  # as stored: processing would drop NaN vertices silently
        mesh = trimesh.load_mesh(path, process=True)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ConfigError(f"{source}: {field}.file: cannot read mesh {path} ({exc})") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ConfigError(f"{source}: {field}.file: {path} holds no triangle mesh")
    bad = ~np.isfinite(np.asarray(raw.vertices)).all(axis=1)
    if bad.any():
        raise ConfigError(f"{source}: {field}.file: {path}: vertex {int(np.flatnonzero(bad)[0])} is not finite "
                          f"({int(bad.sum())} of {len(bad)} vertices): expected finite coordinates, mm")
    mesh.apply_scale(as_float(table.get("scale", 1.0), source=source, field=f"{field}.scale", minimum=0,
                              strict_min=True))
    if "rotate_deg" in table:
        rotation = np.eye(4)
        rotation[:3, :3] = shapes.rotation_matrix(as_vector(table["rotate_deg"], source=source,
                                                            field=f"{field}.rotate_deg", length=3))
        mesh.apply_transform(rotation)
    mesh.apply_translation(as_vector(table.get("translate_mm", [0, 0, 0]), source=source,
                                     field=f"{field}.translate_mm", length=3))
    smooth = table.get("smooth", True)
    if not isinstance(smooth, bool):
        raise ConfigError(f"{source}: {field}.smooth: expected true or false, got {smooth!r}")
    return [("", mesh, smooth, None)]


#: The procedural scene library (slsim.shapes): type -> (generator, smooth shading). A [[shape]]
#: table passes its other fields to the generator as keyword arguments (see its docstring).
GENERATED_SHAPES = {
    "slab": (shapes.slab, False),
    "checkerboard": (shapes.checkerboard, False),
    "heart": (shapes.heart_phantom, True),
    "bowel": (shapes.bowel_lumen, True),
    "polyp": (shapes.polyp_on_mucosa, True),
    "liver": (shapes.liver_lobe, True),
}
#: The calibration board's extra fields: its pose from shapes.checkerboard_pose, and the ink's albedo.
CHECKERBOARD_KEYS = ("pose_index", "n_poses", "ink_albedo")
INK_ALBEDO = 0.05  # laser-printed black toner, ~5 % diffuse reflectance (modelled)


def _generated(kind: str) -> Callable[[dict, str, str], list[Part]]:
    generator, smooth = GENERATED_SHAPES[kind]
    arguments = tuple(inspect.signature(generator).parameters)

    def build(table: dict, source: str, field: str) -> list[Part]:
        extra = CHECKERBOARD_KEYS if kind == "checkerboard" else ()
        _keys(table, source, field, (), (*arguments, *extra))
        kwargs = {k: v for k, v in table.items() if k in arguments}
        for key, value in kwargs.items():  # lengths and counts beyond any endoscopic scene, before building it
            numbers = value if isinstance(value, list) else [value]
            if any(isinstance(v, (int, float)) and not isinstance(v, bool) and not abs(v) <= MAX_SCENE_MM
                   for v in numbers):
                raise ConfigError(f"{source}: {field}.{key}: expected finite values within {MAX_SCENE_MM:g}, "
                                  f"got {value!r}")
        try:
            if "pose_index" in table:  # one of the calibration set's standard poses
                fixed = [k for k in ("center_mm", "normal", "rotation_deg") if k in table]
                if fixed:
                    raise ValueError(f"pose_index: sets the board's pose; remove {', '.join(fixed)} (or pose_index)")
                board = {k: kwargs[k] for k in ("squares", "square_mm") if k in kwargs}
                kwargs.update(shapes.checkerboard_pose(index=table["pose_index"], n_poses=table.get("n_poses", 8),
                                                       **board))
            mesh = generator(**kwargs)
        except (TypeError, ValueError) as exc:  # the generators' messages start with the argument's name
            raise ConfigError(f"{source}: {field}.{exc}") from exc
        if kind != "checkerboard":
            return [("", mesh, smooth, None)]
        ink_albedo = as_float(table.get("ink_albedo", INK_ALBEDO), source=source, field=f"{field}.ink_albedo",
                              minimum=0, maximum=1)
        white, ink = mesh
        return [("", white, False, None), (".ink", ink, False, Material(albedo=ink_albedo))]

    return build


#: Shape builders by ``type``: (table, file, field) -> parts.
SHAPE_TYPES: dict[str, Callable[[dict, str, str], list[Part]]] = {
    "plane": _plane,
    "sphere": _sphere,
    "mesh": _mesh_file,
    **{kind: _generated(kind) for kind in GENERATED_SHAPES},
}


def _shape_material(table: dict, source: str, field: str) -> Material:
    if ("albedo" in table) == ("material" in table):
        raise ConfigError(f"{source}: {field}: expected exactly one of 'albedo' (grey paint, 0..1) or "
                          f"'material' (a tissue preset), got {'both' if 'albedo' in table else 'neither'}")
    if "albedo" in table:
        return Material(albedo=as_float(table["albedo"], source=source, field=f"{field}.albedo", minimum=0,
                                        maximum=1))
    return material_from_value(table["material"], source=source, field=f"{field}.material")


def scene_from_dict(data: dict[str, Any], *, source: str = "<scene>") -> Scene:
    """Validate a parsed scene table and build it. ``source`` names the file in error messages."""
    check_keys(data, source=source, section="", required=("name", "shape"),
               optional=("description", "rig", "motion", "pose"))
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
        parts = SHAPE_TYPES[table["type"]](table, source, field)
        material = _shape_material(table, source, field)
        name = str(table.get("name", f"{table['type']}{i}"))
        for suffix, mesh, smooth, part_material in parts:
            reach = float(np.max(np.abs(mesh.vertices))) if len(mesh.vertices) else 0.0
            if not reach <= MAX_SCENE_MM:  # also NaN
                raise ConfigError(f"{source}: {field}: the shape reaches {reach:.3g} mm from the camera: expected "
                                  f"a scene within {MAX_SCENE_MM:g} mm (an endoscopic scene; larger coordinates "
                                  f"overflow the renderer's float32 geometry)")
            part_material = part_material or material
            if part_material.needs_medium and not mesh.is_watertight:
                raise ConfigError(f"{source}: {field}: subsurface 'volumetric' puts a medium inside the shape and "
                                  f"needs a closed (watertight) mesh; this {table['type']} is open (give it a "
                                  "thickness / use a closed shape, or use subsurface = 'diffusion')")
            shapes.append(Shape(name=name + suffix, mesh=mesh, material=part_material, smooth=smooth))
    scene = Scene(name=str(data["name"]), description=str(data.get("description", "")), rig=rig,
                  shapes=tuple(shapes), record=copy.deepcopy(data), motion=_motion(data.get("motion"), source))
    scene = _posed(scene, data.get("pose"), source)
    nearest_z = max(float(s.mesh.vertices[:, 2].max()) for s in scene.shapes)
    if nearest_z <= 0:
        raise ConfigError(f"{source}: shape: every shape lies behind the camera (largest z {nearest_z:g} mm): "
                          f"expected a surface in front of it (the camera looks along +z)")
    return scene


def _posed(scene: Scene, table: dict | None, source: str) -> Scene:
    """The scene with every shape moved by its ``[pose]`` table (module docstring); itself without one."""
    if table is None:
        return scene
    check_keys(table, source=source, section="pose", required=(), optional=("rotate_deg", "center_mm", "translate_mm"))
    rotate = as_vector(table.get("rotate_deg", [0.0, 0.0, 0.0]), source=source, field="pose.rotate_deg", length=3)
    shift = as_vector(table.get("translate_mm", [0.0, 0.0, 0.0]), source=source, field="pose.translate_mm", length=3)
    if not any(rotate) and not any(shift):
        return scene
    centre = (np.asarray(as_vector(table["center_mm"], source=source, field="pose.center_mm", length=3))
              if "center_mm" in table else scene.combined_mesh().bounds.mean(axis=0))
    transform = np.eye(4)
    transform[:3, :3] = shapes.rotation_matrix(rotate)
    transform[:3, 3] = centre - transform[:3, :3] @ centre + np.asarray(shift, dtype=np.float64)
    return scene.transformed(transform)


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
    return scene_from_dict(read_toml(path, what="scene file"), source=str(path))


def _absolute_mesh_files(table: dict, source: str) -> dict:
    """``table`` with every mesh shape's ``file`` as an absolute path (relative paths are the scene file's)."""
    out = copy.deepcopy(table)
    for shape in out.get("shape", []) if isinstance(out.get("shape"), list) else []:
        if isinstance(shape, dict) and shape.get("type") == "mesh" and isinstance(shape.get("file"), str):
            path = Path(shape["file"])
            shape["file"] = str(path if path.is_absolute() else (Path(source).parent / path).resolve())
    return out


def load_scene_table(scene: str | Path | dict, *, source: str | None = None) -> dict:
    """A scene file (or a parsed table from ``source``) as a self-contained, validated table: what a
    frame specification holds (mesh files as absolute paths). Raises ConfigError naming file and field."""
    if isinstance(scene, dict):
        source = source or "<scene>"
        table = _absolute_mesh_files(scene, source)
    else:
        source = str(scene)
        table = _absolute_mesh_files(read_toml(scene, what="scene file"), source)
    built_scene(table, source=source)
    return table


_BUILT: OrderedDict[str, Scene] = OrderedDict()  # the last few scenes built, by their table


def built_scene(table: dict, *, source: str = "<scene>") -> Scene:
    """``scene_from_dict(table)``, the last few kept (by the table's content; ``source`` names it in
    errors when it is built): a scene that is checked and then rendered, or a stream of frames of one
    scene, builds its meshes once. The Scene is shared: do not modify it."""
    key = json.dumps(table, sort_keys=True, default=str)
    if key not in _BUILT:
        _BUILT[key] = scene_from_dict(table, source=source)
        while len(_BUILT) > 4:
            _BUILT.popitem(last=False)
    _BUILT.move_to_end(key)
    return _BUILT[key]
