# Prometheus scrapes the server's /metrics on its HTTP port (8080).
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: apprentice
    metrics_path: /metrics
    static_configs:
      - targets: ["server:8080"]
