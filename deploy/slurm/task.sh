#!/bin/bash
# One Slurm task: this rank's preprocessing workers in the background, then its trainer.
# Workers publish to the trainer over /dev/shm of the same node; both read the rank from
# SLURM_PROCID and the data and the plan from the same run config and overrides.
set -euo pipefail
CONFIG=$1
WORKERS=$2
shift 2
JOB="run.job=\"$JOB_NAME\""

for ((w = 0; w < WORKERS; w++)); do
  # --from auto: the next batch of the run's newest checkpoint (0:0 for a new run).
  RAYON_NUM_THREADS=1 scenemotion worker --config "$CONFIG" --worker "$w" --workers "$WORKERS" \
    --from auto --metrics-addr "0.0.0.0:$((9200 + SLURM_LOCALID * WORKERS + w))" "$JOB" "$@" &
done

# With --gpus-per-task=1 each task sees one GPU, index 0; metrics on 9100 + local rank.
export RAYON_NUM_THREADS=${SLURM_CPUS_PER_TASK:-4}
exec scenemotion train --config "$CONFIG" --resume auto "$JOB" data.source=\"workers\" \
  "data.workers=$WORKERS" backend.device_index=0 metrics.addr=\"0.0.0.0:9100\" "$@"
