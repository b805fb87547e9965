#!/usr/bin/env bash
# The paper's claim, measured with power: does TFD fine-tuning make a pretrained encoder better for
# MetaWorld manipulation?  Base = the ImageNet EfficientNet-Lite0 (real weights); against it the same base
# fine-tuned with TFD on all three tasks (`all`) and on the temporal task alone (`time`).
#
#   scripts/paper_claim.sh                      # everything, into outputs/paper_claim (~6 h on a 2-core CPU)
#   OUT=/data/claim scripts/paper_claim.sh      # elsewhere; rerun the same command to resume after a stop
#
# Steps (each resumes or is skipped when done):
#   1. lerobot-tfd-synth  -- simulated FHO clips (FHO_ROOT=<Ego4D FHO> fine-tunes on real Ego4D instead);
#   2. lerobot-tfd-train  -- fine-tuning of the base, --decoder.tasks=all and --decoder.tasks=time (with their
#      learning curves), then lerobot-tfd-eval-fho: each one's perceptual metrics beside the trivial baselines;
#   3. lerobot-tfd-benchmark -- the three encoders x 3 MetaWorld tasks x one view x 3 training seeds, R3M's
#      protocol on embedded demonstrations; every policy evaluated on the same start states, paired
#      differences against the base (hierarchical bootstrap over seeds and episodes), >= 50 paired episodes
#      per run at the final evaluation; with HELDOUT_DEMOS, every run's offline action error and every
#      encoder's state probe and CKA on held-out demonstrations.
# Knobs (environment): OUT, FHO_ROOT, TASKS (JSON list), VIEW, SEEDS (JSON list), IMAGE_SIZE, FT_STEPS, FT_BATCH,
# FT_LR, FT_WARMUP, FT_EVAL_FREQ, BC_STEPS, EVAL_EVERY, EVAL_EPISODES, FINAL_EPISODES, EVAL_BATCH, EVAL_ASYNC,
# DEVICE, HELDOUT_DEMOS; STOP_AFTER=encoders stops after 2;
# TABLE_ONLY=true writes bench/results_so_far.md from the (task, seed) groups every encoder has finished (while
# the run goes on, or after a stop) and trains nothing.
# Where the cells -- (task, seed) x the three encoders -- run: LAUNCHER=sequential (default, this process),
# LAUNCHER=local (WORKERS processes here), LAUNCHER=slurm (submitit job arrays: PARTITION, CPUS_PER_TASK, MEM_GB,
# GPUS_PER_TASK, TIMEOUT_MIN, MAX_PARALLEL, CELLS_PER_JOB, SLURM_SETUP (a JSON list of shell lines), WAIT=false to
# submit and return; rerun the same command to wait and aggregate). THREADS_PER_RUN pins torch's threads in every
# cell (default: the launcher's share). The power-sized run the README describes:
#   LAUNCHER=slurm MAX_PARALLEL=64 CPUS_PER_TASK=2 SEEDS="$(python3 -c 'print(list(range(160)))')" \
#     EVAL_EPISODES=10 FINAL_EPISODES=10 scripts/paper_claim.sh
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BIN="${BIN:-$HERE/.venv/bin}"
source "$HERE/scripts/lib.sh"
OUT="${OUT:-$HERE/outputs/paper_claim}"
# hammer first: the ImageNet base alone is near the ceiling on the other two (drawer-open 96 % of 50 episodes
# at step 5000, button-press-topdown 100 % of 10 at step 2500; seed 0), where no gain can show.
TASKS="${TASKS:-[\"hammer-v3\", \"button-press-topdown-v3\", \"drawer-open-v3\"]}"
VIEW="${VIEW:-left}"
SEEDS="${SEEDS:-[0, 1, 2]}"
IMAGE_SIZE="${IMAGE_SIZE:-112}"
# The fine-tuning budget of the budget search (scripts/tfd_budget.sh, benchmarks/results/tfd_budget_2026-12-24):
# 1500 steps at batch 8, AdamW 3e-4 with 100 warm-up steps and a cosine decay, on simulated clips of six tasks.
FT_STEPS="${FT_STEPS:-1500}"
FT_BATCH="${FT_BATCH:-8}"
FT_LR="${FT_LR:-3e-4}"
FT_WARMUP="${FT_WARMUP:-100}"
FT_EVAL_FREQ="${FT_EVAL_FREQ:-150}"  # the learning curves (validation OSCC / PNR / SCOD every so many steps)
BC_STEPS="${BC_STEPS:-5000}"
EVAL_EVERY="${EVAL_EVERY:-2500}"
EVAL_EPISODES="${EVAL_EPISODES:-10}"
FINAL_EPISODES="${FINAL_EPISODES:-50}"
EVAL_BATCH="${EVAL_BATCH:-10}"
HELDOUT_DEMOS="${HELDOUT_DEMOS:-5}"  # held-out expert episodes per task: every run's offline action error
EVAL_ASYNC="${EVAL_ASYNC:-true}"  # async envs: 5.95 vs 5.51 episodes/min at batch 10 here (benchmarks/eval_speed.py)
DEVICE="${DEVICE:-cpu}"
BASE=imagenet-efficientnet-lite0
export MUJOCO_GL="${MUJOCO_GL:-osmesa}" HF_HUB_OFFLINE=1
TABLE_ONLY="${TABLE_ONLY:-false}"
mkdir -p "$OUT"

