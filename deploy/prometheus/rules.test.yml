# Unit tests of rules.yml: each alert fires on the series that should raise it and stays silent
# on a healthy run. `promtool test rules rules.test.yml` (tests/deploy.rs runs it).
rule_files:
  - rules.yml
evaluation_interval: 1m

tests:
  # A trainer's endpoint stops answering after 2 minutes; the other keeps answering.
  - interval: 1m
    input_series:
      - series: 'up{job="scenemotion", instance="127.0.0.1:19100", role="trainer"}'
        values: '1 1 0 0 0 0 0'
      - series: 'up{job="scenemotion", instance="127.0.0.1:19101", role="trainer"}'
        values: '1 1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 3m
        alertname: ScenemotionTrainerDown
        exp_alerts: []
      - eval_time: 5m
        alertname: ScenemotionTrainerDown
        exp_alerts:
          - exp_labels: {severity: critical, job: scenemotion, instance: "127.0.0.1:19100", role: trainer}
            exp_annotations:
              summary: "Trainer 127.0.0.1:19100 is not answering its metrics endpoint"

  # A worker dies; another is healthy.
  - interval: 1m
    input_series:
      - series: 'up{job="scenemotion", instance="127.0.0.1:19102", role="worker"}'
        values: '1 0 0 0 0'
      - series: 'up{job="scenemotion", instance="127.0.0.1:19103", role="worker"}'
        values: '1 1 1 1 1'
    alert_rule_test:
      - eval_time: 4m
        alertname: ScenemotionWorkerDown
        exp_alerts:
          - exp_labels: {severity: warning, job: scenemotion, instance: "127.0.0.1:19102", role: worker}
            exp_annotations:
              summary: "Worker 127.0.0.1:19102 is not answering its metrics endpoint (the launcher restarts dead workers)"

  # Rank 0 stops stepping after 10 minutes; rank 1 steps on.
  - interval: 1m
    input_series:
      - series: 'scenemotion_train_steps_total{job="run", rank="0"}'
        values: '0+10x10 100+0x30'
      - series: 'scenemotion_train_steps_total{job="run", rank="1"}'
        values: '0+10x40'
    alert_rule_test:
      - eval_time: 18m
        alertname: ScenemotionTrainerStalled
        exp_alerts: []
      - eval_time: 30m
        alertname: ScenemotionTrainerStalled
        exp_alerts:
          - exp_labels: {severity: critical, job: run, rank: "0"}
            exp_annotations:
              summary: "Rank 0 of run has taken no step for 15 minutes"

  # Rank 0 waits for data half of its step time, rank 1 a tenth.
  - interval: 1m
    input_series:
      - series: 'scenemotion_train_data_wait_seconds_sum{job="run", rank="0"}'
        values: '0+30x30'
      - series: 'scenemotion_train_step_seconds_sum{job="run", rank="0"}'
        values: '0+60x30'
      - series: 'scenemotion_train_data_wait_seconds_sum{job="run", rank="1"}'
        values: '0+6x30'
      - series: 'scenemotion_train_step_seconds_sum{job="run", rank="1"}'
        values: '0+60x30'
    alert_rule_test:
      - eval_time: 25m
        alertname: ScenemotionDataStarvation
        exp_alerts:
          - exp_labels: {severity: warning, job: run, rank: "0"}
            exp_annotations:
              summary: "Rank 0 of run waits for data 50% of its step time: add workers"

  # Rank 0 skips a step with a non-finite loss at minute 3; rank 1 never does.
  - interval: 1m
    input_series:
      - series: 'scenemotion_train_skipped_steps_total{job="run", rank="0"}'
        values: '0 0 0 1 1 1'
      - series: 'scenemotion_train_skipped_steps_total{job="run", rank="1"}'
        values: '0 0 0 0 0 0'
    alert_rule_test:
      - eval_time: 2m
        alertname: ScenemotionNonFiniteLoss
        exp_alerts: []
      - eval_time: 5m
        alertname: ScenemotionNonFiniteLoss
        exp_alerts:
          - exp_labels: {severity: warning, job: run, rank: "0"}
            exp_annotations:
              summary: "Rank 0 of run skipped steps for a NaN or infinite loss or gradient"

  # An f16-mixed run: rank 0 skips a step for an overflow of its scaled gradients at minute 3
  # (no alert), rank 1 one for a NaN loss at minute 3 (an alert).
  - interval: 1m
    input_series:
      - series: 'scenemotion_train_skipped_steps_total{job="mixed", rank="0"}'
        values: '0 0 0 1 1 1'
      - series: 'scenemotion_train_overflow_skipped_steps_total{job="mixed", rank="0"}'
        values: '0 0 0 1 1 1'
      - series: 'scenemotion_train_skipped_steps_total{job="mixed", rank="1"}'
        values: '0 0 0 1 1 1'
      - series: 'scenemotion_train_overflow_skipped_steps_total{job="mixed", rank="1"}'
        values: '0 0 0 0 0 0'
    alert_rule_test:
      - eval_time: 5m
        alertname: ScenemotionNonFiniteLoss
        exp_alerts:
          - exp_labels: {severity: warning, job: mixed, rank: "1"}
            exp_annotations:
              summary: "Rank 1 of mixed skipped steps for a NaN or infinite loss or gradient"

  # Rank 0's steps take about 0.25 s for an hour, then about 1.5 s; rank 1's stay at 0.25 s.
  # Its all-reduce (about 1.5 s once the steps slow) takes most of each step.
  - interval: 1m
    input_series:
      - series: 'scenemotion_train_step_seconds_bucket{job="run", rank="0", le="0.5"}'
        values: '0+60x60 3600+0x40'
      - series: 'scenemotion_train_step_seconds_bucket{job="run", rank="0", le="1"}'
        values: '0+60x60 3600+0x40'
      - series: 'scenemotion_train_step_seconds_bucket{job="run", rank="0", le="2"}'
        values: '0+60x60 3600+60x40'
      - series: 'scenemotion_train_step_seconds_bucket{job="run", rank="0", le="+Inf"}'
        values: '0+60x60 3600+60x40'
      - series: 'scenemotion_allreduce_seconds_bucket{job="run", rank="0", le="0.5"}'
        values: '0+60x60 3600+0x40'
      - series: 'scenemotion_allreduce_seconds_bucket{job="run", rank="0", le="1"}'
        values: '0+60x60 3600+0x40'
      - series: 'scenemotion_allreduce_seconds_bucket{job="run", rank="0", le="2"}'
        values: '0+60x60 3600+60x40'
      - series: 'scenemotion_allreduce_seconds_bucket{job="run", rank="0", le="+Inf"}'
        values: '0+60x60 3600+60x40'
      - series: 'scenemotion_train_step_seconds_bucket{job="run", rank="1", le="0.5"}'
        values: '0+60x100'
      - series: 'scenemotion_train_step_seconds_bucket{job="run", rank="1", le="1"}'
        values: '0+60x100'
      - series: 'scenemotion_train_step_seconds_bucket{job="run", rank="1", le="2"}'
        values: '0+60x100'
      - series: 'scenemotion_train_step_seconds_bucket{job="run", rank="1", le="+Inf"}'
        values: '0+60x100'
    alert_rule_test:
      - eval_time: 70m
        alertname: ScenemotionStepTimeRegression
        exp_alerts: []
      - eval_time: 85m
        alertname: ScenemotionStepTimeRegression
        exp_alerts:
          - exp_labels: {severity: warning, job: run, rank: "0"}
            exp_annotations:
              summary: "Median step time of rank 0 is 1.5 times what it was an hour ago"
      - eval_time: 85m
        alertname: ScenemotionAllReduceSlow
        exp_alerts:
          - exp_labels: {severity: warning, job: run, rank: "0"}
            exp_annotations:
              summary: "Rank 0 spends over half its step in the gradient all-reduce"

  # Rank 0 is blocked on collectives 70 % of its step, rank 1 10 %.
  - interval: 1m
    input_series:
      - series: 'scenemotion_allreduce_wait_ratio{job="run", rank="0"}'
        values: '0.7x30'
      - series: 'scenemotion_allreduce_wait_ratio{job="run", rank="1"}'
        values: '0.1x30'
    alert_rule_test:
      - eval_time: 10m
        alertname: ScenemotionCollectiveWaitHigh
        exp_alerts: []
      - eval_time: 20m
        alertname: ScenemotionCollectiveWaitHigh
        exp_alerts:
          - exp_labels: {severity: warning, job: run, rank: "0"}
            exp_annotations:
              summary: "Rank 0 of run is blocked on collectives 70% of its step time"
