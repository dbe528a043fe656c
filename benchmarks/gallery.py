"""The scene library at a glance: every scene in scenes/, SL image (8-band false colour and RGB) and white light.

Run: ``.venv/bin/python benchmarks/gallery.py`` (~2 min on 2 cores); writes results/gallery.png
(one row per scene: 8-band SL, RGB SL, white light) and results/gallery.json (timings).
"""
from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from slsim import backend, preview
from slsim.camera import CameraConfig
from slio.filters import load_filter_set
from slio.atomic import write_file_atomic
from slsim.projector import Projector
from slsim.scene import load_scene
from slsim.settings import RenderSettings

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results"
CAMERA = CameraConfig(width_px=512, height_px=384)


def main() -> None:
    backend.select_variant()
    from slsim.render import render_image

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = sorted((ROOT / "scenes").glob("*.toml"))
    fig, axes = plt.subplots(len(scenes), 3, figsize=(9, 2.3 * len(scenes)))
    settings, projector, timings = RenderSettings(spp=8), Projector(), {}
    for row, path in zip(axes, scenes, strict=True):
        scene = load_scene(path)
        pictures = []
        for camera, illumination in (("ms8", "sl"), ("rgb", "sl"), ("rgb", "white")):
            filters = load_filter_set(camera)
            t0 = time.perf_counter()
            image = render_image(scene, CAMERA, filters, projector, replace(settings, illumination=illumination))
            timings[f"{path.stem}/{camera}/{illumination}"] = time.perf_counter() - t0
            pictures.append(preview.false_colour(image, filters.peak_wavelength_nm))
        for ax, picture, title in zip(row, pictures, ("8-band SL", "RGB SL", "white light"), strict=True):
            ax.imshow(np.asarray(picture))
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{path.stem}: {title}", fontsize=8)
        print(f"  {path.stem}: {scene.description}", flush=True)
    fig.tight_layout()
    RESULTS.mkdir(exist_ok=True)
    fig.savefig(RESULTS / "gallery.png", dpi=90)
    write_file_atomic(RESULTS / "gallery.json", json.dumps({"camera": [CAMERA.width_px, CAMERA.height_px], "spp": 8,
                                                            "render_time_s": timings}, indent=1))
    print(f"wrote {RESULTS / 'gallery.png'}")


if __name__ == "__main__":
    main()