# 1. the fine-tuning clips (those of the budget search)
FT_TASKS='["drawer-open-v3", "button-press-topdown-v3", "door-open-v3", "window-open-v3", "drawer-close-v3",
  "faucet-open-v3"]'
FHO="${FHO_ROOT:-$OUT/sim_fho}"
if [[ "$TABLE_ONLY" != true && -z "${FHO_ROOT:-}" && ! -f "$FHO/meta.json" ]]; then
  "$BIN/lerobot-tfd-synth" --out="$FHO" --overwrite=true --seed=0 --image_size="$IMAGE_SIZE" --window=32 \
    --tasks="$FT_TASKS" \
    --train_rollouts=8 --val_rollouts=4 --train_perturbed=3 --val_perturbed=2
fi

# 2. the two fine-tuned encoders
for TASK in all time; do
  FT="$OUT/tfd_$TASK"
  [[ -f "$FT/train_summary.json" || "$TABLE_ONLY" == true ]] && continue
  RESUME=false; [[ -d "$FT/checkpoints/last" ]] && RESUME=true
  [[ "$RESUME" == false && -e "$FT" ]] && rm -rf "$FT"
  "$BIN/lerobot-tfd-train" --encoder="$BASE" --decoder.tasks="$TASK" --decoder.num_frames=8 \
    --data.root="$FHO" --data.image_size="$IMAGE_SIZE" --steps="$FT_STEPS" --batch_size="$FT_BATCH" \
    --lr="$FT_LR" --warmup_steps="$FT_WARMUP" --eval_freq="$FT_EVAL_FREQ" --log_freq=50 \
    --save_freq="$FT_EVAL_FREQ" --keep_checkpoints=2 --seed=0 --output_dir="$FT" --resume="$RESUME"
done
# ... and what each learned: its perceptual metrics on the validation clips beside the trivial baselines
for TASK in all time; do
  [[ -f "$OUT/tfd_$TASK/eval_val.json" || "$TABLE_ONLY" == true ]] && continue
  "$BIN/lerobot-tfd-eval-fho" --run="$OUT/tfd_$TASK" --split=val --num_workers=2 \
    --output="$OUT/tfd_$TASK/eval_val.json" > "$OUT/tfd_$TASK/eval_val.txt"
done

[[ "${STOP_AFTER:-}" == encoders ]] && exit 0

# 3. the comparison, on the chosen launcher
LOG_TAG=paper_claim.sh
launcher_flags "$OUT/bench" || exit 2
RESUME=false; [[ -f "$OUT/bench/benchmark_config.json" ]] && RESUME=true
"$BIN/lerobot-tfd-benchmark" --table_only="$TABLE_ONLY" \
  --encoders="[\"$BASE\", \"$OUT/tfd_all/encoder\", \"$OUT/tfd_time/encoder\"]" \
  --labels='["imagenet", "imagenet+tfd(all)", "imagenet+tfd(time)"]' \
  --suite=metaworld --tasks="$TASKS" --views="[\"$VIEW\"]" --seeds="$SEEDS" --image_size="$IMAGE_SIZE" \
  --steps="$BC_STEPS" --eval_every="$EVAL_EVERY" --eval.n_episodes="$EVAL_EPISODES" \
  --eval.final_n_episodes="$FINAL_EPISODES" --eval.batch_size="$EVAL_BATCH" --eval.async_envs="$EVAL_ASYNC" \
  --device="$DEVICE" --heldout_demos="$HELDOUT_DEMOS" \
  --data_dir="$OUT/demos" --output_dir="$OUT/bench" --resume="$RESUME" "${LAUNCH[@]}"
