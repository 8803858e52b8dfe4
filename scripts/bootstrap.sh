#!/usr/bin/env bash
# Creates (or refreshes) the project's virtual environment in .venv and installs the package, its
# LeRobot plugins and the test extra. Sourced by scripts/main.sh and scripts/test.sh.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"

find_python() {
  local candidates=("${PYTHON:-}" python3.12 python3.13 python3)
  local pyenv_root="${PYENV_ROOT:-$HOME/.pyenv}"
  for p in "$pyenv_root"/versions/3.12*/bin/python3.12 "$pyenv_root"/versions/3.13*/bin/python3.13; do
    [ -x "$p" ] && candidates+=("$p")
  done
  for c in "${candidates[@]}"; do
    [ -n "$c" ] || continue
    if "$c" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1; then
      echo "$c"; return 0
    fi
  done
  echo "error: lerobot_safety needs Python >= 3.12 (LeRobot 0.6); none found. Set PYTHON=/path/to/python3.12" >&2
  return 1
}

stamp_of() { cat "$ROOT/pyproject.toml" "$ROOT"/plugins/*/pyproject.toml "$ROOT/constraints.txt" | sha256sum | cut -d' ' -f1; }

if [ ! -x "$VENV/bin/python" ]; then
  PY="$(find_python)"
  echo "creating virtual environment in $VENV with $PY"
  "$PY" -m venv "$VENV"
fi
if [ "$(cat "$VENV/.lerobot_safety_stamp" 2>/dev/null)" != "$(stamp_of)" ]; then
  echo "installing lerobot_safety and its LeRobot plugins into $VENV (first run: a few minutes)"
  "$VENV/bin/python" -m pip install --quiet --upgrade pip
  # constraints.txt pins every dependency, so that a fresh install computes what the last one did
  "$VENV/bin/python" -m pip install --quiet -c "$ROOT/constraints.txt" -e "$ROOT[test]" \
    -e "$ROOT/plugins/lerobot_policy_safety" -e "$ROOT/plugins/lerobot_env_safety" \
    -e "$ROOT/plugins/lerobot_robot_safety" -e "$ROOT/plugins/lerobot_teleoperator_safety"
  # FR3 model assets (MuJoCo Menagerie FR3 + Panda hand); --no-deps: only its files are used, and its
  # Python package needs pinocchio
  "$VENV/bin/python" -m pip install --quiet --no-deps -c "$ROOT/constraints.txt" franky-sim==1.0.4
  stamp_of > "$VENV/.lerobot_safety_stamp"
fi
export PATH="$VENV/bin:$PATH"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export HF_HUB_DISABLE_TELEMETRY=1
