"""Sweeps: one TOML file -> the full configuration of every frame of a dataset, from its index alone.

A sweep names base scenes (with weights), the base camera / render / projector settings, and
``[[parameter]]`` tables that sample any field of a frame's configuration by dotted path::

    name = "example"
    seed = 2024                        # master seed: frame i draws from SeedSequence(seed, spawn_key=(i, ...))
    frames = 100

    [[scene]]
    file = "../scenes/plane.toml"      # relative to the sweep file
    weight = 2.0                       # relative probability (default 1)

    [camera]                           # base values; defaults in CAMERA_DEFAULTS
    filters = "ms8"                    # rgb, ms8, or a filter file (.toml bands / .csv curves)
    sensor = "icx204_endoscope"        # a name in cameras/, a camera .toml, or "none" (radiance only)
    exposure_ms = "auto"               # or a positive number
    width_px = 64                      # optional (default: the sensor camera's, else 1024 x 768)
    height_px = 48

    [render]                           # any RenderSettings field: spp, spectral_sampling, max_depth, ...
    spp = 2                            # (the seed is derived per frame)

    [projector]                        # any ProjectorConfig field, plus random damaged fibres
    damaged_fibres = []                # [fibre id, transmission] pairs damaged in every frame
    damaged_fibre_count = 0            # further fibres drawn per frame (without replacement)
    damaged_transmission = 0.0         # their transmission (0: dead fibre)

    [[parameter]]
    path = "scene.shape[0].center_mm[2]"   # section.key[index]...: scene, camera, render, projector
    uniform = [90.0, 120.0]                # or: choice = [...] (weights = [...]), fixed = value,
                                           #     normal = [mean, std] (clip = [low, high])
    scenes = ["plane"]                     # optional: only frames of these base scenes

A frame's configuration is a pure function of (sweep, index): ``frame_config(sweep, i)`` draws the
scene, then each parameter from its own stream ``SeedSequence(seed, spawn_key=(i, 3, j))`` (so adding
a parameter changes no other parameter's values), the render seed and the damaged fibres; the order
in which frames are rendered does not matter. Scene paths address the base scene's own TOML table,
so new scene fields (materials, tissue presets) need no change here. Parameters are applied in file
order; missing tables on the way are created; list indices must exist in the base scene.

Loading checks every field and, for each base scene, each parameter at a representative value
(first choice, mid-range, mean, fixed value), so a misspelt path fails at once with the file and
field; a value that is only invalid for some draws makes those frames fail (recorded in the store).
"""
from __future__ import annotations

import copy
import hashlib
import json
import re
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from slio.errors import InputError
from slio.validate import ConfigError, as_float, as_int, as_vector, check_keys, read_toml, typed_fields, where
from slsim.projector import N_FIBRES, ProjectorConfig
from slsim.settings import CAPTURE_MODES, CaptureSettings, RenderSettings
from slsim.spec import FrameSpec, frame_spec

SECTIONS = ("scene", "camera", "render", "projector")
#: Camera section: filter set, sensor model, exposure and capture (width_px/height_px optional).
CAMERA_DEFAULTS = {"filters": "ms8", "sensor": "none", "exposure_ms": "auto", "capture": "auto",
                   "frame_rate_hz": 30.0}
CAMERA_OPTIONAL = ("width_px", "height_px")
#: Render section: any RenderSettings field (spp, spectral_sampling, max_depth, ...) but the seed,
#: which each frame derives from the sweep seed.
RENDER_OPTIONAL = tuple(f.name for f in fields(RenderSettings) if f.name != "seed")
#: Projector section: ProjectorConfig fields plus fibres damaged at random in each frame.
PROJECTOR_DEFAULTS = {"damaged_fibres": [], "damaged_fibre_count": 0, "damaged_transmission": 0.0}
PROJECTOR_OPTIONAL = tuple(f.name for f in fields(ProjectorConfig) if f.name != "damaged_fibres")
#: Keys of each non-scene section (what a parameter path ``section.key`` may name).
SECTION_KEYS = {"camera": (*CAMERA_DEFAULTS, *CAMERA_OPTIONAL), "render": RENDER_OPTIONAL,
                "projector": (*PROJECTOR_DEFAULTS, *PROJECTOR_OPTIONAL)}
