#!/usr/bin/env bash
# The main job on its built-in default: the whole Thermal Unicycle study on the `cpu` profile (data, three
# world models and their HJ filters trained by the stock lerobot-train, diagnostics, closed-loop trials,
# a calibrated MPS shield around a diffusion policy) with a report in outputs/thermal_unicycle/report.md.
# Resumable: a rerun skips finished stages. Extra arguments go to `lerobot-safety reproduce thermal_unicycle`
# (e.g. --seed 3, --profile paper --device cuda, --out DIR).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/bootstrap.sh"
cd "$ROOT"
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE="${HF_HUB_OFFLINE:-1}" HF_DATASETS_OFFLINE="${HF_DATASETS_OFFLINE:-1}"
lerobot-safety reproduce thermal_unicycle --profile cpu --seed 0 --out outputs/thermal_unicycle "$@"
