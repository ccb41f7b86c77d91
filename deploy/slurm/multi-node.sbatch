#!/bin/bash
# Several nodes, one trainer task per GPU; the same task script as on one node.
#   sbatch --nodes=4 deploy/slurm/multi-node.sbatch configs/train-paper.toml 'data.train=["/data/womd/training"]'
#SBATCH --job-name=scenemotion
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=8
#SBATCH --output=%x-%j.out
#SBATCH --open-mode=append
# A 24-hour job that asks its trainers to checkpoint 10 minutes before the limit (the paper's
# model saves in seconds; the margin covers a validation in flight), then requeues itself:
# the next job resumes from that checkpoint, until the schedule is complete.
#SBATCH --time=24:00:00
#SBATCH --signal=USR1@600
#SBATCH --requeue
set -euo pipefail

CONFIG=${1:?usage: sbatch multi-node.sbatch CONFIG [key=value...]}
shift
WORKERS=${WORKERS:-4}

export SCENEMOTION_JOB_TOKEN=${SCENEMOTION_JOB_TOKEN:-$(head -c 16 /dev/urandom | od -An -tx1 | tr -d ' \n')}
# Rank 0 runs on the first node of the allocation; its store listens on MASTER_PORT.
export MASTER_ADDR=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
export MASTER_PORT=${MASTER_PORT:-29500}
export JOB_NAME="scenemotion-${SLURM_JOB_ID}"
# The output file is appended to by every start of the job; each says which it is.
echo "job $SLURM_JOB_ID: start $((${SLURM_RESTART_COUNT:-0} + 1)) on $SLURM_JOB_NODELIST at $(date -Is)"

# run.out must be on a file system every node sees: rank 0 writes checkpoints, all ranks
# resume from them.
# No --kill-on-bad-exit: a stopped rank exits with 75 only after rank 0's checkpoint is written,
# and a crashed rank stops its peers within distributed.timeout_s anyway.
status=0
srun deploy/slurm/task.sh "$CONFIG" "$WORKERS" "$@" || status=$?
if [ "$status" -eq 75 ]; then
  # Stopped on request with a checkpoint (time limit, preemption): go on in a new job.
  echo "stopped on request at a checkpoint; requeueing job $SLURM_JOB_ID"
  scontrol requeue "$SLURM_JOB_ID"
fi
exit "$status"
