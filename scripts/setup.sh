#!/usr/bin/env bash
# Set up a fresh machine for lerobot_tfd: system packages, a Python 3.12 virtualenv in .venv, and the
# package installed in editable mode with its test extras. Safe to run again: finished steps are skipped.
#
#   scripts/setup.sh            # everything
#   PYTHON=/path/to/python3.12 scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
VENV="$ROOT/.venv"

log() { printf '\033[1m[setup]\033[0m %s\n' "$*"; }

# --- 1. system packages -------------------------------------------------------------------------------
# libosmesa6: MuJoCo's headless software renderer (MUJOCO_GL=osmesa); libgl1/libglu1: OpenGL loaders;
# ffmpeg: shared libraries torchcodec needs to decode video.
APT_PACKAGES=(libosmesa6 libgl1 libglu1-mesa ffmpeg)
missing=()
for p in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    SUDO=""
    [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    if ! command -v apt-get >/dev/null; then
        echo "[setup] error: need the system packages ${missing[*]} but apt-get is not available; install them by hand" >&2
        exit 1
    fi
    log "installing system packages: ${missing[*]}"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# --- 2. a Python 3.12 ---------------------------------------------------------------------------------
find_python() {
    local c
    for c in "${PYTHON:-}" python3.12; do
        [ -n "$c" ] || continue
        if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; assert sys.version_info[:2] >= (3, 12)' 2>/dev/null; then
            command -v "$c"; return 0
        fi
    done
    # pyenv keeps interpreters that are not on PATH (its shim refuses when 3.12 is not the active version).
    local roots=()
    command -v pyenv >/dev/null 2>&1 && roots+=("$(pyenv root)")
    roots+=("${PYENV_ROOT:-$HOME/.pyenv}")
    for r in "${roots[@]}"; do
        for c in $(ls -d "$r"/versions/3.12*/bin/python3.12 2>/dev/null | sort -V -r); do
            "$c" -c 'import sys' 2>/dev/null && { echo "$c"; return 0; }
        done
    done
    return 1
}
if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c 'import sys; assert sys.version_info[:2] >= (3, 12)' 2>/dev/null; then
    PY=$(find_python) || {
        echo "[setup] error: LeRobot 0.6.1 needs Python >= 3.12 and none was found on PATH or under pyenv;" \
             "install one (e.g. 'pyenv install 3.12') or set PYTHON=/path/to/python3.12" >&2
        exit 1
    }
    log "creating $VENV with $PY"
    rm -rf "$VENV"
    "$PY" -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
fi

# --- 3. the package -----------------------------------------------------------------------------------
# The stamp records what was installed; a changed pyproject.toml reinstalls.
STAMP="$VENV/.lerobot_tfd-installed"
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$want" ]; then
    log "installing lerobot_tfd and its dependencies into $VENV (LeRobot pulls a CUDA build of torch: a few minutes)"
    if ! "$VENV/bin/python" -m pip install -e ".[test]" > "$VENV/pip-install.log" 2>&1; then
        tail -n 40 "$VENV/pip-install.log" >&2
        echo "[setup] error: pip install failed; the whole log is $VENV/pip-install.log" >&2
        exit 1
    fi
    echo "$want" > "$STAMP"
fi
log "ready: $("$VENV/bin/python" -c 'import lerobot, torch, lerobot_tfd; print(f"lerobot {lerobot.__version__}, torch {torch.__version__}, lerobot_tfd {lerobot_tfd.__version__}")')"
