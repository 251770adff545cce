#!/usr/bin/env bash
# One-command set-up on a fresh machine: a virtual environment in the repository with
# every dependency pinned (requirements.txt) and this package installed in editable mode.
# Idempotent: run it again at any time. Fails loudly on the first error.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${CTRL_WORLD_VENV:-$root/.venv}
python=${PYTHON:-python3}
torch_version=2.13.0

log() { printf '[setup] %s\n' "$*"; }
die() { printf '[setup] ERROR: %s\n' "$*" >&2; exit 1; }

command -v "$python" >/dev/null || die "no '$python' on PATH (set PYTHON=...)"
if [ ! -x "$venv/bin/python" ]; then
  log "creating virtual environment $venv"
  "$python" -m venv "$venv" || die "could not create $venv"
fi
pip=("$venv/bin/python" -m pip --disable-pip-version-check)
# pip as configured here warns about every missing local index folder: hide that noise only.
run_pip() { "${pip[@]}" "$@" 2>&1 | { grep -v "^WARNING: Location '" || true; }; }

log "upgrading pip"
run_pip install --quiet --upgrade 'pip==26.3' || die 'pip upgrade failed'

# torch first, so nothing later can pull a CUDA build of several GB.
log "installing torch==$torch_version (CPU build)"
run_pip install --quiet "torch==$torch_version" || die "torch==$torch_version did not install"

log 'installing pinned requirements'
run_pip install --quiet -r "$root/requirements.txt" || die 'requirements did not install'

log 'installing ctrl_world_ros (editable)'
run_pip install --quiet --no-deps --no-build-isolation -e "$root" \
  || die 'the package did not install'

log 'checking the environment'
"$venv/bin/python" - "$torch_version" <<'PY' || die 'environment check failed'
import sys

import torch

expected = sys.argv[1]
if torch.__version__.split('+')[0] != expected:
    sys.exit(f'torch is {torch.__version__}, expected {expected}: a later install replaced it')
import rclpy  # noqa: F401  (the ROS 2 wheels work)
import pytorch_kinematics  # noqa: F401
import ctrl_world_ros  # noqa: F401
print(f'[setup] ok: torch {torch.__version__}, rclpy, ctrl_world_ros')
PY
touch "$venv/.ctrl_world_setup"
