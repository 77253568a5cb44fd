# TwinLoop's images, from one Dockerfile (the layout of every stage is in docs/deployment.md):
#   core          PT simulator, RSU servers, orchestrator: numpy, SUMO, Zenoh, FastAPI; no torch (~0.7 GB)
#   router-python the project's Zenoh router (a Python session in router mode), for machines that cannot
#                 pull eclipse/zenoh; same flags as zenohd's (--listen, --no-multicast-scouting)
#   agent         vehicle agents and the digital twin: core + torch
#
# Online (the default): python:3.11-slim-bookworm, packages from PyPI, torch's CPU build from PyTorch's index.
# Offline (`make images` takes it when no base image can be pulled): --build-arg BASE_IMAGE=twinloop/base:bookworm
# (Debian packages via debootstrap + docker import) and PIP_NO_INDEX=1 PIP_FIND_LINKS=<a wheelhouse the host
# fetched, served on loopback>, with --network host. Both paths run the same compose.yaml.
#
# Layers go from slow-changing to fast-changing: interpreter, pinned dependencies, torch, then the code, so
# an edit to the code rebuilds only the last, small layer of each image.

ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS python
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_ROOT_USER_ACTION=ignore \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    PYTHONPATH=/app/src:/app \
    TWINLOOP_CACHE=/home/twinloop/.cache/twinloop \
    TWINLOOP_READY_FILE=/tmp/twinloop.ready \
    MPLBACKEND=Agg
# libsumo and SUMO's tools link X11/GL even when run headless (they never open a display)
RUN apt-get update -qq \
 && apt-get install -y -qq --no-install-recommends libx11-6 libxext6 libxrender1 libgl1 libatomic1 >/dev/null \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/archives/*.deb \
 && python3 -m venv /opt/venv \
 && useradd --create-home --uid 10001 --user-group --shell /usr/sbin/nologin twinloop \
 && mkdir -p /results /scenarios && chown twinloop:twinloop /results

FROM python AS deps-core
ARG PIP_NO_INDEX
ARG PIP_FIND_LINKS
COPY docker/requirements-core.txt /tmp/requirements-core.txt
RUN pip install --quiet -r /tmp/requirements-core.txt && pip check

FROM deps-core AS core
# the PT's checkpoint (a named volume in compose.yaml takes this directory's owner)
RUN mkdir -p /var/lib/twinloop/pt && chown twinloop:twinloop /var/lib/twinloop/pt
COPY src/ /app/src/
COPY proto/ /app/proto/
COPY services/ /app/services/
ARG TWINLOOP_VERSION=0.1.0
LABEL org.opencontainers.image.title="twinloop-core" \
      org.opencontainers.image.version="${TWINLOOP_VERSION}" \
      org.opencontainers.image.description="TwinLoop PT simulator, RSU servers and orchestrator"
USER twinloop
WORKDIR /home/twinloop
ENTRYPOINT ["python", "-m"]
CMD ["twinloop", "--help"]

FROM core AS router-python
LABEL org.opencontainers.image.title="twinloop-router"
EXPOSE 7447
ENTRYPOINT ["python", "-m", "services.router"]
CMD ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]

FROM deps-core AS deps-agent
ARG PIP_NO_INDEX
ARG PIP_FIND_LINKS
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
COPY docker/requirements-agent.txt /tmp/requirements-agent.txt
RUN pip install --quiet --extra-index-url "${TORCH_INDEX_URL}" -r /tmp/requirements-agent.txt && pip check

FROM deps-agent AS agent
COPY --from=core /app/ /app/
ARG TWINLOOP_VERSION=0.1.0
LABEL org.opencontainers.image.title="twinloop-agent" \
      org.opencontainers.image.version="${TWINLOOP_VERSION}" \
      org.opencontainers.image.description="TwinLoop vehicle agents and digital twin (D3QN, torch)"
USER twinloop
WORKDIR /home/twinloop
ENTRYPOINT ["python", "-m"]
CMD ["twinloop", "--help"]
