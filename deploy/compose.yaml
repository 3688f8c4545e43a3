# SQLite (the default): the server, a run, two rollout workers, Prometheus and Grafana:
#   docker compose -f deploy/compose.yaml up --build
# Then: runs at http://localhost:8080/v1/runs, Grafana at http://localhost:3000 (admin/admin).
#
# PostgreSQL (the profile "postgres"): PostgreSQL 16, two server replicas on one database, a run
# and two workers that fail over between the replicas. The profile adds these services to the
# ones above, which keep running on their own SQLite file:
#   docker compose -f deploy/compose.yaml --profile postgres up --build
# Then: the replicas at http://localhost:8081/v1/runs and http://localhost:8082/v1/runs (gRPC on
# 50061 and 50062). To start the PostgreSQL setup alone, name its workers (compose starts what
# they depend on) and the run:
#   docker compose -f deploy/compose.yaml --profile postgres up --build worker-pg-1 worker-pg-2 create-run-pg
#
# Set real tokens (16+ characters each) and POSTGRES_PASSWORD in the environment before exposing
# anything. The password goes into the replicas' URL as it is: keep it to letters, digits and - . _ ~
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

  # --- The profile "postgres" -------------------------------------------------------------
  postgres:
    profiles: ["postgres"]
    image: postgres:16
    environment:
      POSTGRES_USER: apprentice
      POSTGRES_DB: apprentice
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-compose-postgres-password-change-me}
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      # Over TCP: during its first initialisation the image runs a server on the socket only.
      test: ["CMD", "pg_isready", "-h", "127.0.0.1", "-U", "apprentice", "-d", "apprentice"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  # Two replicas of one database: both serve every run, one at a time trains each run (the
  # trainer lease), and the other takes the run over if that one dies. Their data folder holds
  # nothing that matters (the image's anonymous volume).
  server-pg-1:
    <<: &server-pg
      profiles: ["postgres"]
      image: apprentice:latest
      command: ["serve", "--config", "/etc/apprentice/apprentice.toml"]
      environment:
        APPRENTICE_LOG_FORMAT: json
        APPRENTICE_TOKENS: "admin:${APPRENTICE_ADMIN_TOKEN:-compose-admin-token-change-me},worker:${APPRENTICE_WORKER_TOKEN:-compose-worker-token-change-me}"
        APPRENTICE_DATABASE_URL: "postgres://apprentice:${POSTGRES_PASSWORD:-compose-postgres-password-change-me}@postgres:5432/apprentice"
      healthcheck:
        test: ["CMD", "apprentice", "health", "--server", "http://127.0.0.1:50051"]
        interval: 5s
        timeout: 5s
        retries: 12
      depends_on:
        postgres:
          condition: service_healthy
      # A replica that loses its database at start exits non-zero; this starts it again.
      restart: on-failure
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    ports:
      - "50061:50051"
      - "8081:8080"

  server-pg-2:
    <<: *server-pg
    ports:
      - "50062:50051"
      - "8082:8080"

  # The run lives in the shared database: created once, through either replica.
  create-run-pg:
    profiles: ["postgres"]
    image: apprentice:latest
    command: ["create-run", "--if-absent", "/etc/apprentice/runs/track-dagger.json"]
    environment:
      APPRENTICE_SERVER: http://server-pg-1:50051
      APPRENTICE_TOKEN: ${APPRENTICE_ADMIN_TOKEN:-compose-admin-token-change-me}
    depends_on:
      server-pg-1:
        condition: service_healthy
    restart: "no"

  # Workers take both replicas and move to the other when the one they use stops answering.
  worker-pg-1: &worker-pg
    profiles: ["postgres"]
    image: apprentice:latest
    command: ["worker", "--run-name", "track-dagger", "--name", "worker-pg-1"]
    environment:
      APPRENTICE_SERVER: http://server-pg-1:50051,http://server-pg-2:50051
      APPRENTICE_TOKEN: ${APPRENTICE_WORKER_TOKEN:-compose-worker-token-change-me}
    depends_on:
      server-pg-1:
        condition: service_healthy
      server-pg-2:
        condition: service_healthy
    restart: on-failure

  worker-pg-2:
    <<: *worker-pg
    command: ["worker", "--run-name", "track-dagger", "--name", "worker-pg-2"]

  # TLS (the profile "tls"): a server over TLS with a certificate of a CA made once by a one-shot
  # container (`apprentice tls self-signed --if-absent`), a run and a worker that trust that CA:
  #   docker compose -f deploy/compose.yaml --profile tls up --build server-tls worker-tls create-run-tls
  # Then: https://localhost:8443/v1/runs (curl --cacert: `docker compose cp tls-certs:/var/lib/apprentice/tls/ca.pem .`),
  # gRPC on 50443.
  tls-certs:
    profiles: ["tls"]
    image: apprentice:latest
    # The volume is mounted where the image's user owns the folder, so the files are its.
    command: ["tls", "self-signed", "--if-absent", "--out", "/var/lib/apprentice/tls", "--host", "server-tls", "--host", "localhost", "--host", "127.0.0.1"]
    volumes:
      - apprentice-tls:/var/lib/apprentice
    restart: "no"

  server-tls:
    profiles: ["tls"]
    image: apprentice:latest
    command: ["serve", "--config", "/etc/apprentice/apprentice.toml"]
    environment:
      APPRENTICE_LOG_FORMAT: json
      APPRENTICE_TOKENS: "admin:${APPRENTICE_ADMIN_TOKEN:-compose-admin-token-change-me},worker:${APPRENTICE_WORKER_TOKEN:-compose-worker-token-change-me}"
      APPRENTICE_TLS_CERT: /etc/apprentice-tls/tls/cert.pem
      APPRENTICE_TLS_KEY: /etc/apprentice-tls/tls/key.pem
    ports:
      - "50443:50051"
      - "8443:8080"
    volumes:
      - apprentice-tls-data:/var/lib/apprentice
      - apprentice-tls:/etc/apprentice-tls:ro
    depends_on:
      tls-certs:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "apprentice", "health", "--server", "https://127.0.0.1:50051", "--ca-file", "/etc/apprentice-tls/tls/ca.pem"]
      interval: 5s
      timeout: 5s
      retries: 12

  create-run-tls:
    profiles: ["tls"]
    image: apprentice:latest
    command: ["create-run", "--if-absent", "/etc/apprentice/runs/track-dagger.json"]
    environment:
      APPRENTICE_SERVER: https://server-tls:50051
      APPRENTICE_CA_FILE: /etc/apprentice-tls/tls/ca.pem
      APPRENTICE_TOKEN: ${APPRENTICE_ADMIN_TOKEN:-compose-admin-token-change-me}
    volumes:
      - apprentice-tls:/etc/apprentice-tls:ro
    depends_on:
      server-tls:
        condition: service_healthy
    restart: "no"

  worker-tls:
    profiles: ["tls"]
    image: apprentice:latest
    command: ["worker", "--run-name", "track-dagger", "--name", "worker-tls"]
    environment:
      APPRENTICE_SERVER: https://server-tls:50051
      APPRENTICE_CA_FILE: /etc/apprentice-tls/tls/ca.pem
      APPRENTICE_TOKEN: ${APPRENTICE_WORKER_TOKEN:-compose-worker-token-change-me}
    volumes:
      - apprentice-tls:/etc/apprentice-tls:ro
    depends_on:
      server-tls:
        condition: service_healthy
    restart: on-failure

volumes:
  apprentice-data: {}
  postgres-data: {}
  apprentice-tls: {}
  apprentice-tls-data: {}