# random streams of a frame: spawn_key (index, stream[, parameter])
_STREAM_SCENE, _STREAM_RENDER_SEED, _STREAM_DAMAGE, _STREAM_PARAMETER = 0, 1, 2, 3
_SEGMENT = re.compile(r"^([A-Za-z0-9_-]+)((?:\[\d+\])*)$")


# ------------------------------------------------------------------------------------------------
# Distributions
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Fixed:
    value: Any

    def sample(self, rng: np.random.Generator) -> Any:
        return copy.deepcopy(self.value)

    def representative(self) -> Any:
        return copy.deepcopy(self.value)


@dataclass(frozen=True)
class Choice:
    values: tuple
    weights: tuple[float, ...] | None = None  # relative; None: equally likely

    def sample(self, rng: np.random.Generator) -> Any:
        if self.weights is None:
            k = int(rng.integers(len(self.values)))
        else:
            p = np.asarray(self.weights) / sum(self.weights)
            k = int(rng.choice(len(self.values), p=p))
        return copy.deepcopy(self.values[k])

    def representative(self) -> Any:
        return copy.deepcopy(self.values[0])


@dataclass(frozen=True)
class Uniform:
    low: float
    high: float

    def sample(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.low, self.high))

    def representative(self) -> float:
        return 0.5 * (self.low + self.high)


@dataclass(frozen=True)
class Normal:
    mean: float
    std: float
    clip: tuple[float, float] | None = None  # (low, high): draws outside are clipped to the bound

    def sample(self, rng: np.random.Generator) -> float:
        value = float(rng.normal(self.mean, self.std))
        return value if self.clip is None else float(np.clip(value, *self.clip))

    def representative(self) -> float:
        return self.mean if self.clip is None else float(np.clip(self.mean, *self.clip))


def _fixed(table: dict, source: str, field: str) -> Fixed:
    return Fixed(copy.deepcopy(table["fixed"]))


def _choice(table: dict, source: str, field: str) -> Choice:
    values = table["choice"]
    if not isinstance(values, list) or not values:
        raise ConfigError(f"{where(source, field + '.choice')}: expected a non-empty list, got {values!r}")
    if "weights" not in table:
        return Choice(tuple(values))
    weights = table["weights"]
    if not isinstance(weights, list) or len(weights) != len(values):
        raise ConfigError(f"{where(source, field + '.weights')}: expected a list of {len(values)} numbers "
                          f"(one per choice), got {weights!r}")
    weights = tuple(as_float(w, source=source, field=f"{field}.weights[{k}]", minimum=0)
                    for k, w in enumerate(weights))
    if not sum(weights) > 0:
        raise ConfigError(f"{where(source, field + '.weights')}: expected a positive sum, got {list(weights)}")
    return Choice(tuple(values), weights)


def _uniform(table: dict, source: str, field: str) -> Uniform:
    low, high = as_vector(table["uniform"], source=source, field=f"{field}.uniform", length=2)
    if low > high:
        raise ConfigError(f"{where(source, field + '.uniform')}: expected [low, high] with low <= high, "
                          f"got {table['uniform']!r}")
    return Uniform(low, high)


def _normal(table: dict, source: str, field: str) -> Normal:
    mean, std = as_vector(table["normal"], source=source, field=f"{field}.normal", length=2)
    if std < 0:
        raise ConfigError(f"{where(source, field + '.normal')}: expected [mean, std] with std >= 0, "
                          f"got {table['normal']!r}")
    clip = None
    if "clip" in table:
        clip = as_vector(table["clip"], source=source, field=f"{field}.clip", length=2)
        if clip[0] > clip[1]:
            raise ConfigError(f"{where(source, field + '.clip')}: expected [low, high] with low <= high, "
                              f"got {table['clip']!r}")
    return Normal(mean, std, clip)


