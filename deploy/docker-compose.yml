# A Zenoh router and one starnetd daemon connected to it as a client.
#   docker compose -f deploy/docker-compose.yml up -d --build
# Relative paths below are relative to this file (deploy/). Trackers, robots and dashboards
# connect to the router at tcp/<this host>:7447.
name: starnetd

x-image: &image
  image: starnetd:latest
  build:
    context: ..                      # the repository root
    dockerfile: deploy/Dockerfile

services:
  router:
    <<: *image
    # No zenohd exists for this stack (the Python wheel ships none): the router is a Zenoh
    # session in router mode inside starnetd.
    command: ["router", "--listen", "tcp/0.0.0.0:7447",
              "--zenoh-config", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh-router.json5:/etc/zenoh/router.json5:ro
      # With usrpwd / TLS on, mount these as well (see README.md):
      # - ./secrets/users.txt:/etc/zenoh/users.txt:ro
      # - ./secrets/tls:/etc/zenoh/tls:ro
    ports:
      - "7447:7447"
    restart: unless-stopped
    healthcheck:
      # Healthy once the router accepts TCP connections.
      test: ["CMD", "python", "-c",
             "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 10s

  starnetd:
    <<: *image
    depends_on:
      router:
        condition: service_healthy
    command: ["run", "--model", "/app/models/best.pt",
              "--config", "/etc/starnetd/starnetd.toml",
              "--zenoh-config", "/etc/starnetd/zenoh-client.json5",
              "--mode", "client", "--connect", "tcp/router:7447",
              "--instance", "starnetd"]
    volumes:
      - ./starnetd.toml:/etc/starnetd/starnetd.toml:ro
      - ./zenoh-client.json5:/etc/starnetd/zenoh-client.json5:ro
    # With torch_threads > 1, helpers_sched_idle sets torch's helper threads back from
    # SCHED_IDLE for each tick, which needs RLIMIT_NICE 20 (Docker grants no CAP_SYS_NICE);
    # without it the daemon leaves them be and its status says so.
    ulimits:
      nice: 20
    # Exit codes 2 (config) and 3 (model) repeat on every restart, and compose cannot exclude
    # exit codes the way RestartPreventExitStatus does. So the retries are capped; 4 (router
    # unreachable) and 5 (a worker died or stalled) usually clear within them.
    restart: "on-failure:5"
    healthcheck:
      # Exits 0 when this daemon (its --instance) answers its status query: another
      # daemon on the same router must not stand in for it.
      test: ["CMD", "starnetd", "status", "--json", "--instance", "starnetd",
             "--connect", "tcp/router:7447", "--mode", "client"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 30s
