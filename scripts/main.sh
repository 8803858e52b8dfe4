#!/usr/bin/env bash
# The main job on its built-in default. Until the world-model and filter stages land, it records a
# small Thermal Unicycle safety dataset (RGB + IR + heat + per-frame labels) and prints its summary.
# Extra arguments are passed to `lerobot-safety record` (e.g. --episodes 200 --seed 3).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/bootstrap.sh"
cd "$ROOT"
lerobot-safety record --env thermal_unicycle --episodes 40 --image-size 64 --seed 0 \
  --root outputs/thermal_unicycle/dataset --overwrite "$@"
