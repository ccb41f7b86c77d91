groups:
  - name: scenemotion-recording
    rules:
      - record: scenemotion:train_scenes_per_second:sum
        expr: sum by (job) (rate(scenemotion_train_scenes_total[2m]))
      - record: scenemotion:train_step_seconds:p50_5m
        expr: histogram_quantile(0.5, sum by (job, rank, le) (rate(scenemotion_train_step_seconds_bucket[5m])))
      - record: scenemotion:allreduce_seconds:p50_5m
        expr: histogram_quantile(0.5, sum by (job, rank, le) (rate(scenemotion_allreduce_seconds_bucket[5m])))
      - record: scenemotion:data_wait_share:5m
        expr: rate(scenemotion_train_data_wait_seconds_sum[5m]) / rate(scenemotion_train_step_seconds_sum[5m])
      - record: scenemotion:worker_batches_per_second:sum
        expr: sum by (job, rank) (rate(scenemotion_worker_batches_published_total[2m]))

  - name: scenemotion-alerts
    rules:
      - alert: ScenemotionTrainerDown
        expr: up{role="trainer"} == 0
        for: 2m
        labels: {severity: critical}
        annotations:
          summary: "Trainer {{ $labels.instance }} is not answering its metrics endpoint"
      - alert: ScenemotionWorkerDown
        expr: up{role="worker"} == 0
        for: 2m
        labels: {severity: warning}
        annotations:
          summary: "Worker {{ $labels.instance }} is not answering its metrics endpoint (the launcher restarts dead workers)"
      - alert: ScenemotionTrainerStalled
        expr: increase(scenemotion_train_steps_total[10m]) == 0
        for: 5m
        labels: {severity: critical}
        annotations:
          summary: "Rank {{ $labels.rank }} of {{ $labels.job }} has taken no step for 15 minutes"
      - alert: ScenemotionDataStarvation
        expr: scenemotion:data_wait_share:5m > 0.3
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "Rank {{ $labels.rank }} of {{ $labels.job }} waits for data {{ $value | humanizePercentage }} of its step time: add workers"
      - alert: ScenemotionNonFiniteLoss
        # Less the steps f16-mixed skips for an overflow of its scaled gradients (expected; each
        # halves the loss scale), where a trainer exports that counter.
        expr: increase(scenemotion_train_skipped_steps_total[10m]) - (increase(scenemotion_train_overflow_skipped_steps_total[10m]) or 0 * increase(scenemotion_train_skipped_steps_total[10m])) > 0
        labels: {severity: warning}
        annotations:
          summary: "Rank {{ $labels.rank }} of {{ $labels.job }} skipped steps for a NaN or infinite loss or gradient"
      - alert: ScenemotionStepTimeRegression
        expr: scenemotion:train_step_seconds:p50_5m > 1.5 * (scenemotion:train_step_seconds:p50_5m offset 1h)
        for: 15m
        labels: {severity: warning}
        annotations:
          summary: "Median step time of rank {{ $labels.rank }} is 1.5 times what it was an hour ago"
      - alert: ScenemotionAllReduceSlow
        expr: scenemotion:allreduce_seconds:p50_5m > 0.5 * scenemotion:train_step_seconds:p50_5m
        for: 15m
        labels: {severity: warning}
        annotations:
          summary: "Rank {{ $labels.rank }} spends over half its step in the gradient all-reduce"
      - alert: ScenemotionCollectiveWaitHigh
        expr: scenemotion_allreduce_wait_ratio > 0.5
        for: 15m
        labels: {severity: warning}
        annotations:
          summary: "Rank {{ $labels.rank }} of {{ $labels.job }} is blocked on collectives {{ $value | humanizePercentage }} of its step time"
