"""Benchmark suites: what to render, decode and score, read from TOML (see benchmarks/suites/).

A suite file::

    name = "ci"
    cameras = ["rgb", "ms8"]            # rgb, ms8, equal:N[:FWHM_NM], or filter files (relative to the suite file)
    sensor = "icx204_endoscope"         # a camera in cameras/ or a camera TOML; "none": noise-free radiance
    sensor_set = { read_noise_e = 24.0 }     # optional slsim.sensor.SensorConfig fields overriding the sensor's
    exposure_ms = 10.0                  # optional; default auto-exposure
    probe = "paper"                     # optional: a probe in probes/ or a probe TOML file (default the paper's)
    probe_set = { transmission_spread = 0.0 }   # optional slsim.projector.ProjectorConfig fields overriding the probe's
    optics_set = { defocus = false }    # optional slsim.optics.OpticsConfig fields overriding the sensor camera's
    capture = { mode = "sequential" }   # optional slsim.settings.CaptureSettings fields (default: auto)
    render = { max_depth = 4 }          # optional slsim.settings.RenderSettings fields but spp and seed
    spp = 4
    width_px = 320                      # optional; default the sensor camera's (1024 x 768)
    height_px = 240
    methods = ["fast"]                  # decoders (slrecon.decode.DECODE_METHODS: ncut, fast, ncut_components, paper)
    seeds = [0]
    manual = true                       # also score "manual" decoding (the truth correspondences)
    identify = { colour_floor_rad = 0.01 }   # optional slrecon.identify.IdentifyOptions fields for the decoder
    calibration = "../calibrations/heart_realistic_ms8.json"   # optional, see below

    [tolerance]                         # optional, slbench compare's per-metric gates (slbench.compare)
    sen_i = 0.01

    [[scene]]
    file = "../../scenes/heart_phantom.toml"
    name = "heart_phantom"              # optional; default the scene's own name
    set = { "shape[0].material.preset" = "liver" }   # optional field overrides by dotted path
    [[scene.pose]]                      # optional; default one pose, the scene as it is
    name = "yaw10"
    rotate_deg = [0.0, 10.0, 0.0]       # about the camera's x, y, z axes (R = Rz Ry Rx), through center_mm
    center_mm = [25.0, 0.0, 130.0]      # optional; default the centre of the scene's bounding box
    translate_mm = [0.0, 0.0, 0.0]      # applied after the rotation
    set = { "rig.projector_roll_deg" = 5.0 }          # per-pose overrides

``calibration`` (optional): a calibration file (the format ``slrecon calibrate`` writes, slio.calibration;
relative to the suite file) used for every camera, or a table camera label -> file (``{ ms8 = "a.json",
rgb = "b.json" }``, every camera of the suite named, by slbench.suite.camera_label). When given, every
frame is decoded (the epipolar test of identification, the reference pattern) and reconstructed with
that calibration instead of the frame's true one (the paper's situation: an estimated calibration);
the surface error is still measured against the frame's ground-truth mesh (after ICP, and at the
true pose), and the wavelength truth of Fig. 3 is still the frame's. The file must exist, parse, and
fit the suite's image size (``CalibrationData.check_image_size``). Its file name and sha256 are
recorded in the results (``Suite.to_dict``: "calibration"), and ``slbench compare`` refuses results
of different calibrations (slbench.compare). Without it each frame's true calibration is used.

Every error names the file and the field (slio.validate.ConfigError). Scene and pose names name the
frames' cache directories (slbench.run.cache_name): letters, digits, ``_``, ``-``, ``+`` and ``.``
only (``+``: "dz+25"), no leading dot, at most 64 characters (``check_name``), so that no name
reaches outside the cache.
"""
from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from slio.errors import InputError
from slio.validate import ConfigError, as_float, as_int, as_vector, check_keys, read_toml, typed_fields
from slrecon.decode import DECODE_METHODS

