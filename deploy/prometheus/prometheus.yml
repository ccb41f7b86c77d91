# Prometheus for scenemotion jobs. `scenemotion launch` writes file-based service discovery
# to <run.out>/prometheus/targets.json; mount that folder at /targets (compose.yaml does).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - rules.yml

scrape_configs:
  # Trainers and workers started by `scenemotion launch`.
  - job_name: scenemotion
    # Our metrics carry their own `job` (the run's job name) and `rank` labels: keep them.
    honor_labels: true
    file_sd_configs:
      - files:
          - /targets/*.json
        refresh_interval: 30s

  # A static example: trainers started by hand, by Slurm or elsewhere (one target per rank;
  # `metrics.addr` port + local rank).
  - job_name: scenemotion-static
    honor_labels: true
    static_configs:
      - targets: ["127.0.0.1:19100", "127.0.0.1:19101"]
        labels:
          role: trainer

  # NVIDIA's DCGM exporter on each GPU node (the dashboard's GPU panels).
  - job_name: dcgm
    static_configs:
      - targets: ["127.0.0.1:9400"]
