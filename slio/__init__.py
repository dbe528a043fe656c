"""slio: the file formats and input rules that slsim (the simulator) and slrecon (the decoder) share.

One owner per shared format, importable without Mitsuba, drjit or the simulator (numpy only), so
that slrecon can read real captures and slsim frames alike and import nothing from slsim:

``errors``       ``InputError``, the one base class of every error a user can fix (a bad file, field,
                 argument or setup); command-line tools catch it once and print one line
``validate``     reading TOML/JSON and checking fields: names, types, ranges (``check_keys``, ``as_float``, ...)
``atomic``       outputs written atomically (a file, a directory renamed into place when complete)
``jsonable``     numpy values -> JSON values (non-finite floats -> null)
``progress``     the progress line every long command prints
``datafile``     the ``spectra/`` data-file convention: provenance headers, CSV tables, TOML [provenance]
``filters``      ``FilterSet``: camera channel responses (rgb, ms8, ``equal:N``, TOML band lists, CSV curves)
``calibration``  ``CalibrationData``: camera intrinsics and the probe's rays (frames and calibration files)
``frame``        ``Frame``: the labelled frame directory (frame.json + arrays.npz), written and read
``npz``          ``write_npz``: .npz archives with the members deflated on every core (a frame's arrays.npz)
"""