__all__ = ["Pose", "SceneSpec", "Suite", "load_suite", "suite_from_table", "apply_overrides", "camera_label",
           "check_name"]

_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")
#: a scene or pose name: one path component that is neither hidden nor a parent (module docstring)
_NAME = re.compile(r"[A-Za-z0-9_+-][A-Za-z0-9_.+-]{0,63}")


def check_name(name: str, *, where: str) -> str:
    """``name`` if it may name a cache directory (module docstring), else ConfigError naming ``where``."""
    if not isinstance(name, str) or _NAME.fullmatch(name) is None:
        raise ConfigError(f"{where}: expected a name of letters, digits, _, -, + and . (no leading dot, at most 64 "
                          f"characters: it names the frames' cache directories), got {name!r}")
    return name


@dataclass(frozen=True)
class Pose:
    """A rigid move of the scene's shapes (rotate_deg (3,) about the camera axes through center_mm
    (3,) mm, None: the bounding-box centre; then translate_mm (3,)) plus dotted-path field overrides."""

    name: str = "as_is"
    rotate_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    center_mm: tuple[float, float, float] | None = None
    translate_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    overrides: tuple[tuple[str, Any], ...] = ()

    def scene_pose(self) -> dict | None:
        """The rigid move as a scene's ``[pose]`` table (slsim.scene), None when it moves nothing."""
        if not any(self.rotate_deg) and not any(self.translate_mm):
            return None
        table = {"rotate_deg": list(self.rotate_deg), "translate_mm": list(self.translate_mm)}
        if self.center_mm is not None:
            table["center_mm"] = list(self.center_mm)
        return table

    def to_dict(self) -> dict:
        return {"name": self.name, "rotate_deg": list(self.rotate_deg),
                "center_mm": None if self.center_mm is None else list(self.center_mm),
                "translate_mm": list(self.translate_mm), "set": dict(self.overrides)}


@dataclass(frozen=True)
class SceneSpec:
    """One scene file with its overrides and poses; ``table`` is the scene TOML with the overrides applied."""

    file: Path
    name: str
    table: dict = field(repr=False)
    poses: tuple[Pose, ...]


@dataclass(frozen=True)
class Suite:
    name: str
    source: Path
    scenes: tuple[SceneSpec, ...]
    cameras: tuple[str, ...]
    sensor: str | None
    exposure_ms: float | None
    spp: int
    width_px: int | None
    height_px: int | None
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    manual: bool = True
    tolerance: tuple[tuple[str, str], ...] = ()
    identify: tuple[tuple[str, Any], ...] = ()
    sensor_set: tuple[tuple[str, Any], ...] = ()
    probe: str | None = None
    probe_set: tuple[tuple[str, Any], ...] = ()
    optics_set: tuple[tuple[str, Any], ...] = ()
    capture: tuple[tuple[str, Any], ...] = ()
    render: tuple[tuple[str, Any], ...] = ()
    #: (camera label, calibration file path, its sha256) per camera; () = each frame's true calibration
    calibration: tuple[tuple[str, str, str], ...] = ()

    def calibration_for(self, camera: str):
        """The slrecon calibration (slrecon.geometry.Calibration) the suite gives ``camera`` (a spec of
        ``cameras``), or None: the frame's true calibration."""
        from slrecon.geometry import load_calibration

        for label, file, _ in self.calibration:
            if label == camera_label(camera):
                return load_calibration(file)
        return None

    def sensor_config(self):
        """slsim.sensor.SensorConfig of ``sensor`` with the ``sensor_set`` fields (None: no sensor)."""
        from dataclasses import replace

        from slsim.sensor import load_sensor

        if self.sensor is None:
            return None
        try:
            return replace(load_sensor(self.sensor), **dict(self.sensor_set))
        except InputError as exc:
            raise ConfigError(f"{self.source}: sensor_set: {exc}") from None

    def probe_config(self):
        """The probe of the frames: ``probe`` (None: the paper's) with the ``probe_set`` fields, as a
        slsim.projector.ProjectorConfig; without probe_set the name or file itself (``probe``)."""
        from dataclasses import replace

        from slsim.projector import load_probe

        if not self.probe_set:
            return self.probe
        try:
            return replace(load_probe(self.probe or "paper"), **dict(self.probe_set))
        except InputError as exc:
            raise ConfigError(f"{self.source}: probe_set: {exc}") from None

    def identify_options(self):
        """slrecon.identify.IdentifyOptions with the suite's ``identify`` fields (None: the decoder's defaults)."""
        from slrecon.identify import IdentifyOptions

        return IdentifyOptions(**dict(self.identify)) if self.identify else None

    @property
    def n_frames(self) -> int:
        return sum(len(s.poses) for s in self.scenes) * len(self.cameras) * len(self.seeds)

    def to_dict(self) -> dict:
        return {"name": self.name, "source": str(self.source), "cameras": list(self.cameras), "sensor": self.sensor,
                "exposure_ms": self.exposure_ms, "spp": self.spp, "width_px": self.width_px,
                "height_px": self.height_px, "methods": list(self.methods), "seeds": list(self.seeds),
                "manual": self.manual, "tolerance": dict(self.tolerance), "identify": dict(self.identify),
                "sensor_set": dict(self.sensor_set), "probe": self.probe,
                **({"probe_set": dict(self.probe_set)} if self.probe_set else {}),
                **({"optics_set": dict(self.optics_set)} if self.optics_set else {}), "capture": dict(self.capture),
                "render": dict(self.render),
                "calibration": None if not self.calibration else
                {label: {"file": Path(file).name, "sha256": digest} for label, file, digest in self.calibration},
                "scenes": [{"file": str(s.file), "name": s.name, "poses": [p.to_dict() for p in s.poses]}
                           for s in self.scenes]}


