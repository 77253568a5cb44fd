# TwinLoop's images, from one Dockerfile (the layout of every stage is in docs/deployment.md):
#   core          PT simulator, RSU servers, orchestrator: numpy, SUMO, Zenoh, FastAPI; no torch (~0.7 GB)
#   router-python the project's Zenoh router (a Python session in router mode), for machines that cannot
#                 pull eclipse/zenoh; same flags as zenohd's (--listen, --no-multicast-scouting)
#   agent         vehicle agents and the digital twin: core + torch (on the CPU)
#
# Online (the default): python:3.11-slim-bookworm, packages from PyPI, torch's CPU build from PyTorch's index.
# Offline (`make images` takes it when no base image can be pulled): --build-arg BASE_IMAGE=twinloop/base:bookworm
# (Debian packages via debootstrap + docker import) and PIP_NO_INDEX=1 PIP_FIND_LINKS=<a wheelhouse the host
# fetched, served on loopback>, with --network host. Both paths run the same compose.yaml.
#
# Layers go from slow-changing to fast-changing: interpreter, pinned dependencies, torch, then the code, so
# an edit to the code rebuilds only the last, small layer of each image. Few instructions: the classic builder
# (Docker 20.10 without buildx) commits a layer for each, ~8 s apiece on fuse-overlayfs even for metadata, so the
# settings every image shares (WORKDIR, ENTRYPOINT, CMD) are set once in `python`, several ARGs share one line,
# and the labels come from docker/build-images.sh (--label), not from instructions.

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
# libsumo and SUMO's tools link X11/GL even when run headless (they never open a display); /var/lib/twinloop/pt
# holds the PT's checkpoint (a named volume in compose.yaml takes this directory's owner)
RUN apt-get update -qq \
 && apt-get install -y -qq --no-install-recommends libx11-6 libxext6 libxrender1 libgl1 libatomic1 >/dev/null \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/archives/*.deb \
 && python3 -m venv /opt/venv \
 && useradd --create-home --uid 10001 --user-group --shell /usr/sbin/nologin twinloop \
 && mkdir -p /results /scenarios /var/lib/twinloop/pt \
 && chown twinloop:twinloop /results /var/lib/twinloop/pt
WORKDIR /home/twinloop
ENTRYPOINT ["python", "-m"]
CMD ["twinloop", "--help"]

FROM python AS deps-core
ARG PIP_NO_INDEX PIP_FIND_LINKS
COPY docker/requirements-core.txt /tmp/requirements-core.txt
RUN pip install --quiet -r /tmp/requirements-core.txt && pip check

FROM deps-core AS core
COPY src/ /app/src/
COPY proto/ /app/proto/
COPY services/ /app/services/
COPY pyproject.toml docker/dist_info.py /tmp/project/
# the project's entry points (policies, engines, commands) where importlib.metadata looks: next to /app/src
RUN python /tmp/project/dist_info.py /tmp/project/pyproject.toml /app/src && rm -rf /tmp/project
USER twinloop

FROM core AS router-python
ENTRYPOINT ["python", "-m", "services.router"]
CMD ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]

FROM deps-core AS deps-agent
ARG PIP_NO_INDEX PIP_FIND_LINKS TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
COPY docker/requirements-agent.txt docker/requirements-cuda-runtime.txt docker/install_torch.py /tmp/torch/
# torch's CPU wheel where the index serves it; PyPI's CUDA wheel only with the CUDA libraries it links
# (docker/install_torch.py: not triton, cuSOLVER or cuda-bindings), then one training step on the CPU
RUN PIP_EXTRA_INDEX_URL="${TORCH_INDEX_URL}" python /tmp/torch/install_torch.py \
        /tmp/torch/requirements-agent.txt /tmp/torch/requirements-cuda-runtime.txt \
 && rm -rf /tmp/torch

FROM deps-agent AS agent
COPY --from=core /app/ /app/
USER twinloop
