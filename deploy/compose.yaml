# Prometheus and Grafana next to a run on this machine:
#   docker compose -f deploy/compose.yaml up -d
# then open http://127.0.0.1:3000 (admin / admin). Host networking lets Prometheus scrape the
# trainers and workers on 127.0.0.1. RUN_OUT is the run folder (`run.out`) whose targets
# `scenemotion launch` writes: RUN_OUT=runs/paper docker compose -f deploy/compose.yaml up -d
# The `train` profile adds the job itself from the image (deploy/container/Dockerfile) on this
# machine's GPUs, one trainer and its workers per GPU, with the repository's configs and
# DATA (the folder holding womd/training and womd/validation) mounted:
#   DATA=/path/to/data GPUS=4 docker compose -f deploy/compose.yaml --profile train up -d
services:
  scenemotion:
    image: ghcr.io/scenemotion/scenemotion:0.1.0
    profiles: [train]
    network_mode: host
    ipc: host                  # iceoryx2's shared memory between workers and trainers
    working_dir: /scenemotion      # the image's working directory
    command:
      - launch
      - --config
      - configs/train-paper.toml
      - --trainers
      - ${GPUS:-1}
      - --workers
      - "4"
      - data.train=["/data/womd/training"]
      - data.val=["/data/womd/validation"]
      - data.source="workers"
      - run.out="${RUN_OUT:-runs/default}"
    volumes:
      - ../configs:/scenemotion/configs:ro
      - ../runs:/scenemotion/runs
      - ${DATA:-../data}:/data:ro
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu, compute, utility, graphics]
  prometheus:
    image: prom/prometheus:v2.53.0
    network_mode: host
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --web.listen-address=127.0.0.1:9090
    volumes:
      - ./prometheus:/etc/prometheus:ro
      - ../${RUN_OUT:-runs/default}/prometheus:/targets:ro
  grafana:
    image: grafana/grafana:11.1.0
    network_mode: host
    environment:
      GF_SERVER_HTTP_ADDR: 127.0.0.1
      GF_SERVER_HTTP_PORT: "3000"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
