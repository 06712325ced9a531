# recede's server image: the wheel of this repository on a pinned slim Python, run as non-root.
#
#   docker build -f docker/Dockerfile -t recede .          (from the repository root)
#   docker run --rm -p 50051:50051 -p 7447:7447 recede
#
# The default command serves gRPC on 0.0.0.0:50051 and a Zenoh peer on tcp/0.0.0.0:7447
# (multicast scouting and gossip off; see docker/zenoh/standalone.json5). docker/compose.yaml
# runs it as a Zenoh client of a router instead.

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
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["recede", "health", "127.0.0.1:50051"]
ENTRYPOINT ["recede"]
CMD ["serve", "--host", "0.0.0.0", "--port", "50051", "--zenoh-config", "/etc/recede/zenoh/standalone.json5"]