#: Distribution kinds: key in a [[parameter]] table -> (parser, extra keys it accepts).
DISTRIBUTIONS = {"fixed": (_fixed, ()), "choice": (_choice, ("weights",)), "uniform": (_uniform, ()),
                 "normal": (_normal, ("clip",))}
Distribution = Fixed | Choice | Uniform | Normal


# ------------------------------------------------------------------------------------------------
# Dotted paths
# ------------------------------------------------------------------------------------------------
def parse_path(text: str, *, source: str, field: str) -> tuple[str | int, ...]:
    """``"scene.shape[0].center_mm[2]"`` -> ("scene", "shape", 0, "center_mm", 2); section checked."""
    tokens: list[str | int] = []
    for segment in text.split(".") if isinstance(text, str) else [None]:
        match = _SEGMENT.match(segment or "")
        if match is None:
            raise ConfigError(f"{where(source, field)}: expected a dotted path such as "
                              f"'scene.shape[0].center_mm[2]', got {text!r}")
        tokens.append(match.group(1))
        tokens.extend(int(k) for k in re.findall(r"\[(\d+)\]", match.group(2)))
    if tokens[0] not in SECTIONS:
        raise ConfigError(f"{where(source, field)}: {text!r}: expected a path starting with one of "
                          f"{', '.join(SECTIONS)}")
    if tokens[0] != "scene" and (len(tokens) != 2 or not isinstance(tokens[1], str)):
        raise ConfigError(f"{where(source, field)}: {text!r}: expected {tokens[0]}.<field>")
    return tuple(tokens)


def set_path(config: dict, tokens: tuple[str | int, ...], value: Any) -> None:
    """Set ``config[t0][t1]...`` to ``value`` in place; missing tables are created, list indices must exist.

    Raises KeyError with a readable reason when the path does not fit the table.
    """
    node: Any = config
    for depth, (token, following) in enumerate(zip(tokens, (*tokens[1:], None), strict=True)):
        last = following is None
        so_far = _format_path(tokens[:depth])
        if isinstance(token, int):
            if not isinstance(node, list) or token >= len(node):
                size = f"a list of {len(node)}" if isinstance(node, list) else type(node).__name__
                raise KeyError(f"{so_far} is {size}, so it has no index [{token}]")
            if last:
                node[token] = value
                return
            node = node[token]
            continue
        if not isinstance(node, dict):
            raise KeyError(f"{so_far} is a {type(node).__name__}, not a table, so it has no field {token!r}")
        if last:
            node[token] = value
            return
        if token not in node:
            if isinstance(following, int):
                raise KeyError(f"{_format_path(tokens[:depth + 1])} is not in the base table, so it has no "
                               f"index [{following}] (set the whole list instead)")
            node[token] = {}
        node = node[token]


def _format_path(tokens: tuple[str | int, ...]) -> str:
    text = ""
    for token in tokens:
        text += f"[{token}]" if isinstance(token, int) else (f".{token}" if text else token)
    return text or "<root>"


# ------------------------------------------------------------------------------------------------
# The sweep
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Parameter:
    """One sampled field: dotted ``path`` into the frame configuration, its distribution, and the
    base scenes it applies to (None: all)."""

    path: str
    tokens: tuple[str | int, ...]
    distribution: Distribution
    scenes: tuple[str, ...] | None = None

    def to_dict(self) -> dict:
        d = {"path": self.path, "distribution": type(self.distribution).__name__.lower(),
             **{k: v for k, v in vars(self.distribution).items() if v is not None}}
        if self.scenes is not None:
            d["scenes"] = list(self.scenes)
        return d


@dataclass(frozen=True)
class BaseScene:
    """A base scene of the sweep: its name (unique in the sweep), file, weight and parsed TOML table."""

    name: str
    file: str
    weight: float
    table: dict


@dataclass(frozen=True)
class Sweep:
    """A validated sweep (see the module docstring). ``camera``/``render``/``projector``: base values."""

    name: str
    description: str
    seed: int
    frames: int
    scenes: tuple[BaseScene, ...]
    camera: dict
    render: dict
    projector: dict
    parameters: tuple[Parameter, ...]
    source: str  # the sweep file, for messages

    def to_dict(self) -> dict:
        """JSON-friendly description: everything that determines the frames (stored in a dataset)."""
        return {"name": self.name, "description": self.description, "seed": self.seed, "frames": self.frames,
                "scenes": [{"name": s.name, "file": s.file, "weight": s.weight, "table": s.table}
                           for s in self.scenes],
                "camera": self.camera, "render": self.render, "projector": self.projector,
                "parameters": [p.to_dict() for p in self.parameters]}

    @property
    def fingerprint(self) -> str:
        """sha256 of ``to_dict()`` (canonical JSON): two sweeps with the same fingerprint give the same frames."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep TOML file; errors name the file and the field."""
    path = Path(path)
    return sweep_from_dict(read_toml(path, what="sweep file"), source=str(path), base_dir=path.parent)


def sweep_from_dict(data: dict, *, source: str = "<sweep>", base_dir: str | Path = ".") -> Sweep:
    """Validate a parsed sweep table. Relative files (scenes, filter sets, cameras) are taken from
    ``base_dir`` and stored as absolute paths (workers must see the same file system)."""
    base_dir = Path(base_dir).resolve()
    check_keys(data, source=source, section="", required=("name", "seed", "frames", "scene"),
               optional=("description", "camera", "render", "projector", "parameter"))
    seed = as_int(data["seed"], source=source, field="seed", minimum=0)
    frames = as_int(data["frames"], source=source, field="frames", minimum=1)
    scenes = _base_scenes(data["scene"], source, base_dir)
    camera = _section(data, "camera", CAMERA_DEFAULTS, CAMERA_OPTIONAL, source, base_dir)
    render = _section(data, "render", {}, RENDER_OPTIONAL, source, base_dir)
    projector = _section(data, "projector", PROJECTOR_DEFAULTS, PROJECTOR_OPTIONAL, source, base_dir)
    parameters = _parameters(data.get("parameter", []), source, base_dir, {s.name for s in scenes})
    sweep = Sweep(name=str(data["name"]), description=str(data.get("description", "")), seed=seed,
                  frames=frames, scenes=scenes, camera=camera, render=render, projector=projector,
                  parameters=parameters, source=source)
    _dry_run(sweep)
    return sweep


def _base_scenes(tables: Any, source: str, base_dir: Path) -> tuple[BaseScene, ...]:
    from slsim.scene import load_scene

    if not isinstance(tables, list) or not tables:
        raise ConfigError(f"{source}: scene: expected at least one [[scene]] table, got {tables!r}")
    scenes = []
    for k, table in enumerate(tables):
        field = f"scene[{k}]"
        check_keys(table, source=source, section=field, required=("file",), optional=("weight", "name"))
        if not isinstance(table["file"], str):
            raise ConfigError(f"{source}: {field}.file: expected a file name, got {table['file']!r}")
        file = (base_dir / table["file"]).resolve()
        try:
            scene = load_scene(file)  # validates the base scene itself, naming its file
        except InputError as exc:
            raise ConfigError(f"{source}: {field}.file: {exc}") from exc
        weight = as_float(table.get("weight", 1.0), source=source, field=f"{field}.weight", minimum=0,
                          strict_min=True)
        name = str(table.get("name", scene.name))
        if name in {s.name for s in scenes}:
            raise ConfigError(f"{source}: {field}.name: {name!r} is already the name of another scene "
                              f"(give each [[scene]] a distinct name)")
        scenes.append(BaseScene(name=name, file=str(file), weight=weight, table=scene.record))
    return tuple(scenes)


