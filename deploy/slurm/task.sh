#!/bin/bash
# One Slurm task: this rank's preprocessing workers in the background, then its trainer.
# Workers publish to the trainer over /dev/shm of the same node; both read the rank from
# SLURM_PROCID and the data and the plan from the same run config and overrides.
#
# A stop request reaches every process of the step (Slurm's --signal=USR1 before the time
# limit; SIGTERM at preemption or scancel): the trainer finishes its step, the ranks agree, rank
# 0 writes the checkpoint and every trainer exits with 75 ("stopped, resumable"); the workers
# ignore SIGUSR1 and feed their trainer until then. This script waits for the trainer, then
# stops the workers and exits with the trainer's status, which the batch script requeues on.
set -uo pipefail
CONFIG=$1
WORKERS=$2
shift 2
JOB="run.job=\"$JOB_NAME\""

# This shell only waits; a trap (not an ignore) keeps it alive and leaves the children's
# signals at their defaults, for them to handle.
trap 'true' USR1 TERM INT

workers=()
for ((w = 0; w < WORKERS; w++)); do
  # --from auto: the next batch of the run's newest good checkpoint (0:0 for a new run).
  RAYON_NUM_THREADS=1 scenemotion worker --config "$CONFIG" --worker "$w" --workers "$WORKERS" \
    --from auto --metrics-addr "0.0.0.0:$((19200 + SLURM_LOCALID * WORKERS + w))" "$JOB" "$@" &
  workers+=($!)
done

# With --gpus-per-task=1 each task sees one GPU, index 0; metrics on 19100 + local rank.
export RAYON_NUM_THREADS=${SLURM_CPUS_PER_TASK:-4}
scenemotion train --config "$CONFIG" --resume auto "$JOB" data.source=\"workers\" \
  "data.workers=$WORKERS" backend.device_index=0 metrics.addr=\"0.0.0.0:19100\" "$@" &
trainer=$!

# Prometheus: with SCENEMOTION_TARGETS_DIR set (a folder on a file system that Prometheus's
# file_sd_configs reads, deploy/prometheus/prometheus.yml), each task lists its trainer and
# workers there while it runs, under this node's name.
targets=""
if [ -n "${SCENEMOTION_TARGETS_DIR:-}" ]; then
  host=$(hostname)
  worker_targets=""
  for ((w = 0; w < WORKERS; w++)); do
    worker_targets="$worker_targets${worker_targets:+, }\"$host:$((19200 + SLURM_LOCALID * WORKERS + w))\""
  done
  targets="$SCENEMOTION_TARGETS_DIR/$JOB_NAME-rank$SLURM_PROCID.json"
  mkdir -p "$SCENEMOTION_TARGETS_DIR"
  cat > "$targets.partial" <<JSON
[
  {"targets": ["$host:$((19100 + SLURM_LOCALID))"], "labels": {"role": "trainer", "slurm_job_id": "$SLURM_JOB_ID"}},
  {"targets": [$worker_targets], "labels": {"role": "worker", "slurm_job_id": "$SLURM_JOB_ID"}}
]
JSON
  mv "$targets.partial" "$targets"
fi

# A trapped signal ends `wait` early; wait until the trainer is gone, then take its status.
while kill -0 "$trainer" 2>/dev/null; do
  wait "$trainer"
done
wait "$trainer"
status=$?

if ((${#workers[@]} > 0)); then
  kill -TERM "${workers[@]}" 2>/dev/null
  wait "${workers[@]}" 2>/dev/null
fi
[ -z "$targets" ] || rm -f "$targets"
exit "$status"
