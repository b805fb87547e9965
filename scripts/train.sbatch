#!/usr/bin/env bash
# Fusion fine-tuning (`lerobot-tfd-train`, on Accelerate) as a SLURM job: one `accelerate launch` per node
# (srun, one task per node), each starting that node's processes; they meet at the job's first node. The
# arguments after the script are lerobot_tfd.train's. Resources go on the sbatch line, e.g. paper scale on
# two 8-GPU nodes:
#
#   sbatch --nodes=2 --gpus-per-node=8 --cpus-per-task=64 --time=24:00:00 scripts/train.sbatch \
#       --encoder=egovlp-timesformer --encoder_weights=egovlp.pth --data.root=/data/ego4d/v2 \
#       --decoder.num_frames=16 --batch_size=13 --lr=3e-5 --steps=60000 --output_dir=outputs/tfd_egovlp
#
# PROCS_PER_NODE: processes per node (default: the node's GPUs, SLURM_GPUS_ON_NODE; on a CPU-only node set it,
# e.g. --export=ALL,PROCS_PER_NODE=2). MAIN_PORT: the rendezvous port (default 29500 + the job id mod 1000).
# SETUP: shell lines run first on every node (`module load cuda`, `source .venv/bin/activate`).
#
#SBATCH --job-name=lerobot-tfd-train
#SBATCH --ntasks-per-node=1
#SBATCH --output=%x-%j.out
#SBATCH --requeue
set -euo pipefail
eval "${SETUP:-}"

export PROCS_PER_NODE="${PROCS_PER_NODE:-${SLURM_GPUS_ON_NODE:-1}}"
MAIN_HOST=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
export MAIN_HOST MAIN_PORT="${MAIN_PORT:-$((29500 + SLURM_JOB_ID % 1000))}"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-$(( ${SLURM_CPUS_PER_TASK:-$PROCS_PER_NODE} / PROCS_PER_NODE ))}"
[ "$OMP_NUM_THREADS" -ge 1 ] || OMP_NUM_THREADS=1
echo "[train.sbatch] job $SLURM_JOB_ID: $SLURM_NNODES node(s) x $PROCS_PER_NODE process(es), main $MAIN_HOST:$MAIN_PORT"

# A requeued job (preempted, or `scontrol requeue`) continues from its last checkpoint, once it has one.
if [ "${SLURM_RESTART_COUNT:-0}" -gt 0 ]; then
    for arg in "$@"; do
        case "$arg" in --output_dir=*) [ -e "${arg#--output_dir=}/checkpoints/last" ] && set -- "$@" --resume=true ;; esac
    done
fi

# More than one process: Accelerate's distributed launcher (`--multi_gpu`; torchrun underneath, NCCL on GPUs,
# gloo on CPU-only nodes). The machine rank is per node, so it is read inside the step (SLURM_NODEID).
export DISTRIBUTED=""
[ $((SLURM_NNODES * PROCS_PER_NODE)) -gt 1 ] && DISTRIBUTED="--multi_gpu"
srun --kill-on-bad-exit=1 bash -c 'exec accelerate launch $DISTRIBUTED \
    --num_machines "$SLURM_NNODES" --machine_rank "$SLURM_NODEID" \
    --num_processes $((SLURM_NNODES * PROCS_PER_NODE)) \
    --main_process_ip "$MAIN_HOST" --main_process_port "$MAIN_PORT" \
    --num_cpu_threads_per_process "$OMP_NUM_THREADS" \
    -m lerobot_tfd.train "$@"' train.sbatch "$@"
