#!/usr/bin/env bash
# Installs laa-rl and its test tools on a fresh machine. torch 2.13.0 goes first when it is
# absent, so pip takes the CPU wheel (or the local one) instead of a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if ! "$PY" -c "import torch" >/dev/null 2>&1; then
    "$PY" -m pip install --quiet "torch==2.13.0"
fi
"$PY" -m pip install --quiet -e ".[test]"
