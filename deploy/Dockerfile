# One image for both roles of a networked run: the compose file sets `command:` to
# `fml-server` or `fml-client --data /data/shard.npz --server server:50051 ...`.
# Build from the repository root (the build context): docker build -f deploy/Dockerfile .
# No demonstration data and no credentials go into the image: every client's shard is
# bind-mounted read-only at run time, and the settings arrive as FMLIRL_* variables.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

# CPU-only torch FIRST and pinned: resolved from PyPI through the project's `torch==2.13.0`
# requirement it would be the multi-GB CUDA build. This is the standard way for an image; on the
# project's dev machines the same CPU wheel comes from the local disk instead
# (pip's find-links /opt/wheels: `pip install torch==2.13.0`), which a build cannot see.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

# The project (no dev extras): only what the wheel needs, listed as in pyproject's package-dir.
WORKDIR /src
COPY pyproject.toml README.md ./
COPY fmlirl/ fmlirl/
COPY common/ common/
COPY irl/ irl/
COPY cli/ cli/
COPY server/ server/
COPY client/ client/
COPY proto/ proto/
RUN pip install . && rm -rf /src/build

# gRPC health probe for the server's compose healthcheck (the image itself declares none: the
# clients run from it too).
COPY deploy/healthcheck.py /usr/local/bin/fml-healthcheck
RUN chmod 0755 /usr/local/bin/fml-healthcheck \
    && useradd --create-home --uid 10001 --user-group fml \
    && mkdir -p /app /runs /data \
    && chown fml:fml /app /runs

# /runs is owned by fml so that a fresh named volume mounted there is writable by it.
USER fml
WORKDIR /app
ENTRYPOINT []
CMD ["fml", "--help"]
