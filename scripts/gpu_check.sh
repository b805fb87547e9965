#!/usr/bin/env bash
# The GPU check (benchmarks/gpu_check.py): bf16 vs fp32 TFD fine-tuning steps/s, the embedding pass's frames/s,
# CPU-vs-GPU agreement of embeddings (fp32, TF32 off, rel <= 1e-3) and a lerobot-eval batch with MUJOCO_GL=egl,
# as one markdown table, also written to ${OUT:-outputs/gpu_check}/gpu_check.md and gpu_check.json. A few
# minutes on one H100 (each row has a time budget; at most about 7 in all).
#
#   scripts/gpu_check.sh               # run it as it is, from the repo root
#   OUT=/tmp/gpu scripts/gpu_check.sh  # the table and its JSON elsewhere
#
# Python: .venv/bin/python when it exists (made by scripts/setup.sh: every row runs), else python3 (any
# machine whose python3 has torch, timm, torchvision, scipy, safetensors and huggingface_hub, such as a bare
# GPU box: the lerobot-eval row then says it is skipped). Without a GPU it prints "no GPU: skipped" and exits
# 0; it exits 1 when a row failed, after printing the whole table.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
out="$(realpath -m "${OUT:-$root/outputs/gpu_check}")"  # a relative OUT: from where the script was called
cd "$root"
if [ -x .venv/bin/python ]; then py=.venv/bin/python; else py=python3; fi
exec "$py" -m benchmarks.gpu_check --out "$out" "$@"
