# nullguard as services: a Zenoh router and the sim, detector and dashboard as its clients.
#
#   NULLGUARD_TOKEN=$(python3 -c 'import secrets; print(secrets.token_hex(16))') docker compose up --build
#   open http://127.0.0.1:8000/?token=$NULLGUARD_TOKEN
#
# Configuration is by the NULLGUARD_* variables every service documents (`nullguard <command>
# --help`, detector/settings.py); the ${...} below can be set in the shell or in a .env file.
# Only the dashboard (HTTP + 3D view) is published, on 127.0.0.1 of the host.
# tests/test_compose.py runs each service's command with this environment against a Zenoh
# router on loopback; tests/test_docker.py builds the image and runs this file in Docker
# (with a test-only router image); docs/docker.md says what is verified where.
name: nullguard

# Zenoh credentials (mutual TLS + the access policy of detector/access.py), made once with
#   nullguard certs ./credentials --hosts router --router-dir /credentials
#   chown -R 10001:10001 ./credentials        # the image's user reads its key
# and mounted read-only into every container; NULLGUARD_CREDENTIALS names that directory.
x-credentials: &credentials
  - ${NULLGUARD_CREDENTIALS:?set NULLGUARD_CREDENTIALS to a directory made by nullguard certs (see compose.yaml)}:/credentials:ro

x-nullguard: &nullguard
  image: nullguard:${NULLGUARD_VERSION:-0.1.0}
  build: .
  init: true
  volumes: *credentials
  # a Zenoh client exits when the router is not reachable yet: Docker restarts it
  restart: on-failure
  depends_on:
    - router

x-zenoh-client: &zenoh-client
  NULLGUARD_ZENOH_MODE: client
  NULLGUARD_ZENOH_CONNECT: tls/router:7447
  NULLGUARD_CREDENTIALS: /credentials
  NULLGUARD_PREFIX: ${NULLGUARD_PREFIX:-nullguard}

services:
  router:
    # the same Zenoh release as the Python package (eclipse-zenoh 1.10.2)
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    # router.json5 (written by `nullguard certs`): a TLS listener for the clients on the
    # compose network only, mutual TLS, the access policy; no multicast scouting (Docker
    # networks do not carry it) and no REST plugin
    command: ["--config", "/credentials/router.json5", "--no-multicast-scouting",
              "--rest-http-port", "none"]
    volumes: *credentials
    environment:
      RUST_LOG: ${NULLGUARD_ROUTER_LOG:-info}

  sim:
    <<: *nullguard
    command: ["sim", "serve", "--wait-detector", "30"]
    environment:
      <<: *zenoh-client
      NULLGUARD_ROBOT_ID: ${NULLGUARD_ROBOT_ID:-arm0}
      NULLGUARD_ROBOT: ${NULLGUARD_ROBOT:-iiwa}
      NULLGUARD_SCENARIO: ${NULLGUARD_SCENARIO:-paper}
      NULLGUARD_RATE: ${NULLGUARD_RATE:-1.0}
      NULLGUARD_LOOP: ${NULLGUARD_LOOP:-true}

  detector:
    <<: *nullguard
    command: ["detect"]
    environment:
      <<: *zenoh-client
      NULLGUARD_STATUS_PERIOD: ${NULLGUARD_STATUS_PERIOD:-1.0}

  dashboard:
    <<: *nullguard
    command: ["serve"]
    environment:
      <<: *zenoh-client
      # inside the container the dashboard must bind all interfaces to be reachable through
      # the published port; the server then requires a token for its control endpoints
      NULLGUARD_HOST: 0.0.0.0
      NULLGUARD_PORT: "8000"
      # the page embeds the 3D view from the same host name on this port: the same number
      # inside the container and on the host
      NULLGUARD_VISER_PORT: ${NULLGUARD_VISER_PORT:-8081}
      NULLGUARD_TOKEN: ${NULLGUARD_TOKEN:?set NULLGUARD_TOKEN (8+ characters) for the dashboard controls}
    ports:
      - "127.0.0.1:${NULLGUARD_DASHBOARD_PORT:-8000}:8000"
      - "127.0.0.1:${NULLGUARD_VISER_PORT:-8081}:${NULLGUARD_VISER_PORT:-8081}"
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=3)"]
      interval: 15s
      timeout: 5s
      start_period: 30s
      retries: 3
