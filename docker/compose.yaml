# A Zenoh router, a recede server connected to it as a Zenoh client, and an example simulator
# that runs cartpole locally and exchanges states and actions with the server over Zenoh.
#
#   sh docker/make-secrets.sh                                # once: token, certificates, users
#   docker compose -f docker/compose.yaml up --build
#   docker compose -f docker/compose.yaml run --rm watch     # see what streams
#
# Everything is authenticated and encrypted, on the compose network as on the host:
# - gRPC: the server speaks TLS only (certificate for "server", "localhost" and 127.0.0.1) and
#   wants "authorization: Bearer <token>" on every call but health. The token is the Docker
#   secret recede_token, read with --token-file, never put in an environment variable or a
#   command line (where `docker inspect` and `ps` would show it).
# - Zenoh: the router listens on TLS only, admits users recede-server and recede-client by
#   password, and its access rules (zenoh/secure/router.json5) let the server publish only
#   under recede/server/** and subscribe only to recede/server/*/in/**.
# Ports published on the host's loopback only: gRPC 50051, Zenoh router 7447 (TLS). From the
# host: recede health 127.0.0.1:50051 --tls-ca docker/secrets/recede_ca, and
# RECEDE_TOKEN="$(cat docker/secrets/recede_token)" for the Python client or the Node example.
# The server starts once the router accepts connections (its healthcheck), the simulator once
# the server is healthy; the router and the server restart when they fail.
name: recede

# Files made by docker/make-secrets.sh (docker/secrets/ is git-ignored); each is mounted
# read-only at /run/secrets/<name> in the services that list it.
secrets:
  recede_token:
    file: ./secrets/recede_token
  recede_ca:
    file: ./secrets/recede_ca
  recede_server_cert:
    file: ./secrets/recede_server_cert
  recede_server_key:
    file: ./secrets/recede_server_key
  zenoh_router_cert:
    file: ./secrets/zenoh_router_cert
  zenoh_router_key:
    file: ./secrets/zenoh_router_key
  zenoh_users:
    file: ./secrets/zenoh_users
  zenoh_server_config:
    file: ./secrets/zenoh_server.json5
  zenoh_client_config:
    file: ./secrets/zenoh_client.json5

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh/secure/router.json5:/etc/zenoh/router.json5:ro
    secrets: [zenoh_router_cert, zenoh_router_key, zenoh_users]
    ports:
      - "127.0.0.1:7447:7447"
    restart: unless-stopped
    # eclipse/zenoh images are alpine with zenohd added (eclipse-zenoh/ci, publish-crates-docker/
    # Dockerfile: FROM alpine, entrypoint /entrypoint.sh run by busybox ash): no curl, no
    # python, but busybox's nc, whose -z only connects. So: healthy once the router accepts TCP
    # connections on its listener (router.json5: tls/0.0.0.0:7447; nc opens the TCP connection
    # only, no TLS), which is what the others need.
    healthcheck:
      test: ["CMD", "nc", "-z", "127.0.0.1", "7447"]
      interval: 5s
      timeout: 3s
      retries: 12
      start_period: 5s

  server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: recede:latest
    command: ["serve", "--host", "0.0.0.0", "--port", "50051",
              "--tls-cert", "/run/secrets/recede_server_cert",
              "--tls-key", "/run/secrets/recede_server_key",
              "--token-file", "/run/secrets/recede_token",
              "--zenoh-config", "/run/secrets/zenoh_server.json5", "--server-id", "server"]
    secrets:
      - recede_token
      - recede_ca
      - recede_server_cert
      - recede_server_key
      - source: zenoh_server_config
        target: zenoh_server.json5   # Zenoh reads a config by its extension
    depends_on:
      router:
        condition: service_healthy
    restart: unless-stopped
    ports:
      - "127.0.0.1:50051:50051"
    # The image's HEALTHCHECK runs `recede health 127.0.0.1:50051 --tls-ca
    # /run/secrets/recede_ca` (health needs no token).

  simulator:
    image: recede:latest
    command: ["demo", "cartpole", "--server", "server:50051", "--realtime", "--duration", "60",
              "--tls-ca", "/run/secrets/recede_ca", "--token-file", "/run/secrets/recede_token",
              "--zenoh-config", "/run/secrets/zenoh_client.json5"]
    secrets:
      - recede_token
      - recede_ca
      - source: zenoh_client_config
        target: zenoh_client.json5
    depends_on:
      server:
        condition: service_healthy
    # A run that fails (exit 1 or 2, e.g. the server went away) is retried at most 3 times.
    restart: "on-failure:3"

  watch:
    image: recede:latest
    profiles: ["tools"]
    command: ["watch", "--zenoh-config", "/run/secrets/zenoh_client.json5", "--server", "server"]
    secrets:
      - recede_ca
      - source: zenoh_client_config
        target: zenoh_client.json5
    depends_on:
      router:
        condition: service_healthy
