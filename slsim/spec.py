"""What determines a frame: ``FrameSpec``, one frozen, serialisable specification.

A frame is a pure function of its specification (and of the software versions): the scene, the
camera (geometry, filter set, sensor, exposure, capture), the probe, the render settings (samples,
seed, estimator, illumination) and whether a white-light image is taken too. Every way of making
frames builds one and nothing else: ``frame_spec`` turns what a user names (a scene file, a filter
set, a sensor, a probe file, options) into a spec, and the command line, sweeps (slsim.sweep) and
slbench all call it; ``slsim.pipeline.make_frame(spec)`` renders it. A frame's record is
``spec.to_dict()`` plus the Mitsuba variant and the versions; ``FrameSpec.from_dict`` reads a record
back (``slsim rerender``), and ``spec.digest`` names it (slbench's frame cache).

Nothing here imports Mitsuba.
"""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from slio.errors import InputError
from slio.filters import filter_set_from_record, load_filter_set
from slio.validate import ConfigError, check_keys
from slsim.camera import CameraConfig, load_camera_geometry
from slsim.optics import OpticsConfig, load_camera_optics
from slsim.projector import ProjectorConfig, load_probe
from slsim.scene import load_scene_table, scene_from_dict
from slsim.sensor import SensorConfig, load_sensor
from slsim.settings import CaptureSettings, RenderSettings

__all__ = ["FrameSpec", "frame_spec", "RECORD_VERSION", "RECORD_VERSIONS", "SPEC_KEYS"]

#: version of the record format (``spec.to_dict()`` + variant + versions) in frame.json. 2: render settings
#: gained ``oblique_incidence`` (on by default); a version-1 record renders as it did, without it. An optional
#: ``optics`` key (the endoscope's image-space optics, slsim.optics) came later within version 2: a record
#: without it has the ideal optics (all off), which is also what ``to_dict`` leaves out, so no version bump.
RECORD_VERSION = 2
RECORD_VERSIONS = (1, 2)  # what FrameSpec.from_dict reads
#: Memory a frame needs, estimated before anything is allocated: the process's base (Mitsuba, LLVM,
#: the meshes) plus, per pixel, the truth's rays and hits (~300 B) and ~40 B per channel (image,
#: electrons, raw and processed DN, per-band labels). An 8-band 1024 x 768 frame with the sensor:
#: ~0.75 GB by this estimate, 0.98 GB measured (peak RSS, benchmarks/dataset_throughput.py).
MEMORY_BASE_BYTES = 0.25e9
MEMORY_BYTES_PER_PIXEL = 300.0
MEMORY_BYTES_PER_PIXEL_CHANNEL = 40.0
#: and with the endoscope's optics (slsim.optics) a second float32 copy of the bands (and of the white image)
MEMORY_OPTICS_BYTES_PER_PIXEL_CHANNEL = 8.0
#: the record's keys that hold the specification, in their order in frame.json
SPEC_KEYS = ("scene", "camera", "filter_set", "projector", "render", "capture", "sensor", "exposure_s", "white_image",
             "optics")
OPTIONAL_KEYS = ("capture", "white_image", "optics")  # a record may leave these out (their defaults)


