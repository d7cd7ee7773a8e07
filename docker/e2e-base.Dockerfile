# A stand-in for Flower's official images, for machines that cannot pull them (docker/e2e.sh):
# Debian's Python (bookworm: 3.11), a virtual environment owned by an unprivileged user `app`
# (uid 49999, as in Flower's images) with flwr 1.42.0 from PyPI, and flwr's commands on PATH.
# The project's Dockerfiles build on it exactly as on flwr/superexec, flwr/superlink and
# flwr/supernode (build argument BASE_IMAGE).
#
# DEBIAN_IMAGE: a Debian root file system imported into Docker, e.g.
#   mmdebstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm - \
#       | docker import - mtf-grasp-e2e-debian:bookworm
ARG DEBIAN_IMAGE=mtf-grasp-e2e-debian:bookworm
FROM ${DEBIAN_IMAGE}

ARG FLWR_VERSION=1.42.0
# The certificate bundle this build and the project's builds on top trust for PyPI: the build
# machine's own (docker/e2e.sh copies it into the build context), which may hold a site's TLS
# inspection CA that Debian's bundle lacks.
COPY build-ca-bundle.crt /etc/ssl/certs/build-ca-bundle.crt
ENV PIP_CERT=/etc/ssl/certs/build-ca-bundle.crt
RUN groupadd --gid 49999 app \
    && useradd --uid 49999 --gid 49999 --home-dir /app --create-home --shell /usr/sbin/nologin app \
    && mkdir -p /python && chown app:app /python
USER app
RUN python3 -m venv /python/venv \
    && /python/venv/bin/python -m pip install --no-cache-dir "flwr==${FLWR_VERSION}"
ENV PATH=/python/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    LANG=C.UTF-8 \
    PYTHONUNBUFFERED=1
WORKDIR /app
