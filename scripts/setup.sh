#!/usr/bin/env bash
# Set up a fresh machine for lerobot_tfd: system packages, a Python 3.12 virtualenv in .venv, and the
# package installed in editable mode with its test extras, on LeRobot 0.7.1. Safe to run again: finished
# steps are skipped.
#
#   scripts/setup.sh                          # everything
#   PYTHON=/path/to/python3.12 scripts/setup.sh
#   LEROBOT_VERSION=0.6.1 scripts/setup.sh    # the previous LeRobot (both are supported)
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
VENV="$ROOT/.venv"

source scripts/lib.sh

# --- 1. system packages (scripts/lib.sh: libosmesa6, libgl1, libglu1-mesa, ffmpeg, slurm-wlm, munge) --------
install_system_packages

# --- 2. a Python 3.12 and the package -----------------------------------------------------------------
# pyproject.toml allows LeRobot >=0.6.1,<0.8; the set-up asks for 0.7.1 (the current release) by name, so an
# older virtualenv moves to it too. A changed pyproject.toml reinstalls. (scripts/test_lerobot061.sh keeps a
# second virtualenv, .venv-lerobot061, with LeRobot 0.6.1.)
LEROBOT_VERSION="${LEROBOT_VERSION:-0.7.1}"
make_venv "$VENV"
pip_install "$VENV" -e ".[test]" "lerobot[dataset,training,metaworld,diffusion]==$LEROBOT_VERSION"
log "ready: $("$VENV/bin/python" -c 'import lerobot, torch, lerobot_tfd; print(f"lerobot {lerobot.__version__}, torch {torch.__version__}, lerobot_tfd {lerobot_tfd.__version__}")')"
