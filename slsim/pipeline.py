"""One labelled frame from configs: render (Mitsuba) + truth (ray casting) + calibration + record.

The record stored in every frame holds everything needed to render it again bit for bit:
``render_record(frame.record)`` reproduces ``frame.image`` exactly (same variant and versions).
"""
from __future__ import annotations

import hashlib
import platform
import tempfile
from importlib import metadata
from pathlib import Path
from typing import Callable

import numpy as np

from slsim import backend, preview, spectra
from slsim.camera import CameraConfig
from slsim.filters import FilterSet, load_filter_set
from slsim.frame import Frame, save_frame
from slsim.projector import Projector, ProjectorConfig
from slsim.settings import RenderSettings
from slsim.scene import Scene, scene_from_dict
from slsim.truth import pixel_truth, spot_truth, true_calibration

RECORD_VERSION = 1
Progress = Callable[[float, str], None]


def _versions() -> dict[str, str]:
    names = ("mitsuba", "drjit", "numpy", "trimesh", "colour-science", "embreex")
    found = {}
    for name in names:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "not installed"
    found["slsim"] = metadata.version("slsim")
    found["python"] = platform.python_version()
    found["spectra_sha256sums"] = hashlib.sha256((spectra.SPECTRA_DIR / "SHA256SUMS").read_bytes()).hexdigest()
    return found


def _filter_record(filter_set: FilterSet) -> dict:
    if filter_set.spec in ("rgb", "ms8"):
        return {"spec": filter_set.spec}
    text = Path(filter_set.spec).read_text()
    return {"spec": filter_set.spec, "file_text": text}


def _filter_from_record(record: dict) -> FilterSet:
    if "file_text" not in record:
        return load_filter_set(record["spec"])
    suffix = Path(record["spec"]).suffix
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"filters{suffix}"
        path.write_text(record["file_text"])
        loaded = load_filter_set(str(path))
    return FilterSet(spec=record["spec"], names=loaded.names, transmission=loaded.transmission)


def make_frame(scene: Scene, camera: CameraConfig, filter_set: FilterSet, projector: Projector,
               settings: RenderSettings, *, variant: str | None = None,
               progress: Progress | None = None) -> Frame:
    """Render and label one frame. ``variant`` as in ``backend.select_variant``."""
    chosen = backend.select_variant(variant)
    from slsim.render import render_image  # needs the variant set

    image = render_image(scene, camera, filter_set, projector, settings, progress)
    mesh = scene.combined_mesh()
    spots = spot_truth(scene, camera, projector, mesh)
    pixels = pixel_truth(scene, camera, projector, mesh)
    record = {
        "record_version": RECORD_VERSION, "variant": chosen, "versions": _versions(),
        "scene": scene.record, "camera": camera.to_dict(), "filter_set": _filter_record(filter_set),
        "projector": projector.config.to_dict(), "render": settings.to_dict(),
    }
    return Frame(image=image, channels=filter_set.names, depth_mm=pixels.depth_mm, normal=pixels.normal,
                 label=pixels.label, spots=spots.table(), calibration=true_calibration(camera, projector, scene),
                 record=record)


def render_record(record: dict, *, progress: Progress | None = None) -> Frame:
    """Render a frame again from its record (``frame.record``)."""
    projector_cfg = dict(record["projector"])
    projector_cfg["damaged_fibres"] = tuple(tuple(p) for p in projector_cfg.get("damaged_fibres", ()))
    return make_frame(scene_from_dict(record["scene"], source="frame record: scene"),
                      CameraConfig(**record["camera"]), _filter_from_record(record["filter_set"]),
                      Projector(ProjectorConfig(**projector_cfg)), RenderSettings(**record["render"]),
                      variant=record["variant"], progress=progress)


def write_frame(frame: Frame, out_dir: str | Path, *, overwrite: bool = False,
                scene: Scene | None = None, peak_wavelength_nm: np.ndarray | None = None) -> Path:
    """Save a frame with its previews (and the ground-truth mesh when ``scene`` is given)."""
    peaks = (peak_wavelength_nm if peak_wavelength_nm is not None
             else _filter_from_record(frame.record["filter_set"]).peak_wavelength_nm)
    picture = preview.false_colour(frame.image, peaks)
    visible = frame.visible
    labelled = preview.draw_labels(picture, np.column_stack([frame.spots["u_px"], frame.spots["v_px"]])[visible],
                                   frame.spots["fibre_id"][visible])
    extra = {"preview.png": lambda p: preview.write_png(p, picture),
             "labels.png": lambda p: preview.write_png(p, labelled)}
    if scene is not None:
        extra["scene.ply"] = lambda p: scene.combined_mesh().export(p)
    return save_frame(frame, out_dir, overwrite=overwrite, extra_files=extra)
