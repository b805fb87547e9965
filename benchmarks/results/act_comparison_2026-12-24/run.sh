set -e
cd /work/main
export MUJOCO_GL=osmesa
.venv/bin/lerobot-tfd-benchmark \
  --encoders='["r3m-resnet18", "imagenet-efficientnet-lite0", "outputs/paper_claim_2026-12-24/tfd_all/encoder"]' \
  --labels='["act_r18_random", "lite0", "lite0+tfd(all)"]' \
  --encoder_weights='{"act_r18_random": "random"}' \
  --policy.type=tfd_act --policy.options='{"chunk_size": 20, "n_action_steps": 20, "optimizer_lr": 1e-4}' \
  --suite=metaworld --tasks='["drawer-open-v3"]' --views='["left"]' --seeds='[0]' \
  --steps=$STEPS --eval_every=$STEPS --eval.n_episodes=$EPS --eval.final_n_episodes=$EPS \
  --image_size=112 --data_dir=$DATA --output_dir=$OUT --threads_per_run=$THREADS $EXTRA
