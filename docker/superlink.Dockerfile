# The SuperLink: Flower's official image by default, unchanged but for a state folder owned by its
# unprivileged user (the SQLite database keeps runs and registered SuperNode keys across restarts).
# With `--isolation process` (docker/compose.yml) the SuperLink never imports the project: the
# ServerApp runs in the SuperExec image (docker/superexec.Dockerfile), so no torch here.
#
#   docker build -f docker/superlink.Dockerfile -t mtf-grasp-superlink:0.2.0 .
#
# BASE_IMAGE: any image with flwr 1.42.0 (flower-superlink on PATH) and a user `app`; see
# docker/superexec.Dockerfile.
ARG BASE_IMAGE=flwr/superlink:1.42.0
FROM ${BASE_IMAGE}

USER root
RUN mkdir -p /state && chown app:app /state
USER app

WORKDIR /app
ENTRYPOINT ["flower-superlink"]
