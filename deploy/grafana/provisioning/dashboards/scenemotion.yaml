apiVersion: 1
providers:
  - name: scenemotion
    folder: scenemotion
    type: file
    options:
      path: /var/lib/grafana/dashboards