@dataclass(frozen=True, eq=False)
class FrameSpec:
    """Everything that determines a frame.

    scene : the scene's table (as its TOML file; validated; mesh files as absolute paths).
    camera : the camera's geometry. filter_set : the filter set's record (slio.filters: its spec and,
    for a file or a generated set, its text). probe : the probe. render : samples, seed, estimator,
    illumination. capture : snapshot or filter wheel. sensor : the sensor model (None: noise-free
    radiance only). exposure_s : per exposure (None: auto-exposure). white_image : also render the
    scene under the endoscope's white light alone. optics : the endoscope's image-space optics (blur,
    lateral chromatic aberration, field stop, vignetting; slsim.optics), ideal (all off) by default.
    """

    scene: dict
    camera: CameraConfig
    filter_set: dict
    probe: ProjectorConfig = field(default_factory=ProjectorConfig)
    render: RenderSettings = field(default_factory=RenderSettings)
    capture: CaptureSettings = field(default_factory=CaptureSettings)
    sensor: SensorConfig | None = None
    exposure_s: float | None = None
    white_image: bool = False
    optics: OpticsConfig = field(default_factory=OpticsConfig)

    def to_dict(self) -> dict:
        """JSON-ready, keys SPEC_KEYS (the probe under "projector", as frame records have it); "optics"
        only when it is not ideal, so that a spec without optics has the record (and digest) it had before."""
        optics = {} if self.optics.is_ideal else {"optics": self.optics.to_dict()}
        return {"scene": self.scene, "camera": self.camera.to_dict(), "filter_set": self.filter_set,
                "projector": self.probe.to_dict(), "render": self.render.to_dict(), "capture": self.capture.to_dict(),
                "sensor": None if self.sensor is None else asdict(self.sensor), "exposure_s": self.exposure_s,
                "white_image": self.white_image, **optics}

    @classmethod
    def from_dict(cls, d: Any, *, source: str = "frame record", version: int = RECORD_VERSION) -> FrameSpec:
        """A spec from ``to_dict()``'s form (a frame's record: other keys are ignored; ``version``: the
        record's, RECORD_VERSION notes what each adds); ConfigError naming ``source`` and the field when
        it does not describe a frame."""
        if not isinstance(d, dict):
            raise ConfigError(f"{source}: expected a table, got {type(d).__name__}")
        if version not in RECORD_VERSIONS:
            raise ConfigError(f"{source}: record_version: this slsim reads records of versions {RECORD_VERSIONS}, "
                              f"got {version!r}")
        missing = [k for k in SPEC_KEYS if k not in d and k not in OPTIONAL_KEYS]
        if missing:
            raise ConfigError(f"{source}: {missing[0]}: missing (not a frame specification)")

        def build(name: str, factory, value):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: {name}: expected a table, got {value!r}")
            check_keys(value, source=source, section=name, required=(), optional=[f.name for f in fields(factory)])
            try:
                return factory(**value)
            except InputError as exc:
                raise ConfigError(f"{source}: {exc}") from None

        probe = dict(d["projector"]) if isinstance(d["projector"], dict) else d["projector"]
        if isinstance(probe, dict) and "damaged_fibres" in probe:
            probe["damaged_fibres"] = tuple(tuple(p) for p in probe["damaged_fibres"])
        spec = cls(scene=d["scene"], camera=build("camera", CameraConfig, d["camera"]), filter_set=d["filter_set"],
                   probe=build("projector", ProjectorConfig, probe),
                   render=build("render", RenderSettings, _render_of_version(d["render"], version)),
                   capture=build("capture", CaptureSettings, d.get("capture", {})),
                   sensor=None if d["sensor"] is None else build("sensor", SensorConfig, d["sensor"]),
                   exposure_s=d["exposure_s"], white_image=bool(d.get("white_image", False)),
                   optics=build("optics", OpticsConfig, d.get("optics", {})))
        spec.check(source)
        return spec

    def check(self, source: str) -> None:
        """Validate the parts that are kept as tables (scene, filter set) and the exposure."""
        scene_from_dict(self.scene, source=f"{source}: scene")
        filter_set_from_record(self.filter_set, where=f"{source}: filter_set")
        if self.exposure_s is not None and not (isinstance(self.exposure_s, (int, float)) and self.exposure_s > 0):
            raise ConfigError(f"{source}: exposure_s: expected a positive number of seconds or none, "
                              f"got {self.exposure_s!r}")

    def memory_bytes(self) -> float:
        """Estimated peak memory of rendering this frame, bytes (MEMORY_* above)."""
        channels = len(filter_set_from_record(self.filter_set).names)
        pixels = self.camera.width_px * self.camera.height_px
        per_channel = MEMORY_BYTES_PER_PIXEL_CHANNEL + (0.0 if self.optics.is_ideal else
                                                        MEMORY_OPTICS_BYTES_PER_PIXEL_CHANNEL)
        return MEMORY_BASE_BYTES + pixels * (MEMORY_BYTES_PER_PIXEL + channels * per_channel)

    def check_memory(self) -> None:
        """ConfigError before anything is allocated when the frame would not fit this machine's memory."""
        try:
            available = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):  # not a POSIX system: no check
            return
        need = self.memory_bytes()
        if need > 0.8 * available:
            raise ConfigError(f"camera: {self.camera.width_px} x {self.camera.height_px} px: this frame needs "
                              f"~{need / 1e9:.3g} GB of memory, more than 80 % of this machine's "
                              f"{available / 1e9:.3g} GB (1024 x 768 x 8 channels needs ~0.75 GB); render it "
                              f"smaller or on a bigger machine")

    @property
    def digest(self) -> str:
        """16 hex digits of the sha256 of the canonical JSON of ``to_dict()``: equal digests, equal frames."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True, default=str).encode()).hexdigest()[:16]


def _render_of_version(render: Any, version: int) -> Any:
    """A record's render settings as this version reads them: version 1 had no oblique incidence."""
    if version == 1 and isinstance(render, dict) and "oblique_incidence" not in render:
        return {**render, "oblique_incidence": False}
    return render


