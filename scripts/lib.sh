# Shared by scripts/setup.sh and scripts/test_lerobot061.sh (sourced, not run).

log() { printf '\033[1m[%s]\033[0m %s\n' "${LOG_TAG:-setup}" "$*"; }

# libosmesa6: MuJoCo's headless software renderer (MUJOCO_GL=osmesa); libgl1/libglu1: OpenGL loaders;
# ffmpeg: shared libraries torchcodec needs to decode video. Installed with apt-get when missing.
install_system_packages() {
    local packages=(libosmesa6 libgl1 libglu1-mesa ffmpeg) missing=() p sudo=""
    for p in "${packages[@]}"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
    done
    [ ${#missing[@]} -eq 0 ] && return 0
    [ "$(id -u)" -ne 0 ] && sudo="sudo"
    if ! command -v apt-get >/dev/null; then
        echo "[${LOG_TAG:-setup}] error: need the system packages ${missing[*]} but apt-get is not available;" \
             "install them by hand" >&2
        return 1
    fi
    log "installing system packages: ${missing[*]}"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
}

# A Python >= 3.12 (LeRobot 0.6.1 and 0.7.1 need it): $PYTHON, python3.12 on PATH, or pyenv's interpreters
# (its shim refuses when 3.12 is not the active version, so the versions folder is searched directly).
find_python() {
    local c
    for c in "${PYTHON:-}" python3.12; do
        [ -n "$c" ] || continue
        if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; assert sys.version_info[:2] >= (3, 12)' 2>/dev/null; then
            command -v "$c"; return 0
        fi
    done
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

# make_venv DIR: a virtualenv at DIR with a Python >= 3.12 (kept when it already has one).
make_venv() {
    local venv="$1" py
    if [ -x "$venv/bin/python" ] && "$venv/bin/python" -c 'import sys; assert sys.version_info[:2] >= (3, 12)' 2>/dev/null; then
        return 0
    fi
    py=$(find_python) || {
        echo "[${LOG_TAG:-setup}] error: LeRobot needs Python >= 3.12 and none was found on PATH or under pyenv;" \
             "install one (e.g. 'pyenv install 3.12') or set PYTHON=/path/to/python3.12" >&2
        return 1
    }
    log "creating $venv with $py"
    rm -rf "$venv"
    "$py" -m venv "$venv"
    "$venv/bin/python" -m pip install -q --upgrade pip
}

# pip_install VENV STAMP_KEY ARGS...: pip install ARGS into VENV unless the same install (pyproject.toml + ARGS)
# finished before; the log goes to VENV/pip-install.log.
pip_install() {
    local venv="$1"; shift
    local stamp="$venv/.lerobot_tfd-installed" want
    want=$( { cat pyproject.toml; echo "$*"; } | sha256sum | cut -d' ' -f1)
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
        return 0
    fi
    log "installing into $venv: $* (LeRobot pulls a CUDA build of torch: a few minutes)"
    if ! "$venv/bin/python" -m pip install "$@" > "$venv/pip-install.log" 2>&1; then
        tail -n 40 "$venv/pip-install.log" >&2
        echo "[${LOG_TAG:-setup}] error: pip install failed; the whole log is $venv/pip-install.log" >&2
        return 1
    fi
    echo "$want" > "$stamp"
}
