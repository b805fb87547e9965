#!/usr/bin/env bash
# LeRobot's ACT over three vision backbones, on the same start states: stock ACT's ResNet-18, the ImageNet
# EfficientNet-Lite0, and that Lite0 fine-tuned with TFD -- does a TFD encoder help ACT?
#
#   scripts/act_comparison.sh                  # the CPU size: drawer-open, one seed (~1 h on a 2-core CPU)
#   OUT=/data/act scripts/act_comparison.sh    # elsewhere; rerun the same command to resume after a stop
#   TASKS='["hammer-v3", "button-press-topdown-v3", "drawer-open-v3"]' SEEDS='[0, 1, 2]' DEVICE=cuda \
#     STEPS=20000 BATCH=32 scripts/act_comparison.sh        # the GPU size
#
# The arms (`lerobot-tfd-benchmark --policy.type=tfd_act`, R3M's protocol otherwise: 25 demonstrations per
# task, every policy evaluated on the same env seeds, paired differences against the first arm):
#   act_r18_random (act_r18 with R18_WEIGHTS) -- ACT's own backbone: `r3m-resnet18` is torchvision's ResNet-18
#                   (tests/policies/test_tfd_act.py shows tfd_act over it gives stock ACT's actions and loss to
#                   1e-5). Stock ACT starts it from
#                   torchvision's ImageNet weights, which cannot be fetched without the network: R18_WEIGHTS
#                   names them (an original checkpoint file), `random` (the default) starts it untrained.
#   lite0        -- `imagenet-efficientnet-lite0`, its ImageNet weights installed with the package;
#   lite0+tfd(all) -- TFD_ENCODER, that Lite0 after TFD fine-tuning (default: paper_claim.sh's `all` encoder,
#                   made first with `STOP_AFTER=encoders scripts/paper_claim.sh` when missing).
# Every backbone trains at ACT's `optimizer_lr_backbone` (1e-5) with its BatchNorm frozen, as in ACT.
# Knobs (environment): OUT, TFD_ENCODER, R18_WEIGHTS, TASKS (JSON list), VIEW, SEEDS (JSON list), IMAGE_SIZE,
# STEPS, BATCH, LR (ACT's transformer; its preset 1e-5 is for 100k steps), CHUNK (chunk_size = n_action_steps),
# EPISODES (paired episodes per run), EVAL_BATCH, HELDOUT_DEMOS (the readouts without rollouts), DEVICE, and
# the launcher's (LAUNCHER, WORKERS, THREADS_PER_RUN, the SLURM ones of paper_claim.sh); TABLE_ONLY=true writes
# bench/results_so_far.md and trains nothing.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BIN="${BIN:-$HERE/.venv/bin}"
source "$HERE/scripts/lib.sh"
LOG_TAG=act_comparison.sh
OUT="${OUT:-$HERE/outputs/act_comparison}"
TFD_ENCODER="${TFD_ENCODER:-$HERE/outputs/paper_claim/tfd_all/encoder}"
R18_WEIGHTS="${R18_WEIGHTS:-random}"
TASKS="${TASKS:-[\"drawer-open-v3\"]}"
VIEW="${VIEW:-left}"
SEEDS="${SEEDS:-[0]}"
IMAGE_SIZE="${IMAGE_SIZE:-112}"
STEPS="${STEPS:-1500}"
BATCH="${BATCH:-8}"
LR="${LR:-1e-4}"
CHUNK="${CHUNK:-20}"
EPISODES="${EPISODES:-40}"
EVAL_BATCH="${EVAL_BATCH:-10}"
HELDOUT_DEMOS="${HELDOUT_DEMOS:-5}"  # held-out expert episodes: offline action error, state probe and CKA
DEVICE="${DEVICE:-cpu}"
TABLE_ONLY="${TABLE_ONLY:-false}"
export MUJOCO_GL="${MUJOCO_GL:-osmesa}" HF_HUB_OFFLINE=1
mkdir -p "$OUT"

if [[ "$TABLE_ONLY" != true && ! -f "$TFD_ENCODER/config.json" ]]; then
  if [[ "$TFD_ENCODER" != "$HERE/outputs/paper_claim/tfd_all/encoder" ]]; then
    echo "$LOG_TAG: TFD_ENCODER=$TFD_ENCODER holds no saved encoder (no config.json)" >&2; exit 2
  fi
  STOP_AFTER=encoders "$HERE/scripts/paper_claim.sh"
fi

R18_LABEL=act_r18; [[ "$R18_WEIGHTS" == random ]] && R18_LABEL=act_r18_random
launcher_flags "$OUT/bench" || exit 2
RESUME=false; [[ -f "$OUT/bench/benchmark_config.json" ]] && RESUME=true
"$BIN/lerobot-tfd-benchmark" --table_only="$TABLE_ONLY" \
  --encoders="[\"r3m-resnet18\", \"imagenet-efficientnet-lite0\", \"$TFD_ENCODER\"]" \
  --labels="[\"$R18_LABEL\", \"lite0\", \"lite0+tfd(all)\"]" \
  --encoder_weights="{\"$R18_LABEL\": \"$R18_WEIGHTS\"}" \
  --policy.type=tfd_act \
  --policy.options="{\"chunk_size\": $CHUNK, \"n_action_steps\": $CHUNK, \"optimizer_lr\": $LR}" \
  --suite=metaworld --tasks="$TASKS" --views="[\"$VIEW\"]" --seeds="$SEEDS" --image_size="$IMAGE_SIZE" \
  --steps="$STEPS" --eval_every="$STEPS" --batch_size="$BATCH" --eval.n_episodes="$EPISODES" \
  --eval.final_n_episodes="$EPISODES" --eval.batch_size="$EVAL_BATCH" --device="$DEVICE" \
  --heldout_demos="$HELDOUT_DEMOS" \
  --data_dir="$OUT/demos" --output_dir="$OUT/bench" --resume="$RESUME" "${LAUNCH[@]}"
