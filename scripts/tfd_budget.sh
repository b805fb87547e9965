#!/usr/bin/env bash
# Where do the three perceptual tasks plateau? Fusion fine-tuning of the ImageNet EfficientNet-Lite0 on
# simulated FHO clips at 112 px, validated every EVAL_FREQ steps (the learning curves), then scored by
# lerobot-tfd-eval-fho beside the trivial baselines and the same decoder on the frozen base, with 95 %
# intervals. Every step resumes or is skipped when done: rerun the same command after a stop.
#
#   scripts/tfd_budget.sh                       # into outputs/tfd_budget
#   STEPS=4000 LR=3e-4 NAME=lr3e-4 scripts/tfd_budget.sh   # another budget beside it, same clips
#
# Knobs (environment): OUT, NAME (the run's folder), DATA (the clips' folder in OUT; clips made with other
# settings than asked are refused, never reused), TASKS (JSON list of lerobot-tfd-synth tasks),
# TRAIN_ROLLOUTS, VAL_ROLLOUTS, TRAIN_PERTURBED, VAL_PERTURBED, IMAGE_SIZE, FRAMES, STEPS, BATCH, LR, WARMUP,
# EVAL_FREQ, FROZEN=false to skip the frozen-base run, TRAIN_FLAGS (more lerobot-tfd-train flags for both runs,
# e.g. "--decoder.pnr_weight=3"), TEST_SEED (also score the runs on held-out clips of that lerobot-tfd-synth
# seed -- a set no budget was chosen on -- made in <OUT>/sim_fho_<IMAGE_SIZE>px_test_seed<TEST_SEED> with
# TEST_ROLLOUTS=16 state changes and TEST_PERTURBED=8 perturbed rollouts per task in its val split, into
# eval_test.json; or TEST_ROOT=<clips made elsewhere>). Writes <OUT>/<NAME>/summary.md: the wall times, the
# final metrics with their intervals against every baseline, and the curve (<OUT>/<NAME>/tfd/learning_curves.png).
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BIN="${BIN:-$HERE/.venv/bin}"
OUT="${OUT:-$HERE/outputs/tfd_budget}"
TASKS="${TASKS:-[\"drawer-open-v3\", \"button-press-topdown-v3\", \"door-open-v3\", \"window-open-v3\", \"drawer-close-v3\", \"faucet-open-v3\"]}"
IMAGE_SIZE="${IMAGE_SIZE:-112}"
FRAMES="${FRAMES:-8}"
STEPS="${STEPS:-2000}"
BATCH="${BATCH:-8}"
LR="${LR:-1e-4}"
WARMUP="${WARMUP:-100}"
EVAL_FREQ="${EVAL_FREQ:-200}"
NAME="${NAME:-steps${STEPS}_lr${LR}_b${BATCH}}"
BASE=imagenet-efficientnet-lite0
export MUJOCO_GL="${MUJOCO_GL:-osmesa}" HF_HUB_OFFLINE=1
mkdir -p "$OUT/$NAME"
log() { printf '\033[1m[budget]\033[0m %s\n' "$*"; }
seconds() { local t0=$1; echo $(( $(date +%s) - t0 )); }

FHO="$OUT/${DATA:-sim_fho_${IMAGE_SIZE}px}"
SYNTH_WANT="{\"tasks\": $TASKS, \"train_rollouts\": ${TRAIN_ROLLOUTS:-8}, \"val_rollouts\": ${VAL_ROLLOUTS:-4}, \
\"train_perturbed\": ${TRAIN_PERTURBED:-3}, \"val_perturbed\": ${VAL_PERTURBED:-2}, \"image_size\": $IMAGE_SIZE, \
\"window\": 32}"
if [[ -f "$FHO/meta.json" ]]; then  # clips made with other knobs are never used in their place
    "$BIN/python" - "$FHO/meta.json" "$SYNTH_WANT" <<'PY'