def apply_overrides(table: dict, overrides, *, source: str, field: str) -> dict:
    """A deep copy of ``table`` with each (dotted path, value) of ``overrides`` set, e.g.
    ``shape[0].material.preset``; a missing intermediate table is created, a missing list item is an error."""
    out = copy.deepcopy(table)
    for path, value in overrides:
        where = f"{source}: {field}.{path!r}"
        parts = path.split(".")
        node: Any = out
        for depth, part in enumerate(parts):
            m = _TOKEN.fullmatch(part)
            if m is None:
                raise ConfigError(f"{where}: expected a dotted path like shape[0].material.preset")
            key, indices = m.group(1), [int(i) for i in re.findall(r"\d+", m.group(2))]
            last = depth == len(parts) - 1
            if not isinstance(node, dict):
                raise ConfigError(f"{where}: {'.'.join(parts[:depth])} is not a table")
            if last and not indices:
                node[key] = copy.deepcopy(value)
                break
            node = node.setdefault(key, {} if not indices else [])
            for j, i in enumerate(indices):
                if not isinstance(node, list) or i >= len(node):
                    raise ConfigError(f"{where}: {key}{''.join(f'[{k}]' for k in indices[:j + 1])}: no such item")
                if last and j == len(indices) - 1:
                    node[i] = copy.deepcopy(value)
                else:
                    node = node[i]
    return out


def _str_list(data: dict, key: str, *, source: str, allowed: tuple[str, ...] | None = None) -> tuple[str, ...]:
    value = data[key]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{source}: {key}: expected a non-empty list of strings, got {value!r}")
    for v in value:
        if allowed is not None and v not in allowed:
            raise ConfigError(f"{source}: {key}: expected one of {', '.join(allowed)}, got {v!r}")
    return tuple(value)


def _overrides(value: Any, *, source: str, field: str) -> tuple[tuple[str, Any], ...]:
    if not isinstance(value, dict):
        raise ConfigError(f"{source}: {field}: expected a table of dotted path = value, got {value!r}")
    return tuple(value.items())


