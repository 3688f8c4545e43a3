# The server, a run, two rollout workers, Prometheus and Grafana:
#   docker compose -f deploy/compose.yaml up --build
# Then: runs at http://localhost:8080/v1/runs, Grafana at http://localhost:3000 (admin/admin).
# Set real tokens in the environment before exposing anything (16+ characters each).
x-tokens: &tokens
  APPRENTICE_ADMIN_TOKEN: ${APPRENTICE_ADMIN_TOKEN:-compose-admin-token-change-me}
  APPRENTICE_WORKER_TOKEN: ${APPRENTICE_WORKER_TOKEN:-compose-worker-token-change-me}

services:
  server:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: apprentice:latest
    command: ["serve", "--config", "/etc/apprentice/apprentice.toml"]
    environment:
      APPRENTICE_LOG_FORMAT: json
      APPRENTICE_TOKENS: "admin:${APPRENTICE_ADMIN_TOKEN:-compose-admin-token-change-me},worker:${APPRENTICE_WORKER_TOKEN:-compose-worker-token-change-me}"
    ports:
      - "50051:50051"
      - "8080:8080"
    volumes:
      - apprentice-data:/var/lib/apprentice
    healthcheck:
      test: ["CMD", "apprentice", "health", "--server", "http://127.0.0.1:50051"]
      interval: 5s
      timeout: 5s
      retries: 12

  # Creates the run once (a second start finds it by name).
  create-run:
    image: apprentice:latest
    command: ["create-run", "--if-absent", "/etc/apprentice/runs/track-dagger.json"]
    environment:
      APPRENTICE_SERVER: http://server:50051
      APPRENTICE_TOKEN: ${APPRENTICE_ADMIN_TOKEN:-compose-admin-token-change-me}
    depends_on:
      server:
        condition: service_healthy
    restart: "no"

  worker-1: &worker
    image: apprentice:latest
    command: ["worker", "--run-name", "track-dagger", "--name", "worker-1"]
    environment:
      APPRENTICE_SERVER: http://server:50051
      APPRENTICE_TOKEN: ${APPRENTICE_WORKER_TOKEN:-compose-worker-token-change-me}
    depends_on:
      server:
        condition: service_healthy
    restart: on-failure

  worker-2:
    <<: *worker
    command: ["worker", "--run-name", "track-dagger", "--name", "worker-2"]

  prometheus:
    image: prom/prometheus:v2.53.0
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "9090:9090"
    depends_on:
      - server

  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "3000:3000"
    depends_on:
      - prometheus

volumes:
  apprentice-data: {}