import json, sys
made, want = json.load(open(sys.argv[1]))["config"], json.loads(sys.argv[2])
differ = [f"{k}: {made.get(k)!r} there, {v!r} asked" for k, v in want.items() if made.get(k) != v]
if differ:
    sys.exit(f"[budget] error: {sys.argv[1]} holds clips made with other settings ({'; '.join(differ)}): "
             "set DATA=<another folder name> (or OUT) for these")
PY
fi
if [[ ! -f "$FHO/meta.json" ]]; then
    t0=$(date +%s)
    "$BIN/lerobot-tfd-synth" --out="$FHO" --overwrite=true --seed=0 --image_size="$IMAGE_SIZE" --window=32 \
        --tasks="$TASKS" --train_rollouts="${TRAIN_ROLLOUTS:-8}" --val_rollouts="${VAL_ROLLOUTS:-4}" \
        --train_perturbed="${TRAIN_PERTURBED:-3}" --val_perturbed="${VAL_PERTURBED:-2}"
    echo "synth_s=$(seconds "$t0")" > "$FHO.synth_time.txt"
fi

train() {  # train <folder> [extra flags...]
    local dir="$OUT/$NAME/$1" resume=false t0
    shift
    [[ -f "$dir/train_summary.json" ]] && return 0
    [[ -d "$dir/checkpoints/last" ]] && resume=true
    [[ "$resume" == false && -e "$dir" ]] && rm -rf "$dir"
    t0=$(date +%s)
    "$BIN/lerobot-tfd-train" --encoder="$BASE" --decoder.tasks=all --decoder.num_frames="$FRAMES" \
        --data.root="$FHO" --data.image_size="$IMAGE_SIZE" --steps="$STEPS" --batch_size="$BATCH" --lr="$LR" \
        --warmup_steps="$WARMUP" --eval_freq="$EVAL_FREQ" --log_freq=50 --save_freq="$EVAL_FREQ" --keep_checkpoints=2 --seed=0 \
        --output_dir="$dir" --resume="$resume" ${TRAIN_FLAGS:-} "$@"
    echo "$(seconds "$t0")" >> "$OUT/$NAME/$(basename "$dir")_train_s.txt"
}

log "fine-tuning ($NAME)"
train tfd
if [[ "${FROZEN:-true}" == true ]]; then
    log "the same decoder on the frozen base"
    train frozen --freeze_encoder=true
    FROZEN_ARG=(--frozen_base_run="$OUT/$NAME/frozen")
else
    FROZEN_ARG=()
fi
log "perceptual metrics beside the baselines"
"$BIN/lerobot-tfd-eval-fho" --run="$OUT/$NAME/tfd" --split=val --num_workers=2 "${FROZEN_ARG[@]}" \
    --output="$OUT/$NAME/eval_val.json" | tee "$OUT/$NAME/summary.md"
if [[ -n "${TEST_SEED:-}" && -z "${TEST_ROOT:-}" ]]; then
    TEST_ROOT="$OUT/sim_fho_${IMAGE_SIZE}px_test_seed$TEST_SEED"
    if [[ ! -f "$TEST_ROOT/meta.json" ]]; then
        log "held-out clips, seed $TEST_SEED"
        "$BIN/lerobot-tfd-synth" --out="$TEST_ROOT" --overwrite=true --seed="$TEST_SEED" \
            --image_size="$IMAGE_SIZE" --window=32 --tasks="$TASKS" --train_rollouts=1 --train_perturbed=1 \
            --val_rollouts="${TEST_ROLLOUTS:-16}" --val_perturbed="${TEST_PERTURBED:-8}"
    fi
fi
if [[ -n "${TEST_ROOT:-}" ]]; then
    log "... and on the held-out clips of $TEST_ROOT"
    "$BIN/lerobot-tfd-eval-fho" --run="$OUT/$NAME/tfd" --split=val --data_root="$TEST_ROOT" --num_workers=2 \
        "${FROZEN_ARG[@]}" --output="$OUT/$NAME/eval_test.json" | tee "$OUT/$NAME/summary_test.md"
fi