def _section(data: dict, name: str, defaults: dict, optional: tuple[str, ...], source: str,
             base_dir: Path) -> dict:
    table = data.get(name, {})
    if name == "render" and isinstance(table, dict) and "seed" in table:
        raise ConfigError(f"{source}: render.seed: the render seed of each frame is derived from the sweep's "
                          f"seed and the frame index; set the top-level seed instead")
    check_keys(table, source=source, section=name, required=(), optional=(*defaults, *optional))
    section = {**copy.deepcopy(defaults), **copy.deepcopy(table)}
    for key in section:
        section[key] = _resolve_file(name, key, section[key], base_dir)
    return section


def _resolve_file(section: str, key: str, value: Any, base_dir: Path) -> Any:
    """File-valued fields (filter files, camera files, fibre maps) -> absolute paths; names unchanged."""
    is_file = ((section, key) in (("camera", "filters"), ("camera", "sensor"))
               and isinstance(value, str) and value.endswith((".toml", ".csv")))
    if is_file or ((section, key) == ("projector", "fibre_map_file") and isinstance(value, str)):
        return str((base_dir / value).resolve())
    return value


def _parameters(tables: Any, source: str, base_dir: Path, scene_names: set[str]) -> tuple[Parameter, ...]:
    if not isinstance(tables, list):
        raise ConfigError(f"{source}: parameter: expected a list of [[parameter]] tables, got {tables!r}")
    parameters = []
    for j, table in enumerate(tables):
        field = f"parameter[{j}]"
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: {field}: expected a table, got {table!r}")
        kinds = [k for k in DISTRIBUTIONS if k in table]
        if len(kinds) != 1:
            found = f"got {', '.join(kinds)}" if kinds else "got none"
            raise ConfigError(f"{source}: {field}: expected exactly one distribution of "
                              f"{', '.join(DISTRIBUTIONS)} ({found})")
        parser, extra = DISTRIBUTIONS[kinds[0]]
        check_keys(table, source=source, section=field, required=("path", kinds[0]), optional=(*extra, "scenes"))
        tokens = parse_path(table["path"], source=source, field=f"{field}.path")
        distribution = parser(table, source, field)
        if tokens[0] != "scene":
            section, key = str(tokens[0]), str(tokens[1])
            check_keys({key: None}, source=source, section=f"{field}.path: {section}", required=(),
                       optional=SECTION_KEYS[section])
            distribution = _resolve_distribution(distribution, section, key, base_dir)
        scenes = None
        if "scenes" in table:
            scenes = table["scenes"]
            if not isinstance(scenes, list) or not scenes or any(s not in scene_names for s in scenes):
                raise ConfigError(f"{source}: {field}.scenes: expected a list of scene names from "
                                  f"{sorted(scene_names)}, got {scenes!r}")
            scenes = tuple(scenes)
        parameters.append(Parameter(path=table["path"], tokens=tokens, distribution=distribution, scenes=scenes))
    return tuple(parameters)


def _resolve_distribution(distribution: Distribution, section: str, key: str, base_dir: Path) -> Distribution:
    if isinstance(distribution, Fixed):
        return Fixed(_resolve_file(section, key, distribution.value, base_dir))
    if isinstance(distribution, Choice):
        return Choice(tuple(_resolve_file(section, key, v, base_dir) for v in distribution.values),
                      distribution.weights)
    return distribution


def _dry_run(sweep: Sweep) -> None:
    """Build each base scene's frame with every applicable parameter at its representative value, so
    a misspelt path or field fails at load; when it fails, find and name the culprit (the base
    settings, or the parameter)."""
    for scene in sweep.scenes:
        applicable = [(j, p) for j, p in enumerate(sweep.parameters) if p.scenes is None or scene.name in p.scenes]
        try:
            _try_config(sweep, scene, applicable)
        except InputError as combined:
            _try_config(sweep, scene, [])
            for j, parameter in applicable:
                _try_config(sweep, scene, [(j, parameter)])
            raise combined


