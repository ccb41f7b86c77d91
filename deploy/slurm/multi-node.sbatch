#!/bin/bash
# Several nodes, one trainer task per GPU; the same task script as on one node.
#   sbatch --nodes=4 deploy/slurm/multi-node.sbatch configs/train-paper.toml data.train=/data/womd/training
#SBATCH --job-name=scenemotion
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=8
#SBATCH --output=%x-%j.out
set -euo pipefail

CONFIG=${1:?usage: sbatch multi-node.sbatch CONFIG [key=value...]}
shift
WORKERS=${WORKERS:-4}

export SCENEMOTION_JOB_TOKEN=${SCENEMOTION_JOB_TOKEN:-$(head -c 16 /dev/urandom | od -An -tx1 | tr -d ' \n')}
# Rank 0 runs on the first node of the allocation; its store listens on MASTER_PORT.
export MASTER_ADDR=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
export MASTER_PORT=${MASTER_PORT:-29500}
export JOB_NAME="scenemotion-${SLURM_JOB_ID}"

# run.out must be on a file system every node sees: rank 0 writes checkpoints, all ranks
# resume from them.
srun --kill-on-bad-exit=1 deploy/slurm/task.sh "$CONFIG" "$WORKERS" "$@"
