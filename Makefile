# Two commands set up and run everything on a fresh machine (Python >= 3.11 with venv; no root):
#   make demo   render the default scene (8-band, plane at 100 mm) into out/demo, with previews,
#               and decode it (spot segmentation + identification) into out/demo-decoded
#   make test   run the test suite
# Everything is installed into a project-local virtual environment, .venv/.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean

# the venv, the package installed and its kernels compiled; redone when a kernel source (.pyx) changes
$(STAMP): pyproject.toml setup.py $(wildcard slrecon/*.pyx slrecon/*/*.pyx slsim/*.pyx)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/slsim render scenes/plane.toml --camera ms8 --spp 16 --seed 1 --out out/demo --force
	$(VENV)/bin/slrecon decode out/demo --method ncut --out out/demo-decoded --force

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) benchmarks/render_noise.py
	$(PY) benchmarks/sensor_cost.py
	$(PY) benchmarks/optics_cost.py
	$(PY) benchmarks/decode_cost.py
	$(PY) benchmarks/decode_metrics.py
	$(PY) benchmarks/subsurface.py
	$(PY) benchmarks/dataset_throughput.py
	$(PY) benchmarks/gallery.py
	$(VENV)/bin/slbench run benchmarks/suites/heart_phantom.toml --out benchmarks/results/slbench_heart_phantom.json \
		--report benchmarks/results/slbench_heart_phantom.md --force
	$(VENV)/bin/slbench run benchmarks/suites/bowel.toml --out benchmarks/results/slbench_bowel.json \
		--report benchmarks/results/slbench_bowel.md --force
	$(VENV)/bin/slbench run benchmarks/suites/heart_phantom_paper.toml \
		--out benchmarks/results/slbench_heart_phantom_paper.json \
		--report benchmarks/results/slbench_heart_phantom_paper.md --force
	$(PY) benchmarks/paper_vs_ours.py benchmarks/results/slbench_heart_phantom_paper.json
	$(PY) benchmarks/decode_tissue.py
	$(VENV)/bin/slbench ablate benchmarks/ablations/heart.toml --out benchmarks/results/ablation_heart.json \
		--report benchmarks/results/ablation_heart.md --force
	# the realistic profile (issue 18): its calibration, error budgets, assumption sweep, the paper's findings
	$(PY) benchmarks/make_calibration.py
	$(PY) benchmarks/error_budget.py
	$(PY) benchmarks/error_budget.py --suite benchmarks/suites/bowel_realistic.toml
	$(PY) benchmarks/assumption_sweep.py
	$(PY) benchmarks/paper_findings.py
	$(VENV)/bin/slbench ablate benchmarks/ablations/heart_realistic.toml \
		--out benchmarks/results/ablation_heart_realistic.json \
		--report benchmarks/results/ablation_heart_realistic.md --force

clean:
	rm -rf $(VENV) out
