#!/usr/bin/env bash
# Builds bench/.venv-d3rlpy: d3rlpy 1.1.1 (the last release with COMBO) for bench/d3rlpy_step.py.
# This environment is only for the comparison benchmark; it is never a dependency of the project.
# Usage: bash bench/setup_d3rlpy.sh   (idempotent: does nothing when the stamp exists)
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
VENV="${D3RLPY_VENV:-$HERE/.venv-d3rlpy}"
PY="$VENV/bin/python"
STAMP="$VENV/.installed"
if [ -f "$STAMP" ]; then echo "d3rlpy env ready: $VENV"; exit 0; fi
python3 -m venv "$VENV"
"$PY" -m pip install -q --upgrade pip setuptools wheel
# The CPU build of torch 2.13.0, the same as the project's (a bare `torch` pulls a CUDA build).
"$PY" -m pip install -q torch==2.13.0 'numpy<2' 'Cython<3' gym==0.26.2 scikit-learn h5py
# d3rlpy 1.1.1 ships Cython sources: build them against the numpy/Cython just installed.
"$PY" -m pip install -q --no-build-isolation d3rlpy==1.1.1
"$PY" -c "import d3rlpy; print('d3rlpy', d3rlpy.__version__)"
touch "$STAMP"
