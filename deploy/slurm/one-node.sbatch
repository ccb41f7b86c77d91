#!/bin/bash
# One node, one trainer task per GPU, each with its own preprocessing workers.
#   sbatch deploy/slurm/one-node.sbatch configs/train-paper.toml data.train=/data/womd/training data.val=/data/womd/validation
#SBATCH --job-name=scenemotion
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=8
#SBATCH --output=%x-%j.out
set -euo pipefail

CONFIG=${1:?usage: sbatch one-node.sbatch CONFIG [key=value...]}
shift
WORKERS=${WORKERS:-4}

# Every task of the job shares the token and the store's address (rank 0's node; the trainer
# reads SLURM_PROCID, SLURM_NTASKS, SLURM_LOCALID and the node list itself).
export SCENEMOTION_JOB_TOKEN=${SCENEMOTION_JOB_TOKEN:-$(head -c 16 /dev/urandom | od -An -tx1 | tr -d ' \n')}
export MASTER_PORT=${MASTER_PORT:-29500}
export JOB_NAME="scenemotion-${SLURM_JOB_ID}"

srun --kill-on-bad-exit=1 deploy/slurm/task.sh "$CONFIG" "$WORKERS" "$@"
