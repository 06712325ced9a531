# recede's server image: the wheel of this repository on a pinned slim Python, run as non-root.
#
#   docker build -f docker/Dockerfile -t recede .          (from the repository root)
#   sh docker/make-secrets.sh                               (a token and TLS certificates)
#   docker run --rm -p 127.0.0.1:50051:50051 -p 127.0.0.1:7447:7447 \
#       -v "$PWD/docker/secrets:/run/secrets:ro" recede
#
# The default command serves gRPC on 0.0.0.0:50051 with TLS and a bearer token, read from
# /run/secrets/ (recede serve refuses to listen beyond loopback without both, unless told
# --insecure), and a Zenoh peer on tcp/0.0.0.0:7447 (plaintext: multicast scouting and gossip
# off; see docker/zenoh/standalone.json5; publish it on loopback only, or use a TLS router as
# docker/compose.yaml does). To try the image without secrets on your own machine:
#   docker run --rm -p 127.0.0.1:50051:50051 recede serve --host 0.0.0.0 --insecure --no-zenoh

# Pinned base (tag; pin the digest as well where your registry policy asks for it).
ARG PYTHON_IMAGE=python:3.11.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS wheel
WORKDIR /src
COPY pyproject.toml setup.py README.md LICENSE ./
COPY proto proto
COPY server server
COPY client client
COPY tasks tasks
# setup.py generates recede.v1 from proto/ while the wheel builds (grpcio-tools is a build
# requirement, fetched into the build environment only).
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM ${PYTHON_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin recede
COPY --from=wheel /wheels /wheels
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels
COPY docker/zenoh /etc/recede/zenoh
USER recede
WORKDIR /home/recede
# gRPC (recede.v1.Agent, health, reflection) and Zenoh.
EXPOSE 50051 7447
# Health needs no token, but TLS needs the CA (a server run with --insecure and no TLS: pass
# --no-healthcheck to docker run, or a healthcheck without --tls-ca).
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["recede", "health", "127.0.0.1:50051", "--tls-ca", "/run/secrets/recede_ca"]
ENTRYPOINT ["recede"]
CMD ["serve", "--host", "0.0.0.0", "--port", "50051", "--tls-cert", "/run/secrets/recede_server_cert", "--tls-key", "/run/secrets/recede_server_key", "--token-file", "/run/secrets/recede_token", "--zenoh-config", "/etc/recede/zenoh/standalone.json5"]