def frame_spec(scene: str | Path | dict, *, camera: str = "ms8", sensor: str | None = None,
               sensor_overrides: Mapping[str, Any] | None = None, width_px: int | None = None,
               height_px: int | None = None, probe: str | Path | ProjectorConfig | None = None,
               render: RenderSettings | None = None, capture: CaptureSettings | None = None,
               exposure_s: float | None = None, white_image: bool = False, scene_source: str | None = None,
               optics_overrides: Mapping[str, Any] | None = None) -> FrameSpec:
    """The spec of a frame from what a user names.

    scene : a scene TOML file, or a scene table (``scene_source``: the file it came from, for
    messages and relative mesh paths). camera : the filter set ("rgb", "ms8", "equal:N[:FWHM_NM]",
    a .toml/.csv filter file). sensor : a camera file's name or path (cameras/: its geometry and its
    sensor model), or None / "none" (noise-free radiance, the default 1024 x 768 geometry);
    ``sensor_overrides`` replace fields of its sensor model. width_px / height_px : override the
    image size. probe : a probe file's name or path (probes/), a ProjectorConfig, or None (the
    paper's probe). The optics are the camera file's ``[optics]`` table (none, or no sensor: ideal);
    ``optics_overrides`` replace its fields (e.g. ``{"blur": False}``). Errors are InputErrors naming the
    file and the field.
    """
    table = load_scene_table(scene, source=scene_source)
    filter_set = load_filter_set(camera)
    size = {k: v for k, v in (("width_px", width_px), ("height_px", height_px)) if v is not None}
    if sensor is None or sensor.lower() == "none":
        if sensor_overrides:
            raise ConfigError(f"sensor overrides {dict(sensor_overrides)}: need a sensor")
        geometry, sensor_model, optics = CameraConfig(**size), None, OpticsConfig()
    else:
        geometry, sensor_model = load_camera_geometry(sensor, **size), load_sensor(sensor)
        optics = load_camera_optics(sensor, width_px=width_px)
        if sensor_overrides:
            try:
                sensor_model = replace(sensor_model, **dict(sensor_overrides))
            except TypeError as exc:
                raise ConfigError(f"sensor overrides: {exc}") from None
    if optics_overrides:
        try:
            optics = replace(optics, **dict(optics_overrides))
        except TypeError as exc:
            raise ConfigError(f"optics overrides: {exc}") from None
    if probe is None:
        probe = ProjectorConfig()
    elif not isinstance(probe, ProjectorConfig):
        probe = load_probe(probe)
    if exposure_s is not None and not exposure_s > 0:
        raise ConfigError(f"exposure: expected a positive exposure time, got {exposure_s} s")
    spec = FrameSpec(scene=table, camera=geometry, filter_set=filter_set.record, probe=probe,
                     render=render or RenderSettings(), capture=capture or CaptureSettings(), sensor=sensor_model,
                     exposure_s=exposure_s, white_image=white_image, optics=optics)
    spec.check_memory()
    return spec
