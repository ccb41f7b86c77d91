# Prometheus and Grafana next to a run on this machine:
#   docker compose -f deploy/compose.yaml up -d
# then open http://127.0.0.1:3000 (admin / admin). Host networking lets Prometheus scrape the
# trainers and workers on 127.0.0.1. RUN_OUT is the run folder (`run.out`) whose targets
# `scenemotion launch` writes: RUN_OUT=runs/paper docker compose -f deploy/compose.yaml up -d
services:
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
