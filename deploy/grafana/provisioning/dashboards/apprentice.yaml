apiVersion: 1
providers:
  - name: apprentice
    type: file
    options:
      path: /var/lib/grafana/dashboards
