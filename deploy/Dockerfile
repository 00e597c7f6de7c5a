# One image for both roles of a networked run: the compose file sets `command:` to
# `fml-server` or `fml-client --data /data/shard.npz --server server:50051 ...`.
# Build from the repository root (the build context): docker build -f deploy/Dockerfile .
# No demonstration data of a user's, no credentials and no run directory go into the image:
# every client's shard is bind-mounted read-only at run time, the credentials likewise, the
# runs live on a volume, and the settings arrive as FMLIRL_* variables.
#
# Where the Python packages come from (deploy/README.md, "Building offline"):
# - deploy/wheelhouse/ holds wheels (scripts/wheelhouse.sh makes them on the host, the CPU torch
#   wheel included): every package is installed from there, with no network at all;
# - it holds none (as checked out): from the package index, torch from PyTorch's CPU index.
# BASE_IMAGE: any Debian-like image with Python 3.11 and its venv module (the official slim
# image by default; CI passes a Debian base made with mmdebstrap, as no registry is reachable).
ARG BASE_IMAGE=python:3.11-slim
ARG TORCH=torch==2.13.0

FROM ${BASE_IMAGE} AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore \
    VIRTUAL_ENV=/opt/fmlirl \
    PATH=/opt/fmlirl/bin:$PATH
RUN python3 -m venv /opt/fmlirl \
    && useradd --create-home --uid 10001 --user-group fml \
    && mkdir -p /app /runs /data \
    && chown fml:fml /app /runs

# The dependencies, from pyproject.toml and the wheelhouse alone: a code change never reaches
# this stage. CPU-only torch FIRST: resolved from PyPI through the project's torch requirement
# it would be the multi-GB CUDA build.
FROM base AS deps
ARG TORCH
COPY deploy/wheelhouse/ /wheelhouse/
COPY pyproject.toml /tmp/pyproject.toml
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('/tmp/pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
    && if ls /wheelhouse/*.whl > /dev/null 2>&1; then \
           pip install --no-index --find-links /wheelhouse "$TORCH" -r /tmp/requirements.txt; \
       else \
           pip install --index-url https://download.pytorch.org/whl/cpu "$TORCH" \
           && pip install -r /tmp/requirements.txt; \
       fi

# The project's wheel, built from the context (.dockerignore keeps secrets, runs, virtual
# environments and the benchmark's pools out of it); only the wheel leaves this stage.
FROM deps AS wheel
RUN if ls /wheelhouse/*.whl > /dev/null 2>&1; then \
        pip install --no-index --find-links /wheelhouse "setuptools>=68" wheel; \
    else \
        pip install "setuptools>=68" wheel; \
    fi
COPY . /src
RUN pip wheel --no-deps --no-build-isolation --wheel-dir /dist /src

# The image: the base, the dependencies' virtual environment, the project, the probe.
FROM base
COPY --from=deps /opt/fmlirl /opt/fmlirl
COPY --from=wheel /dist /dist
# No shard in the image, not even the package's bundled samples (for `fml demo` on a laptop):
# the image runs the server and the clients, whose shards are mounted.
RUN pip install --no-deps /dist/*.whl && rm -rf /dist \
    && find /opt/fmlirl/lib/python3*/site-packages/fmlirl/data -mindepth 1 -type d -prune -exec rm -rf {} +
# gRPC health probe for the server's compose healthcheck (the image itself declares none: the
# clients run from it too).
COPY deploy/healthcheck.py /usr/local/bin/fml-healthcheck
RUN chmod 0755 /usr/local/bin/fml-healthcheck

# /runs is owned by fml so that a fresh named volume mounted there is writable by it.
USER fml
WORKDIR /app
ENTRYPOINT []
CMD ["fml", "--help"]