def _try_config(sweep: Sweep, scene: BaseScene, parameters: list[tuple[int, Parameter]]) -> None:
    config = _base_config(sweep, scene)
    for j, parameter in parameters:
        try:
            set_path(config, parameter.tokens, parameter.distribution.representative())
        except KeyError as exc:
            raise ConfigError(f"{sweep.source}: parameter[{j}].path: {parameter.path!r} does not fit scene "
                              f"{scene.name!r} ({scene.file}): {exc.args[0]}") from None
    _derive(sweep, 0, config)
    if len(parameters) == 1:
        j, parameter = parameters[0]
        context = f"parameter[{j}].path: with {parameter.path} = {parameter.distribution.representative()!r}"
    else:
        context = "with every parameter at a representative value" if parameters else "with the base settings"
    try:
        frame_spec_of(config, source=context)
    except InputError as exc:
        raise ConfigError(f"{sweep.source}: {exc}") from None


def _base_config(sweep: Sweep, scene: BaseScene) -> dict:
    return {"scene_file": scene.file, "scene": copy.deepcopy(scene.table), "camera": copy.deepcopy(sweep.camera),
            "render": copy.deepcopy(sweep.render), "projector": copy.deepcopy(sweep.projector)}


def _stream(sweep: Sweep, index: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(sweep.seed, spawn_key=(index, *key)))


def _derive(sweep: Sweep, index: int, config: dict) -> None:
    """Add what is drawn after the parameters (which may set the damaged-fibre count): the render seed,
    and the ids of the randomly damaged fibres (``projector.drawn_damaged_fibres``; an invalid count
    draws none, and ``frame_inputs`` then names it)."""
    config["render"]["seed"] = int(_stream(sweep, index, _STREAM_RENDER_SEED).integers(2**31))
    damage_rng = _stream(sweep, index, _STREAM_DAMAGE)
    projector = config["projector"]
    listed, count = projector["damaged_fibres"], projector["damaged_fibre_count"]
    drawn: list[int] = []
    if _is_pair_list(listed) and _is_count(count) and count <= N_FIBRES - len(listed):
        free = np.setdiff1d(np.arange(N_FIBRES), [int(i) for i, _ in listed])
        drawn = [int(i) for i in np.sort(damage_rng.choice(free, size=count, replace=False))]
    projector["drawn_damaged_fibres"] = drawn


def _is_pair_list(value: Any) -> bool:
    return isinstance(value, list) and all(isinstance(p, list) and len(p) == 2 and _is_count(p[0]) for p in value)


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def frame_config(sweep: Sweep, index: int) -> dict:
    """The full configuration of frame ``index`` (0 <= index < sweep.frames): JSON-friendly, explicit
    (no randomness left), a pure function of (sweep, index). ``frame_spec_of`` turns it into the frame's
    specification."""
    if not 0 <= index < sweep.frames:
        raise IndexError(f"frame index {index} outside 0..{sweep.frames - 1}")
    weights = np.array([s.weight for s in sweep.scenes])
    k = int(_stream(sweep, index, _STREAM_SCENE).choice(len(weights), p=weights / weights.sum()))
    scene = sweep.scenes[k]
    config = _base_config(sweep, scene)
    sampled = {}
    for j, parameter in enumerate(sweep.parameters):
        if parameter.scenes is not None and scene.name not in parameter.scenes:
            continue
        value = parameter.distribution.sample(_stream(sweep, index, _STREAM_PARAMETER, j))
        set_path(config, parameter.tokens, value)  # fits: checked at load for every base scene
        sampled[parameter.path] = value
    _derive(sweep, index, config)
    return {"sweep": sweep.name, "sweep_seed": sweep.seed, "index": index, "scene_name": scene.name,
            "sampled": sampled, **config}


