#!/usr/bin/env bash
# The GPU check of issue 20, as one prepared script for a machine with a CUDA GPU (the device tool
# runs it in a copy of the working tree): installs the project (make), renders the heart phantom in
# diffusion and volumetric mode on cuda_ad_spectral and on llvm_ad_spectral, compares and times
# them (benchmarks/gpu_check.py), and leaves the JSON in $OUT (or benchmarks/results/).
#   bash benchmarks/gpu_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv || echo "no nvidia-smi"
make .venv/.installed
out="${OUT:-benchmarks/results}"
mkdir -p "$out"
.venv/bin/python benchmarks/gpu_check.py --out "$out/gpu_check.json"