def _pose(table: dict, *, source: str, field: str) -> Pose:
    check_keys(table, source=source, section=field, required=(),
               optional=("name", "rotate_deg", "center_mm", "translate_mm", "set"))
    vec = {k: as_vector(table[k], source=source, field=f"{field}.{k}", length=3)
           for k in ("rotate_deg", "center_mm", "translate_mm") if k in table}
    name = table.get("name", "_".join(f"{v:g}" for v in vec.get("rotate_deg", ())) or "as_is")
    check_name(name, where=f"{source}: {field}.name")
    return Pose(name=name, overrides=_overrides(table.get("set", {}), source=source, field=f"{field}.set"), **vec)


def _scene(table: dict, *, source: Path, field: str) -> SceneSpec:
    from slsim.scene import scene_from_dict

    src = str(source)
    check_keys(table, source=src, section=field, required=("file",), optional=("name", "set", "pose"))
    path = Path(str(table["file"]))
    path = path if path.is_absolute() else (source.parent / path)
    data = read_toml(path, what="scene file", where=f"{src}: {field}.file")
    data = apply_overrides(data, _overrides(table.get("set", {}), source=src, field=f"{field}.set"),
                           source=src, field=f"{field}.set")
    poses_raw = table.get("pose", [{}])
    if not isinstance(poses_raw, list) or not poses_raw:
        raise ConfigError(f"{src}: {field}.pose: expected one or more [[scene.pose]] tables")
    poses = tuple(_pose(p, source=src, field=f"{field}.pose[{i}]") for i, p in enumerate(poses_raw))
    names = [p.name for p in poses]
    if len(set(names)) != len(names):
        raise ConfigError(f"{src}: {field}.pose: pose names must be unique, got {names}")
    for i, pose in enumerate(poses):  # validate every variant now, not an hour into the run
        scene_from_dict(apply_overrides(data, pose.overrides, source=src, field=f"{field}.pose[{i}].set"),
                        source=f"{path} (with {src}: {field}.pose[{i}])")
    if "name" in table:
        name = check_name(table["name"], where=f"{src}: {field}.name")
    else:  # the scene file's own name
        name = check_name(data.get("name", path.stem), where=f"{path}: name (with {src}: {field}; or set {field}.name)")
    return SceneSpec(file=path, name=name, table=data, poses=poses)


def camera_label(spec: str) -> str:
    """A camera's short name: "rgb", "ms8", "equal:8:40" as written; a filter file by its stem."""
    return spec if spec in ("rgb", "ms8") or spec.startswith("equal:") else Path(spec).stem


def _camera(spec: str, source: Path) -> str:
    from slio.filters import load_filter_set

    if spec in ("rgb", "ms8") or spec.startswith("equal:"):
        load_filter_set(spec)  # raises ConfigError on a bad equal:N spec
        return spec
    path = Path(spec) if Path(spec).is_absolute() else source.parent / spec
    load_filter_set(str(path))  # raises ConfigError naming the filter file
    return str(path)


def _identify(table: Any, source: str) -> tuple[tuple[str, Any], ...]:
    from slrecon.identify import IdentifyOptions

    check_keys(table, source=source, section="identify", required=(),
               optional=tuple(f.name for f in fields(IdentifyOptions)))
    items = tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in table.items())
    try:
        IdentifyOptions(**dict(items))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{source}: identify: {exc}") from None
    return items


def _settings(cls, table: Any, source: str, section: str, *, skip: tuple[str, ...]) -> dict:
    """A suite's table of ``cls`` fields (CaptureSettings, RenderSettings), checked by building one."""
    values = typed_fields(cls, table, source=source, section=section, skip=skip)
    try:
        cls(**values)
    except InputError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return values


