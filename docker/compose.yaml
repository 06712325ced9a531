# A Zenoh router, a recede server connected to it as a Zenoh client, and an example simulator
# that runs cartpole locally and exchanges states and actions with the server over Zenoh.
#
#   docker compose -f docker/compose.yaml up --build
#   docker compose -f docker/compose.yaml run --rm watch     # see what streams
#
# Ports published on the host's loopback only: gRPC 50051, Zenoh router 7447.
name: recede

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "127.0.0.1:7447:7447"

  server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: recede:latest
    command: ["serve", "--host", "0.0.0.0", "--port", "50051",
              "--zenoh-config", "/etc/recede/zenoh/server.json5", "--server-id", "server"]
    depends_on: [router]
    ports:
      - "127.0.0.1:50051:50051"
    # The image's HEALTHCHECK runs `recede health 127.0.0.1:50051`.

  simulator:
    image: recede:latest
    command: ["demo", "cartpole", "--server", "server:50051", "--realtime", "--duration", "60",
              "--zenoh-config", "/etc/recede/zenoh/client.json5"]
    depends_on:
      server:
        condition: service_healthy

  watch:
    image: recede:latest
    profiles: ["tools"]
    command: ["watch", "--zenoh-config", "/etc/recede/zenoh/client.json5"]
    depends_on: [router]
