#!/bin/bash
# policy_speed (parts 1-2) and eval_speed --quick, before (8ffa2e2, issue 25's base) and after (HEAD), interleaved
set -u
cd /work/main
export MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa
OUTD=${OUTD:-/tmp/speed25}
PY=/work/main/.venv/bin/python
for i in 1 2; do
  (cd /tmp/old8ffa && PYTHONPATH=/tmp/old8ffa $PY benchmarks/policy_speed.py --no-end_to_end) > $OUTD/policy_before_$i.txt 2>$OUTD/policy_before_$i.err
  $PY benchmarks/policy_speed.py --no-end_to_end > $OUTD/policy_after_$i.txt 2>$OUTD/policy_after_$i.err
done
(cd /tmp/old8ffa && PYTHONPATH=/tmp/old8ffa $PY benchmarks/eval_speed.py --quick) > $OUTD/eval_before.txt 2>$OUTD/eval_before.err
$PY benchmarks/eval_speed.py --quick > $OUTD/eval_after.txt 2>$OUTD/eval_after.err
echo done > $OUTD/finished
