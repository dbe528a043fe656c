"""slrecon: decoding, calibration and 3D reconstruction for the multispectral SL endoscope.

Consumes images and calibration files; never imports the renderer (mitsuba), so it runs on real
images as well as on slsim frames. The decoding stages arrive with issue 5, calibration and
triangulation with issue 6.

Decoding stages so far (one module each; numpy in, numpy out, inputs never modified):

``preprocess``  specular highlight removal, the paper's 7x7 Gaussian, colour vectors, spectral angle (eq. 1)
``wavelength``  ``WavelengthLUT``: colour vector -> wavelength and its uncertainty (Fig. 3)
``segment``     spot segmentation: H-maxima foreground mask, then ``SEGMENT_METHODS``:
                "ncut" (the paper's normalized cut, eq. 2-3), "ncut_components", "watershed" (fast)
``synthetic``   spot images with known truth, for tests and benchmarks

Typical use on an (H, W, C) float image::

    from slrecon import remove_specular, segment_spots
    clean, _ = remove_specular(image)
    spots = segment_spots(clean, method="ncut")  # spots.centroids_px (N, 2) (u, v), spots.colour (N, C)

(``segment_spots`` is ``slrecon.segment.segment``, renamed here so that it does not hide the
``slrecon.segment`` module.)
"""
from slrecon.preprocess import colour_vectors, remove_specular, smooth, spectral_angle
from slrecon.segment import SEGMENT_METHODS, Segmentation, SegmentationWarning
from slrecon.segment import segment as segment_spots
from slrecon.wavelength import WavelengthLUT

__all__ = ["colour_vectors", "remove_specular", "smooth", "spectral_angle", "SEGMENT_METHODS", "Segmentation",
           "SegmentationWarning", "segment_spots", "WavelengthLUT"]
