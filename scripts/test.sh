#!/usr/bin/env bash
# The README's test command: set the machine up (scripts/setup.sh), then run the whole test suite in two parts,
# each timed: the main suite (`-m "not slow"`), then the end-to-end set (`-m slow`: real CLIs, simulators, the
# SLURM cluster). Both always run; the script fails if either does. Extra arguments replace the two parts by one
# pytest run with them, e.g. `scripts/test.sh -m "not slow"` or `scripts/test.sh tests/test_train.py`;
# TEST_WORKERS=1 for one process instead of two workers.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/lib.sh
# The suite writes up to about SUITE_DISK_MB under pytest's basetemp at its peak (measured: README, "Tests");
# say so before a test fails half-way with "No space left on device".
SUITE_DISK_MB="${SUITE_DISK_MB:-4000}"  # 2.2 GB measured at the peak (2026-12-24), with room
tmp="${TMPDIR:-/tmp}"
if [ "$(free_mb "$tmp")" -lt "$SUITE_DISK_MB" ]; then
    echo "[test] error: only $(free_mb "$tmp") MB free under $tmp; the suite needs about $SUITE_DISK_MB MB" \
         "there at its peak (set TMPDIR to a larger disk, or free some room)" >&2
    exit 1
fi
export MUJOCO_GL="${MUJOCO_GL:-osmesa}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-osmesa}"
set +e
.venv/bin/python -m ruff check lerobot_tfd tests benchmarks
lint=$?
# Two workers (pytest-xdist), each with one of this machine's two cores (tests/conftest.py), test files handed
# out whole with the end-to-end ones first: the suite's wall time nearly halves (README, "Tests").
# TEST_WORKERS=1 runs everything in this process.
pytest_dist_flags
rc=0
summary=()
run_set() {  # run_set <name> [pytest arguments...]: one pytest run, timed; exit 5 (nothing collected) fails
    local name=$1 t0 code
    shift
    t0=$(date +%s)
    .venv/bin/python -m pytest "${DIST[@]}" "$@"
    code=$?
    if [ "$code" -eq 5 ]; then
        echo "[test] error: pytest collected no tests for the $name; that is a failure, not a pass" >&2
        code=1
    fi
    summary+=("$name: exit $code in $(( $(date +%s) - t0 )) s")
    [ "$code" -ne 0 ] && rc=$code
}
if [ "$#" -gt 0 ]; then
    run_set "tests" "$@"
else
    run_set "main suite (not slow)" -m "not slow"
    run_set "end-to-end set (slow)" -m slow
fi
set -e
for line in "${summary[@]}"; do echo "[test] $line"; done
if [ "$lint" -ne 0 ]; then
    echo "[test] error: ruff found problems (see above)" >&2
    [ "$rc" -eq 0 ] && rc=1
fi
exit "$rc"
