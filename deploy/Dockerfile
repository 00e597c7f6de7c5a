# One image for both roles of a networked run: the compose file sets `command:` to
# `fml-server` or `fml-client --data /data/shard.npz --server server:50051 ...`.
# Build from the repository root (the build context): docker build -f deploy/Dockerfile .
# No private demonstration data and no credentials go into the image: every client's shard is
# bind-mounted read-only at run time, and the settings arrive as FMLIRL_* variables.

# Stage 1: the project's wheel, built from the context (.dockerignore keeps secrets, runs,
# virtual environments and the benchmark pools out of it). Nothing of this stage but the wheel
# reaches the image.
FROM python:3.11-slim AS wheel
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
COPY . /src
RUN pip wheel --no-deps --wheel-dir /wheels /src

# Stage 2: the image.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

# CPU-only torch FIRST and pinned: resolved from PyPI through the project's torch requirement it
# would be the multi-GB CUDA build. This is the standard way for an image; on the project's dev
# machines the same CPU wheel comes from the local disk instead (pip's find-links /opt/wheels:
# `pip install torch==2.13.0`), which a build cannot see.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

# The dependencies from pyproject.toml alone, so that a code change rebuilds only the layers
# below (the wheel of stage 1 and its install, seconds).
COPY pyproject.toml /tmp/pyproject.toml
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('/tmp/pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt && rm /tmp/pyproject.toml /tmp/requirements.txt

COPY --from=wheel /wheels /wheels
RUN pip install --no-deps /wheels/*.whl && rm -rf /wheels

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
