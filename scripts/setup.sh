#!/usr/bin/env bash
# Create .venv and install xavatar with its test tools.  Idempotent; safe to rerun.
#   XAVATAR_TORCH   torch requirement to install first (default: torch==2.13.0).  Pinning it
#                   explicitly keeps pip from pulling a multi-GB CUDA build where a CPU wheel is
#                   available locally; set e.g. XAVATAR_TORCH="torch>=2.2" on a GPU machine.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
if ! python -c "import torch" 2>/dev/null; then
  python -m pip install --quiet "${XAVATAR_TORCH:-torch==2.13.0}"
fi
# register: mediapipe 0.10.21 for `xavatar register`'s landmark detector (pins numpy<2)
python -m pip install --quiet -e ".[test,register]"
# Build the open Anny body model once (~50 s, ~2 GB RAM the first time; cached afterwards).
python -c "from xavatar.body.anny_backend import ensure_anny_model_file as f; print('anny model:', f())"
