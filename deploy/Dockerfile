# The apprentice server (and its worker, health and create-run commands) in a small image.
#   docker build -f deploy/Dockerfile -t apprentice .
#   docker run -p 50051:50051 -p 8080:8080 -v apprentice-data:/var/lib/apprentice apprentice
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked && cp target/release/apprentice /usr/local/bin/apprentice

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /var/lib/apprentice --shell /usr/sbin/nologin apprentice \
    && mkdir -p /var/lib/apprentice /etc/apprentice \
    && chown apprentice /var/lib/apprentice
COPY --from=build /usr/local/bin/apprentice /usr/local/bin/apprentice
COPY deploy/apprentice.toml /etc/apprentice/apprentice.toml
COPY deploy/runs /etc/apprentice/runs
USER apprentice
# The SQLite dataset (apprentice.sqlite and its WAL) lives here.
VOLUME /var/lib/apprentice
# gRPC (rollouts, runs, policies, rewards, health, reflection) and HTTP (JSON API, /metrics).
EXPOSE 50051 8080
HEALTHCHECK --interval=10s --timeout=5s --start-period=10s --retries=3 CMD ["apprentice", "health"]
ENTRYPOINT ["apprentice"]
CMD ["serve", "--config", "/etc/apprentice/apprentice.toml"]
