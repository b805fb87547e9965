#!/usr/bin/env bash
# Put this claim run back where `scripts/paper_claim.sh` resumes it, on a fresh machine: the two fine-tuned
# encoders (their weights, with the train summary and validation metrics that make paper_claim.sh skip their
# training and evaluation) and bench/ (the finished groups' cell records and run states, which the benchmark
# skips) into $OUT, then check that every encoder hashes to the digest it had when its runs were made
# (`encoders/digests.json`, the same as bench/benchmark_config.json's).
#
#   bash benchmarks/results/paper_claim_2026-12-25b/restore.sh          # into the run's own OUT (below)
#   OUT=/data/claim bash benchmarks/results/paper_claim_2026-12-25b/restore.sh   # elsewhere: paths rewritten
#   # then, on the same OUT, the command README.md gives (paper_claim.sh resumes the benchmark)
#
# Without this, a fresh machine spends ~100 minutes retraining the encoders before the first cell. The
# demonstrations and their embeddings are made again by the benchmark (~40 minutes here; they are named by
# the encoders' digests, so they are the same data).
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/../../.." && pwd)"
BIN="${BIN:-$ROOT/.venv/bin}"
SAVED_OUT=/root/lerobot_tfd_runs/paper_claim_2026-12-25  # the OUT its benchmark_config.json names
OUT="${OUT:-$SAVED_OUT}"
OUT="$(mkdir -p "$OUT" && cd "$OUT" && pwd)"

for NAME in tfd_all tfd_time; do
  SRC="$HERE/encoders/$NAME"
  [[ -f "$SRC/encoder/model.safetensors" ]] || { echo "restore.sh: $SRC/encoder/model.safetensors is missing" >&2; exit 2; }
  mkdir -p "$OUT/$NAME"
  rm -rf "$OUT/$NAME/encoder"
  cp -r "$SRC/encoder" "$OUT/$NAME/encoder"
  for F in train_config.json train_summary.json eval_val.json eval_val.txt; do
    [[ -f "$SRC/$F" ]] && cp "$SRC/$F" "$OUT/$NAME/$F"
  done
done
mkdir -p "$OUT/bench"
cp -r "$HERE/bench/." "$OUT/bench/"

# The paths the copies name are the saved OUT's; elsewhere they are rewritten to this OUT, and the digests
# below still decide whether the benchmark may resume.
"$BIN/python" - "$OUT" "$SAVED_OUT" "$HERE/encoders/digests.json" <<'PY'
import json
import sys
from pathlib import Path

import torchvision  # noqa: F401  (before anything imports mujoco)

from lerobot_tfd.benchmark.config import CONFIG_FILE
from lerobot_tfd.benchmark.driver import DIGESTS_KEY, config_from_record
from lerobot_tfd.benchmark.stages import encoder_digest
from lerobot_tfd.rundir import atomic_write_json

out, saved_out = sys.argv[1], sys.argv[2]


def moved(value):
    if isinstance(value, str):
        return out + value[len(saved_out):] if value.startswith(saved_out) else value
    if isinstance(value, list):
        return [moved(v) for v in value]
    if isinstance(value, dict):
        return {k: moved(v) for k, v in value.items()}
    return value


bench = Path(out) / "bench"
if out != saved_out:
    for path in bench.rglob("*.json"):
        atomic_write_json(path, moved(json.loads(path.read_text())))
digests = json.loads(Path(sys.argv[3]).read_text())  # {label: {"encoder": path or name, "digest": ...}}
record = json.loads((bench / CONFIG_FILE).read_text())
cfg = config_from_record(record)
saved = record[DIGESTS_KEY]
if saved != {label: d["digest"] for label, d in digests.items()}:
    sys.exit(f"restore.sh: {bench / CONFIG_FILE}'s digests {saved} are not encoders/digests.json's")
wrong = []
for arm in cfg.arms():
    try:
        digest, saved = encoder_digest(cfg, arm), digests[arm.label]["digest"]
    except Exception as err:  # a damaged weight file: the encoder's own check names it
        sys.exit(f"restore.sh: {arm.label} ({arm.encoder}) cannot be loaded: {err}")
    print(f"{arm.label}: {arm.encoder} digest {digest} (its runs: {saved})")
    if digest != saved:
        wrong.append(arm.label)
if wrong:
    sys.exit(f"restore.sh: {', '.join(wrong)} do not hash to the digests the runs were made with")
print(f"restored into {out}: scripts/paper_claim.sh with OUT={out} resumes the benchmark")
PY
