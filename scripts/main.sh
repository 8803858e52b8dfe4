#!/usr/bin/env bash
# The main job on its built-in default: every registered case study on the `cpu` profile, their stages on
# one graph (data, world models and filters trained by the stock lerobot-train, diagnostics, closed-loop
# trials, calibrated shields), each study's report in outputs/<study>/report.md and an index in
# outputs/index.md. Resumable: a rerun skips finished stages. Extra arguments go to
# `lerobot-safety reproduce all` (e.g. --seed 3, --profile paper --device cuda, --out DIR).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/bootstrap.sh"
cd "$ROOT"
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE="${HF_HUB_OFFLINE:-1}" HF_DATASETS_OFFLINE="${HF_DATASETS_OFFLINE:-1}"
lerobot-safety reproduce all --profile cpu --seed 0 --out outputs "$@"