def _calibration(value: Any, *, source: Path, cameras: tuple[str, ...], size: tuple[int, int]
                 ) -> tuple[tuple[str, str, str], ...]:
    """The suite's ``calibration`` (module docstring) as (camera label, path, sha256) per camera, each
    file read and checked against the frames' image size ``size`` (width, height); ConfigError naming
    the suite file and the field otherwise."""
    import hashlib

    from slio.calibration import CalibrationData, CalibrationError

    src = str(source)
    labels = [camera_label(c) for c in cameras]
    if isinstance(value, str):
        files = {label: (value, "calibration") for label in labels}  # label -> (file, the field naming it)
    elif isinstance(value, dict):
        unknown = [k for k in value if k not in labels]
        if unknown:
            raise ConfigError(f"{src}: calibration.{unknown[0]}: not a camera of this suite "
                              f"(expected one of {', '.join(labels)})")
        missing = [label for label in labels if label not in value]
        if missing:
            raise ConfigError(f"{src}: calibration: no file for camera {', '.join(missing)} (name every camera, or "
                              f"give one file for all)")
        files = {label: (value[label], f"calibration.{label}") for label in labels}
    else:
        raise ConfigError(f"{src}: calibration: expected a calibration file or a table camera = file, got {value!r}")
    out, done = [], {}
    for label, (file, where) in files.items():
        if not isinstance(file, str) or not file:
            raise ConfigError(f"{src}: {where}: expected a calibration file name, got {file!r}")
        path = Path(file) if Path(file).is_absolute() else source.parent / file
        if path not in done:
            if not path.is_file():
                raise ConfigError(f"{src}: {where}: {path}: calibration file not found")
            try:
                calib = CalibrationData.load(path)
                calib.check_image_size(*size, image=f"the suite's frames, {size[0]} x {size[1]}")
            except CalibrationError as exc:
                raise ConfigError(f"{src}: {where}: {exc}") from None
            done[path] = hashlib.sha256(path.read_bytes()).hexdigest()
        out.append((label, str(path), done[path]))
    return tuple(out)


def _frame_size(sensor: str | None, size: dict) -> tuple[int, int]:
    """(width, height) of the suite's frames: width_px / height_px, else the sensor camera's (slsim.spec)."""
    from slsim.camera import CameraConfig, load_camera_geometry

    geometry = CameraConfig(**{k: v for k, v in size.items() if v is not None}) if sensor is None else \
        load_camera_geometry(sensor, **{k: v for k, v in size.items() if v is not None})
    return int(geometry.width_px), int(geometry.height_px)


def load_suite(path: str | Path) -> Suite:
    """Read and validate a suite TOML file (module docstring)."""
    path = Path(path)
    return suite_from_table(read_toml(path, what="suite file"), path)


