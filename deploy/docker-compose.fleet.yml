# A Zenoh router and a fleet of three starnetd daemons sharing the scenes (README "Scaling
# out"): each scene is predicted by one member, chosen by rendezvous hashing; when a member
# dies or leaves, the others take its scenes over from the frames they keep.
#   docker compose -f deploy/docker-compose.fleet.yml up -d --build
# Trackers, robots and dashboards connect to the router at tcp/<this host>:7447, as with one
# daemon. Members on other machines need only `--connect tcp/<router host>:7447` and the same
# `--fleet` name.
name: starnetd-fleet

x-image: &image
  image: starnetd:latest
  build:
    context: ..                      # the repository root
    dockerfile: deploy/Dockerfile

x-member: &member
  <<: *image
  depends_on:
    router:
      condition: service_healthy
  volumes:
    - ./starnetd.toml:/etc/starnetd/starnetd.toml:ro
    - ./zenoh-client.json5:/etc/starnetd/zenoh-client.json5:ro
  # See docker-compose.yml: RLIMIT_NICE 20 for helpers_sched_idle (torch_threads > 1).
  ulimits:
    nice: 20
  # See docker-compose.yml: 2 and 3 repeat on every restart, 4 and 5 usually clear.
  restart: "on-failure:5"
  # SIGTERM: the member leaves the fleet and serves until its scenes are taken (at most
  # [fleet] handover_timeout_s), then stops; compose waits 10 s before a SIGKILL.
  stop_grace_period: 10s

# Each member's health check asks for its own instance's status (docker-compose.yml); a
# member that is down is then unhealthy, whatever the others answer.
x-health: &health
  interval: 30s
  timeout: 10s
  retries: 3
  start_period: 30s

services:
  router:
    <<: *image
    command: ["router", "--listen", "tcp/0.0.0.0:7447",
              "--zenoh-config", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh-router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "python", "-c",
             "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 10s

  starnetd-1:
    <<: *member
    command: ["run", "--model", "/app/models/best.pt",
              "--config", "/etc/starnetd/starnetd.toml",
              "--zenoh-config", "/etc/starnetd/zenoh-client.json5",
              "--mode", "client", "--connect", "tcp/router:7447",
              "--fleet", "site", "--instance", "starnetd-1"]
    healthcheck:
      <<: *health
      test: ["CMD", "starnetd", "status", "--json", "--instance", "starnetd-1",
             "--connect", "tcp/router:7447", "--mode", "client"]

  starnetd-2:
    <<: *member
    command: ["run", "--model", "/app/models/best.pt",
              "--config", "/etc/starnetd/starnetd.toml",
              "--zenoh-config", "/etc/starnetd/zenoh-client.json5",
              "--mode", "client", "--connect", "tcp/router:7447",
              "--fleet", "site", "--instance", "starnetd-2"]
    healthcheck:
      <<: *health
      test: ["CMD", "starnetd", "status", "--json", "--instance", "starnetd-2",
             "--connect", "tcp/router:7447", "--mode", "client"]

  starnetd-3:
    <<: *member
    command: ["run", "--model", "/app/models/best.pt",
              "--config", "/etc/starnetd/starnetd.toml",
              "--zenoh-config", "/etc/starnetd/zenoh-client.json5",
              "--mode", "client", "--connect", "tcp/router:7447",
              "--fleet", "site", "--instance", "starnetd-3"]
    healthcheck:
      <<: *health
      test: ["CMD", "starnetd", "status", "--json", "--instance", "starnetd-3",
             "--connect", "tcp/router:7447", "--mode", "client"]
