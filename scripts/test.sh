#!/usr/bin/env bash
# The README's test command: set the machine up (scripts/setup.sh), then run the whole test suite.
# Extra arguments go to pytest, e.g. `scripts/test.sh -m "not slow"` for the fast set; TEST_WORKERS=1 for one
# process instead of two workers.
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
workers="${TEST_WORKERS:-2}"
dist=()
[ "$workers" -gt 1 ] && dist=(-n "$workers" --dist loadfile)
.venv/bin/python -m pytest "${dist[@]}" "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
    echo "[test] error: pytest collected no tests; that is a failure, not a pass" >&2
    exit 1
fi
if [ "$lint" -ne 0 ]; then
    echo "[test] error: ruff found problems (see above)" >&2
    [ "$rc" -eq 0 ] && rc=1
fi
exit "$rc"
