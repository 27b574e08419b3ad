# A coordinator and two workers (`docker compose up --scale worker=N` for more), on one host.
# Tokens come from deploy/fetalfarm.env: make it with `deploy/make-tokens.sh env` (mode 600).
# To use a tokens file (`serve --tokens /run/fetalfarm/tokens.toml`) instead, mount it
# read-only, owned by the image's user 65534 and mode 600 or 400: the coordinator refuses a
# tokens file others may read.
#
# Plain text (--insecure), for this reason: the coordinator's off-loopback listeners carry
# traffic only on this project's private Docker network (coordinator and workers on the same
# host), and the ports are published on the host's loopback address only, so no token or job
# crosses a physical network. To reach it from other machines, give the coordinator
# --tls-cert/--tls-key (mount them read-only), drop --insecure, publish on 0.0.0.0, and point
# workers and clients at https:// with --ca.
version: "2.4"

services:
  coordinator:
    image: ${FETALFARM_IMAGE:-fetalfarm:local}
    command: ["serve", "--listen", "0.0.0.0:7070", "--db", "/data/fetalfarm.db",
              "--metrics", "0.0.0.0:9090", "--lease-ttl", "5", "--no-worker-grace", "120",
              "--insecure"]
    env_file: ${FETALFARM_ENV_FILE:-fetalfarm.env}
    environment:
      RUST_LOG: info
    volumes:
      - store:/data
    ports:
      - "127.0.0.1:${FETALFARM_PORT:-7070}:7070"
      - "127.0.0.1:${FETALFARM_METRICS_PORT:-9090}:9090"
    healthcheck:
      test: ["CMD", "/usr/local/bin/fetalfarm", "health", "--coordinator", "http://127.0.0.1:7070"]
      interval: 2s
      timeout: 2s
      retries: 15

  worker:
    image: ${FETALFARM_IMAGE:-fetalfarm:local}
    entrypoint: ["/usr/local/bin/fetalfarm-worker"]
    command: ["--coordinator", "http://coordinator:7070", "--slots", "1", "--threads", "1",
              "--drain-timeout", "20"]
    env_file: ${FETALFARM_ENV_FILE:-fetalfarm.env}
    environment:
      RUST_LOG: info
    scale: 2
    stop_grace_period: 30s
    depends_on:
      coordinator:
        condition: service_healthy

volumes:
  store:
