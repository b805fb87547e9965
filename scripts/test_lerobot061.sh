#!/usr/bin/env bash
# The compatibility job: the package on LeRobot 0.6.1 (the previous release) in its own virtualenv,
# .venv-lerobot061, running the tests marked `lerobot_compat` -- plugin discovery, the version bridges,
# `lerobot-train --policy.type=tfd_bc` a few steps and a Hub push/pull, a short `lerobot-eval` on
# `tfd_metaworld`, LeRobot's own `make_env` on the env plugins, save/reload, the recorder.
# `.ci/run` runs it after the main suite (LeRobot 0.7.1); extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
LOG_TAG=compat
source scripts/lib.sh
VENV="$(pwd)/.venv-lerobot061"
t0=$(date +%s)
install_system_packages
make_venv "$VENV"
seed_torch_from "$(pwd)/.venv" "$VENV"
pip_install "$VENV" -e ".[test]" "lerobot[dataset,training,metaworld,diffusion]==0.6.1"
log "ready: $("$VENV/bin/python" -c 'import lerobot, torch; print(f"lerobot {lerobot.__version__}, torch {torch.__version__}")') (install $(( $(date +%s) - t0 )) s)"
export MUJOCO_GL="${MUJOCO_GL:-osmesa}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-osmesa}"
set +e
# Two workers, as the main suite (TEST_WORKERS=1 for one process): its longest test, tfd_act recorded, trained,
# resumed and evaluated for a whole 500-step episode, takes half the tests' time alone (195 of 383 s,
# 2026-12-25), so it starts first (keep_order: tests/conftest.py's LONGEST_FILES).
pytest_dist_flags keep_order
"$VENV/bin/python" -m pytest "${DIST[@]}" -m lerobot_compat -p no:cacheprovider "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
    echo "[compat] error: pytest collected no lerobot_compat test; that is a failure, not a pass" >&2
    exit 1
fi
log "LeRobot 0.6.1 compatibility job: exit $rc after $(( $(date +%s) - t0 )) s"
exit "$rc"
