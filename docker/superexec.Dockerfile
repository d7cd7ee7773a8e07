# The image of every MTF-Grasp SuperExec: the one that runs the ServerApp next to the SuperLink,
# and one per robot that runs its ClientApps next to its SuperNode (docker/compose.yml).
# Flower's official SuperExec image by default, with torch (CPU build by default) and the project.
#
#   docker build -f docker/superexec.Dockerfile -t mtf-grasp-superexec:0.2.0 .
#
# BASE_IMAGE: any image with Python >= 3.11, flwr 1.42.0 on PATH (flower-superexec), a user `app`
# that owns the Python environment (Flower's images: uid 49999). docker/e2e.sh builds such a
# base from Debian's packages (docker/e2e-base.Dockerfile) where Docker Hub cannot be reached.
#
# GPU variant (robots with an NVIDIA GPU; see docs/deployment.md):
#   docker build -f docker/superexec.Dockerfile \
#       --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 -t mtf-grasp-superexec:0.2.0-gpu .
ARG BASE_IMAGE=flwr/superexec:1.42.0
FROM ${BASE_IMAGE}

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

# mount points owned by the image's unprivileged user, so named volumes are writable by it
# (/models: where this robot keeps the final models the server delivers, node config model-dir)
USER root
RUN mkdir -p /data /results /models /cache && chown app:app /data /results /models /cache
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
ENTRYPOINT ["flower-superexec"]
