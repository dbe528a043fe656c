"""slbench: the benchmark harness of slsim / slrecon (suites, runs, the paper's scores, reports, regression gates).

Stages, one module each: ``suite`` (TOML suites), ``run`` (render / cache, decode, reconstruct),
``score`` (the paper's metrics and the surface error), ``compare`` (regression gate), ``report``
(Markdown + Fig. 5-style PNG), ``cli`` (the ``slbench`` command).
"""
