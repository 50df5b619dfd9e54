#!/usr/bin/env bash
# One-time set-up: torch, then trajrobust with its test and cluster (submitit) extras, editable.
# Where pip's find-links holds a local torch wheel (this workplace's CPU build), it is used
# first, which takes seconds instead of pulling a multi-GB CUDA build; elsewhere nothing is
# pinned: pyproject asks for torch>=2.1 and pip picks the release that suits the machine.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if ! "$PY" -c "import torch" 2>/dev/null; then
  "$PY" -m pip install -q --no-index --no-deps torch 2>/dev/null || true
fi
"$PY" -m pip install -q -e ".[test,cluster]"
