#!/usr/bin/env bash
# The test suite (creates the virtual environment on first use). Extra arguments go to pytest.
# Test files run in parallel worker processes (pytest-xdist; one file stays on one worker, so its
# module fixtures are built once): one per core, at most 4; PYTEST_WORKERS=0 runs them in this process.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/bootstrap.sh"
cd "$ROOT"
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled
cores="$(nproc 2>/dev/null || echo 2)"
workers="${PYTEST_WORKERS:-$(( cores < 4 ? cores : 4 ))}"
python -m pytest tests -q -n "$workers" --dist loadfile "$@"
