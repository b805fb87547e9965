#!/usr/bin/env bash
# The README's main job: set the machine up (scripts/setup.sh), then run the whole pipeline with
# `lerobot-tfd-demo` (default budget: about 12 minutes on a 2-core CPU). Extra arguments go to the demo, e.g.
#   scripts/demo.sh --output_dir=outputs/demo2 --seed=1
#   scripts/demo.sh --resume=true
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-osmesa}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-osmesa}"
exec .venv/bin/lerobot-tfd-demo "$@"
