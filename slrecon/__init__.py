"""slrecon: decoding, calibration and 3D reconstruction for the multispectral SL endoscope.

Consumes images and calibration files; never imports the renderer (mitsuba), so it runs on real
images as well as on slsim frames. The decoding stages arrive with issue 5, calibration and
triangulation with issue 6.
"""