# ------------------------------------------------------------------------------------------------
# Configuration -> frame specification
# ------------------------------------------------------------------------------------------------
def frame_spec_of(config: dict, *, source: str) -> FrameSpec:
    """Validate a frame configuration (``frame_config``) and build its frame specification; ConfigError
    names ``source`` (e.g. "frame 42"), the file and the field. The scene is read as its own file
    (``scene_file``), so paths inside it resolve as they do for ``slsim render``."""
    cam = config["camera"]
    if not isinstance(cam["filters"], str):
        raise ConfigError(f"{source}: camera.filters: expected rgb, ms8, equal:N[:FWHM_NM] or a filter file, "
                          f"got {cam['filters']!r}")
    if not isinstance(cam["sensor"], str):
        raise ConfigError(f"{source}: camera.sensor: expected a camera name, a .toml file or 'none', "
                          f"got {cam['sensor']!r}")
    size = {k: as_int(cam[k], source=source, field=f"camera.{k}") for k in CAMERA_OPTIONAL if k in cam}
    exposure_ms = cam["exposure_ms"]
    if exposure_ms != "auto":
        exposure_ms = as_float(exposure_ms, source=source, field="camera.exposure_ms", minimum=0, strict_min=True)
    if cam["capture"] not in CAPTURE_MODES:
        raise ConfigError(f"{source}: camera.capture: expected one of {', '.join(CAPTURE_MODES)}, "
                          f"got {cam['capture']!r}")
    frame_rate = as_float(cam["frame_rate_hz"], source=source, field="camera.frame_rate_hz", minimum=0,
                          strict_min=True)
    render = typed_fields(RenderSettings, config["render"], source=source, section="render")
    return _prefixed(source, frame_spec, config["scene"], scene_source=config["scene_file"], camera=cam["filters"],
                     sensor=cam["sensor"], width_px=size.get("width_px"), height_px=size.get("height_px"),
                     probe=_projector(config, source),
                     capture=_prefixed(source, CaptureSettings, mode=cam["capture"], frame_rate_hz=frame_rate),
                     render=_prefixed(source, RenderSettings, **render),
                     exposure_s=None if exposure_ms == "auto" else exposure_ms * 1e-3)


def _projector(config: dict, source: str) -> ProjectorConfig:
    table = config["projector"]
    listed = table["damaged_fibres"]
    if not _is_pair_list(listed):
        raise ConfigError(f"{source}: projector.damaged_fibres: expected a list of [fibre id, transmission] "
                          f"pairs, got {listed!r}")
    count = as_int(table["damaged_fibre_count"], source=source, field="projector.damaged_fibre_count", minimum=0)
    if count > N_FIBRES - len(listed):
        raise ConfigError(f"{source}: projector.damaged_fibre_count: expected at most {N_FIBRES - len(listed)} "
                          f"(the fibres not in damaged_fibres), got {count}")
    transmission = as_float(table["damaged_transmission"], source=source, field="projector.damaged_transmission",
                            minimum=0, maximum=1)
    damaged = [(int(i), t) for i, t in listed] + [(i, transmission) for i in table["drawn_damaged_fibres"]]
    values = typed_fields(ProjectorConfig, {k: v for k, v in table.items()
                                            if k not in (*PROJECTOR_DEFAULTS, "drawn_damaged_fibres")},
                          source=source, section="projector", skip=("damaged_fibres",))
    return _prefixed(source, ProjectorConfig, damaged_fibres=tuple(damaged), **values)


def _prefixed(prefix: str, build, *args, **kwargs):
    """``build(*args, **kwargs)``, with ``prefix`` put before an InputError's message."""
    try:
        return build(*args, **kwargs)
    except InputError as exc:
        raise ConfigError(f"{prefix}: {exc}") from None
