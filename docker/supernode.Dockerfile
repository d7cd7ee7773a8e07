# A robot in ONE container: Flower's official SuperNode image by default (Ubuntu variant: torch has
# no Alpine wheels) with torch and the project, for `--isolation subprocess`, where the SuperNode
# starts its own SuperExec and ClientApp processes. docker/compose.yml instead pairs a SuperNode
# container with a SuperExec container per robot (`--isolation process`).
#
#   docker build -f docker/supernode.Dockerfile -t mtf-grasp-supernode:0.2.0 .
#
# BASE_IMAGE: any image with Python >= 3.11, flwr 1.42.0 (flower-supernode on PATH) and a user
# `app` owning the Python environment; see docker/superexec.Dockerfile.
# GPU variant: --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128
ARG BASE_IMAGE=flwr/supernode:1.42.0-py3.13-ubuntu24.04
FROM ${BASE_IMAGE}

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

USER root
RUN mkdir -p /data /models /cache && chown app:app /data /models /cache
USER app

COPY --chown=app:app pyproject.toml LICENSE README.md /tmp/mtf-grasp/
COPY --chown=app:app mtf_grasp_app /tmp/mtf-grasp/mtf_grasp_app
COPY --chown=app:app strategies /tmp/mtf-grasp/strategies
COPY --chown=app:app docker/install-project.sh /tmp/install-project.sh
RUN TORCH_VERSION="${TORCH_VERSION}" TORCH_INDEX_URL="${TORCH_INDEX_URL}" \
    sh /tmp/install-project.sh /tmp/mtf-grasp

ENV FLWR_TELEMETRY_ENABLED=0 \
    FLWR_DISABLE_UPDATE_CHECK=1 \
    MTF_GRASP_CACHE=/cache

WORKDIR /app
ENTRYPOINT ["flower-supernode"]
