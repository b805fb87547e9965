# Shared by scripts/setup.sh and scripts/test_lerobot061.sh (sourced, not run).

log() { printf '\033[1m[%s]\033[0m %s\n' "${LOG_TAG:-setup}" "$*"; }

# libosmesa6: MuJoCo's headless software renderer (MUJOCO_GL=osmesa); libgl1/libglu1: OpenGL loaders;
# ffmpeg: shared libraries torchcodec needs to decode video; slurm-wlm, munge: the one-node SLURM cluster of
# the `slurm` tests (scripts/slurm_cluster.sh; Debian 12: Slurm 22.05, ~10 s to install). Installed with
# apt-get when missing.
install_system_packages() {
    local packages=(libosmesa6 libgl1 libglu1-mesa ffmpeg slurm-wlm munge) missing=() p sudo=""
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
    check_free_disk "$venv"
    log "installing into $venv: $* (LeRobot pulls a CUDA build of torch: a few minutes)"
    # --no-cache-dir: pip's cache would keep a second copy of the ~3.5 GB of torch/CUDA wheels.
    if ! "$venv/bin/python" -m pip install --no-cache-dir "$@" > "$venv/pip-install.log" 2>&1; then
        tail -n 40 "$venv/pip-install.log" >&2
        if grep -q "No space left on device" "$venv/pip-install.log"; then
            echo "[${LOG_TAG:-setup}] error: the disk filled up during pip install into $venv:" \
                 "$(free_disk_report "$venv"); free some space and run again" >&2
        fi
        echo "[${LOG_TAG:-setup}] error: pip install failed; the whole log is $venv/pip-install.log" >&2
        return 1
    fi
    echo "$want" > "$stamp"
}

# DIST: pytest-xdist's flags for TEST_WORKERS workers (default 2, one per core of this machine; tests/conftest.py
# pins each to one thread), test files handed out whole; none for TEST_WORKERS=1 (one process).
# `pytest_dist_flags keep_order`: the files in the order tests/conftest.py gives (its LONGEST_FILES first), not
# xdist's default of the files with the most tests first -- what the LeRobot 0.6.1 job wants (296 against 376 s
# of tests, one after the other on 2026-12-25: its longest test then starts first), not the two parts of the
# main job (367 / 560 s in that order, 340 / 506 s in xdist's, the same hour).
pytest_dist_flags() {
    DIST=()
    [ "${TEST_WORKERS:-2}" -gt 1 ] && DIST=(-n "${TEST_WORKERS:-2}" --dist loadfile)
    [ "${TEST_WORKERS:-2}" -gt 1 ] && [ "${1:-}" = keep_order ] && DIST+=(--no-loadscope-reorder)
    return 0
}

# Megabytes free on the filesystem that holds DIR.
free_mb() {
    df -Pm "$1" | awk 'NR==2 {print $4}'
}

# What a fresh install takes (measured here: see DISK_NEEDED_MB) against what is free, in words.
free_disk_report() {
    local dir="$1" tmp="${TMPDIR:-/tmp}"
    echo "$(free_mb "$dir") MB free under $dir, $(free_mb "$tmp") MB under $tmp"
}

# A fresh virtualenv with LeRobot and its CUDA build of torch peaks at about DISK_NEEDED_MB on disk (the venv
# plus pip's downloaded wheels in $TMPDIR); say so before pip fails half-way.  A seeded venv (seed_torch_from)
# needs far less, so this only warns.
DISK_NEEDED_MB="${DISK_NEEDED_MB:-9000}"
check_free_disk() {
    local venv="$1" free
    free=$(free_mb "$venv")
    if [ "$free" -lt "$DISK_NEEDED_MB" ]; then
        echo "[${LOG_TAG:-setup}] warning: only $(free_disk_report "$venv"); a fresh install of LeRobot with" \
             "torch peaks at about $DISK_NEEDED_MB MB" >&2
    fi
}

# seed_torch_from SRC_VENV DST_VENV: hard-link torch, torchvision, triton and the NVIDIA/CUDA wheels (~5.4 GB,
# the same releases in both LeRobot versions' installs) from SRC into the fresh DST (scripts/seed_venv.py), so
# pip finds them installed and neither downloads nor copies them again.  Does nothing when SRC has no torch,
# DST already has one, the Pythons differ, or the two are on different filesystems (pip then installs anew).
seed_torch_from() {
    local src dst linked
    [ -x "$1/bin/python" ] && [ -x "$2/bin/python" ] || return 0
    src=$("$1/bin/python" -c 'import sysconfig; print(sysconfig.get_path("purelib"))')
    dst=$("$2/bin/python" -c 'import sysconfig; print(sysconfig.get_path("purelib"))')
    [ "$(basename "$(dirname "$src")")" = "$(basename "$(dirname "$dst")")" ] || return 0  # same Python
    [ -d "$src/torch" ] && [ ! -e "$dst/torch" ] || return 0
    linked=$("$1/bin/python" scripts/seed_venv.py "$src" "$dst") || return 0
    log "hard-linked from $1 (no second copy on disk): $linked"
}

# launcher_flags OUT: the `lerobot-tfd-benchmark` flags of the launcher the environment names, into the array
# LAUNCH (LAUNCHER=sequential | local (WORKERS) | slurm (PARTITION, CPUS_PER_TASK, MEM_GB, GPUS_PER_TASK,
# TIMEOUT_MIN, MAX_PARALLEL, CELLS_PER_JOB, SLURM_SETUP, WAIT; logs under OUT/slurm); THREADS_PER_RUN).
launcher_flags() {
    local out="$1"
    LAUNCHER="${LAUNCHER:-sequential}"
    LAUNCH=(--launcher.type="$LAUNCHER")
    case "$LAUNCHER" in
      sequential) ;;
      local) LAUNCH+=(--launcher.workers="${WORKERS:-2}") ;;
      slurm)
        LAUNCH+=(--launcher.cpus_per_task="${CPUS_PER_TASK:-2}" --launcher.mem_gb="${MEM_GB:-8}"
          --launcher.gpus_per_task="${GPUS_PER_TASK:-0}" --launcher.timeout_min="${TIMEOUT_MIN:-120}"
          --launcher.max_parallel="${MAX_PARALLEL:-16}" --launcher.cells_per_job="${CELLS_PER_JOB:-1}"
          --launcher.setup="${SLURM_SETUP:-[]}" --launcher.wait="${WAIT:-true}"
          --launcher.logs_dir="$out/slurm")
        [[ -n "${PARTITION:-}" ]] && LAUNCH+=(--launcher.partition="$PARTITION") ;;
      *) echo "${LOG_TAG:-launcher}: LAUNCHER must be sequential, local or slurm, got '$LAUNCHER'" >&2; return 2 ;;
    esac
    [[ -n "${THREADS_PER_RUN:-}" ]] && LAUNCH+=(--threads_per_run="$THREADS_PER_RUN")
    return 0
}
