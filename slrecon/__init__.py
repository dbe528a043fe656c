"""slrecon: decoding, calibration and 3D reconstruction for the multispectral SL endoscope.

Consumes images and calibration files; never imports the renderer (mitsuba), so it runs on real
images as well as on slsim frames.

Stages (one module each; numpy in, numpy out, inputs never modified):

``preprocess``  specular highlight removal, the paper's 7x7 Gaussian, colour vectors, spectral angle (eq. 1)
``wavelength``  ``WavelengthLUT``: colour vector -> wavelength and its uncertainty (Fig. 3)
``segment``     spot segmentation (a package: ``foreground``, ``spectral``, ``ncut``, ``methods``, ``result``):
                H-maxima foreground mask, then ``SEGMENT_METHODS``: "ncut" (the paper's normalized cut,
                eq. 2-3), "ncut_components", "watershed" (fast)
``synthetic``   spot images with known truth, for tests and benchmarks
``geometry``    ``Calibration``: projection (cv2.projectPoints), fibre rays, epipolar distances, triangulation
``FilterSet``   (slio.filters): filter sets from CSV curves / TOML bands / "rgb" / "ms8"
``reference``   ``ReferencePattern``: each fibre's reference-plane position and colour (from filters or a
                labelled reference image)
``identify``    ``identify`` (exported as ``identify_spots``): the paper's identification (Delaunay
                neighbours, clockwise colour stacks, seeds, propagation by local registration,
                rejection against the calibration)
``metrics``     the paper's Sen/Pre of detection and identification against slsim truth
``inputs``      ``read_frame``: slsim frame directories and image files, read with numpy/json
``decode``      ``decode_frame`` / ``decode_image``: the whole decoder
``paper``       the paper's decoder as written (Sections 2.2-2.4, none of our additions): decode method "paper"
``outputs``     ``write_outputs``: spots.csv, decode.json (and the figure), atomically
``figures``     ``plot_decode``: decode.png, drawn with OpenCV (no plotting library)
``calibrate``   camera (OpenCV Zhang, checkerboard) and projector (rays through one centre) calibration,
                a package of one module each (``camera``, ``projector``) and ``frames`` (poses on disk)
``reconstruct`` triangulation of identified spots, rejection by ray-ray residual, PLY/CSV/mesh output
``cli``         ``slrecon decode | calibrate | reconstruct | truth-calib`` (``python -m slrecon.cli``)
``synthetic_pattern``  probe-like calibrations and exact spot positions on planes/spheres, for tests
``_*_kernels``  the decoder's compiled inner loops (Cython, built by ``pip install``), each beside the
                stage that calls it: ``_preprocess_kernels`` (block means, the halo model's pair sums
                and design, segment colour sums and spread), ``segment._kernels`` (H-maxima
                reconstruction, watershed, foreground regions, spot masks and measures),
                ``_identify_kernels`` (stack alignment), ``_geometry_kernels`` (epipolar distances)

Typical use on an (H, W, C) float image::

    from slrecon import remove_specular, segment_spots
    clean, _ = remove_specular(image)
    spots = segment_spots(clean, method="ncut")  # spots.centroids_px (N, 2) (u, v), spots.colour (N, C)

(``segment_spots`` is ``slrecon.segment.segment``, renamed here so that it does not hide the
``slrecon.segment`` module.)

A whole frame::

    from slrecon import decode_frame
    res = decode_frame("out/demo", method="ncut")   # or "fast" (watershed)
    res.identification.fibre_id, res.identification.confidence, res.metrics  # metrics: with slsim truth
"""
import importlib

for _module in ("slrecon._preprocess_kernels", "slrecon._identify_kernels", "slrecon._geometry_kernels",
                "slrecon.segment._kernels"):  # the compiled kernels (setup.py's KERNEL_MODULES)
    try:
        importlib.import_module(_module)
    except ImportError as err:  # a source tree that was never installed (or not since a .pyx was added)
        if err.name != _module:
            raise  # another module is missing (numpy, cv2, ...): its own message says which
        raise ImportError(f"{_module} is not built: install the package (`make test`, or `pip install -e .`, "
                          f"which compiles {_module.replace('.', '/')}.pyx with Cython)") from err
del _module
#: the public names -> (module, name there), imported on first use (PEP 562), so that a command imports only
#: the stages it runs (issue 20: ``slrecon decode`` never imports the calibration's scipy.optimize)
_PUBLIC = {
    **{n: ("slrecon.preprocess", n) for n in ("colour_vectors", "remove_specular", "smooth", "spectral_angle")},
    **{n: ("slrecon.segment", n) for n in ("SEGMENT_METHODS", "Segmentation", "SegmentationWarning")},
    "segment_spots": ("slrecon.segment", "segment"),
    "WavelengthLUT": ("slrecon.wavelength", "WavelengthLUT"),
    **{n: ("slrecon.geometry", n) for n in ("Calibration", "load_calibration", "CalibrationError",
                                             "save_calibration")},
    **{n: ("slio.filters", n) for n in ("FilterSet", "load_filter_set")},
    "ReferencePattern": ("slrecon.reference", "ReferencePattern"),
    **{n: ("slrecon.identify", n) for n in ("Identification", "IdentifyOptions")},
    "identify_spots": ("slrecon.identify", "identify"),
    **{n: ("slrecon.metrics", n) for n in ("DecodeMetrics", "decode_metrics")},
    "read_frame": ("slrecon.inputs", "read_frame"),
    **{n: ("slrecon.decode", n) for n in ("DECODE_METHODS", "DecodeResult", "decode_frame", "decode_image")},
    "write_outputs": ("slrecon.outputs", "write_outputs"),
    **{n: ("slrecon.calibrate", n) for n in (
        "CalibrationInputError", "CalibrationWarning", "CameraCalibration", "Checkerboard", "PoseSpots",
        "ProjectorCalibration", "calibrate_camera", "calibrate_frames", "calibrate_projector",
        "calibration_from_results", "truth_calibration")},
    **{n: ("slrecon.reconstruct", n) for n in ("ReconstructOptions", "Reconstruction", "reconstruct_frame",
                                                "triangulate_spots")},
}


def __getattr__(name: str):
    """``slrecon.NAME`` for a public name: imported from its module on first use, then kept."""
    if name not in _PUBLIC:
        raise AttributeError(f"module 'slrecon' has no attribute {name!r}")
    module, attribute = _PUBLIC[name]
    value = getattr(importlib.import_module(module), attribute)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))


__all__ = list(_PUBLIC)