def suite_from_table(data: dict, path: Path) -> Suite:
    """Validate a suite table (a suite file's content; relative paths are relative to ``path``)."""
    from slsim.optics import OpticsConfig
    from slsim.projector import ProjectorConfig, load_probe
    from slsim.sensor import SensorConfig, load_sensor
    from slsim.settings import CaptureSettings, RenderSettings

    src = str(path)
    check_keys(data, source=src, section="", required=("name", "scene", "cameras"),
               optional=("sensor", "sensor_set", "exposure_ms", "spp", "width_px", "height_px", "methods", "seeds",
                         "manual", "tolerance", "identify", "description", "probe", "probe_set", "optics_set",
                         "capture", "render", "calibration"))
    if not isinstance(data["scene"], list) or not data["scene"]:
        raise ConfigError(f"{src}: scene: expected one or more [[scene]] tables")
    scenes = tuple(_scene(t, source=path, field=f"scene[{i}]") for i, t in enumerate(data["scene"]))
    if len({s.name for s in scenes}) != len(scenes):
        raise ConfigError(f"{src}: scene: scene names must be unique, got {[s.name for s in scenes]}")
    sensor = data.get("sensor", "icx204_endoscope")
    if not isinstance(sensor, str):
        raise ConfigError(f"{src}: sensor: expected a camera name or file, got {sensor!r}")
    sensor = None if sensor.lower() == "none" else sensor
    if sensor is not None:
        load_sensor(sensor)
    sensor_set = data.get("sensor_set", {})
    if not isinstance(sensor_set, dict) or (sensor_set and sensor is None):
        raise ConfigError(f"{src}: sensor_set: expected a table of sensor fields with a sensor, got {sensor_set!r}")
    check_keys(sensor_set, source=src, section="sensor_set", required=(),
               optional=tuple(f.name for f in fields(SensorConfig)))
    exposure = data.get("exposure_ms")
    size = {k: as_int(data[k], source=src, field=k, minimum=16) if k in data else None
            for k in ("width_px", "height_px")}
    seeds = data.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds:
        raise ConfigError(f"{src}: seeds: expected a non-empty list of integers, got {seeds!r}")
    manual = data.get("manual", True)
    if not isinstance(manual, bool):
        raise ConfigError(f"{src}: manual: expected true or false, got {manual!r}")
    tolerance = data.get("tolerance", {})
    if not isinstance(tolerance, dict):
        raise ConfigError(f"{src}: tolerance: expected a table of metric = value, got {tolerance!r}")
    probe = data.get("probe")
    if probe is not None:
        if not isinstance(probe, str):
            raise ConfigError(f"{src}: probe: expected a probe name or file, got {probe!r}")
        if probe.endswith(".toml") and not Path(probe).is_absolute():
            probe = str(path.parent / probe)
        load_probe(probe)  # names the probe file and field
    probe_set = data.get("probe_set", {})
    if not isinstance(probe_set, dict):
        raise ConfigError(f"{src}: probe_set: expected a table of probe fields, got {probe_set!r}")
    check_keys(probe_set, source=src, section="probe_set", required=(),
               optional=tuple(f.name for f in fields(ProjectorConfig)))
    optics_set = data.get("optics_set", {})
    if not isinstance(optics_set, dict) or (optics_set and sensor is None):
        raise ConfigError(f"{src}: optics_set: expected a table of optics fields with a sensor, got {optics_set!r}")
    check_keys(optics_set, source=src, section="optics_set", required=(),
               optional=tuple(f.name for f in fields(OpticsConfig)))
    try:
        OpticsConfig(**optics_set)  # a bad value fails here, naming the field
    except ConfigError as exc:
        raise ConfigError(f"{src}: optics_set: {exc}") from None
    capture = _settings(CaptureSettings, data.get("capture", {}), src, "capture", skip=())
    render = _settings(RenderSettings, data.get("render", {}), src, "render", skip=("spp", "seed"))
    cameras = tuple(_camera(c, path) for c in _str_list(data, "cameras", source=src))
    calibration = () if "calibration" not in data else \
        _calibration(data["calibration"], source=path, cameras=cameras, size=_frame_size(sensor, size))
    suite = Suite(name=str(data["name"]), source=path, scenes=scenes, calibration=calibration,
                  identify=_identify(data.get("identify", {}), src),
                  probe=probe, probe_set=tuple(probe_set.items()), optics_set=tuple(optics_set.items()),
                  capture=tuple(capture.items()),
                  render=tuple(render.items()),
                  cameras=cameras,
                  sensor=sensor, sensor_set=tuple(sensor_set.items()),
                  exposure_ms=None if exposure is None else as_float(exposure, source=src, field="exposure_ms",
                                                                     minimum=0, strict_min=True),
                  spp=as_int(data.get("spp", 8), source=src, field="spp", minimum=1), **size,
                  methods=_str_list({"methods": data.get("methods", ["ncut"])}, "methods", source=src,
                                    allowed=tuple(DECODE_METHODS)),
                  seeds=tuple(as_int(s, source=src, field=f"seeds[{i}]", minimum=0) for i, s in enumerate(seeds)),
                  manual=manual, tolerance=tuple((str(k), str(v)) for k, v in tolerance.items()))
    suite.sensor_config()  # a bad sensor_set value fails here, naming the field
    suite.probe_config()  # and a bad probe_set value here
    return suite
