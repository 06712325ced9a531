# A Zenoh router, a recede server connected to it as a Zenoh client, and an example simulator
# that runs cartpole locally and exchanges states and actions with the server over Zenoh.
#
#   docker compose -f docker/compose.yaml up --build
#   docker compose -f docker/compose.yaml run --rm watch     # see what streams
#
# Ports published on the host's loopback only: gRPC 50051, Zenoh router 7447. The server starts
# once the router accepts connections (its healthcheck), the simulator once the server is healthy;
# the router and the server restart when they fail.
name: recede

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "127.0.0.1:7447:7447"
    restart: unless-stopped
    # eclipse/zenoh images are alpine with zenohd added (eclipse-zenoh/ci, publish-crates-docker/
    # Dockerfile: FROM alpine, entrypoint /entrypoint.sh run by busybox ash): no curl, no
    # python, but busybox's nc, whose -z only connects. So: healthy once the router accepts TCP
    # connections on its listener (router.json5: tcp/0.0.0.0:7447), which is what the others
    # need. (The REST plugin's port 8000 would need enabling in router.json5.)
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
              "--zenoh-config", "/etc/recede/zenoh/server.json5", "--server-id", "server"]
    depends_on:
      router:
        condition: service_healthy
    restart: unless-stopped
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
    # A run that fails (exit 1 or 2, e.g. the server went away) is retried at most 3 times.
    restart: "on-failure:3"

  watch:
    image: recede:latest
    profiles: ["tools"]
    command: ["watch", "--zenoh-config", "/etc/recede/zenoh/client.json5"]
    depends_on:
      router:
        condition: service_healthy
