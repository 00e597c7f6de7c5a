#!/usr/bin/env bash
# One entry point that also does all the set-up on a fresh machine:
#   bash scripts/run.sh demo [fml demo flags]           the main job: server + clients over gRPC
#   bash scripts/run.sh simulate [fml simulate flags]   Algorithm 1 in one process
#   bash scripts/run.sh test [pytest args]               lint, types, packaging, tests (with the
#                                                        container tests: a Docker engine is
#                                                        started when none answers, as root)
#   bash scripts/run.sh test --quick [pytest args]       the edit loop's tier: lint, types and the
#                                                        tests not marked slow (minutes on 2 cores;
#                                                        no wheel, containers or browser; CI runs
#                                                        everything)
#   bash scripts/run.sh fml ARGS...                      any fml command
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${FMLIRL_VENV:-.venv}
PY="$VENV/bin/python"

bootstrap() {
    if [ ! -x "$PY" ]; then
        python3 -m venv "$VENV"
    fi
    local stamp="$VENV/.fmlirl-installed"
    local want
    want=$(cat pyproject.toml | sha256sum | cut -d' ' -f1)
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
        return
    fi
    "$PY" -m pip install -q --upgrade pip
    # torch first and pinned: a looser requirement would pull a multi-GB CUDA build.
    "$PY" -m pip install -q "torch==2.13.0"
    "$PY" -m pip install -q -e ".[dev]"
    echo "$want" > "$stamp"
}

check_wheel() {
    # Build the wheel and check that it holds every module of every subpackage that
    # src/fmlirl/ links to, and the bundled shards (data/, without paper/ and checkpoints/).
    local dir
    dir=$(mktemp -d)
    "$PY" -m pip wheel -q --no-deps --no-build-isolation . -w "$dir" >/dev/null
    "$PY" - "$dir" <<'PYEOF'
import os, pathlib, sys, zipfile
wheel = next(pathlib.Path(sys.argv[1]).glob("*.whl"))
names = set(zipfile.ZipFile(wheel).namelist())
want = {f"fmlirl/{pathlib.Path(d, f).relative_to('src/fmlirl').as_posix()}"
        for d, _, files in os.walk("src/fmlirl", followlinks=True)
        for f in files if f.endswith(".py") and "__pycache__" not in d}
want |= {f"fmlirl/{f.as_posix()}" for f in pathlib.Path("data").rglob("*.npz")
         if not {"paper", "checkpoints"} & set(f.parts)}  # the bundled shards
missing = sorted(want - names)
if missing:
    sys.exit(f"wheel {wheel.name} lacks {missing}")
print(f"wheel {wheel.name}: all {len(want)} modules and bundled shards present ({len(names)} files)")
PYEOF
    rm -rf "$dir"
}

STARTED_DOCKERD=""
stop_docker() {
    # Stop the Docker engine this script started (by its PID), none other.
    if [ -n "$STARTED_DOCKERD" ]; then
        kill "$STARTED_DOCKERD" 2>/dev/null || true
        wait "$STARTED_DOCKERD" 2>/dev/null || true
        echo "containers: stopped the Docker engine started for the tests (pid $STARTED_DOCKERD)"
    fi
}

prepare_containers() {
    # What tests/deploy/test_containers.py needs: a Docker engine (started here when none
    # answers), docker-compose, a base image (no image registry is reachable on these machines:
    # a Debian one made with mmdebstrap) and deploy/wheelhouse/ (an offline build). As root
    # with apt, what is missing is installed and a failure stops the tests; otherwise the
    # container tests skip, saying why.
    local as_root=0 missing=()
    [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null && as_root=1
    command -v dockerd >/dev/null || missing+=(docker.io)
    command -v docker-compose >/dev/null || missing+=(docker-compose)
    command -v mmdebstrap >/dev/null || missing+=(mmdebstrap)
    if [ ${#missing[@]} -gt 0 ]; then
        if [ "$as_root" = 0 ]; then
            echo "containers: ${missing[*]} missing (install them as root): the container tests skip"
            return
        fi
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
    fi
    if ! docker info >/dev/null 2>&1; then
        if [ "$as_root" = 0 ]; then
            echo "containers: no Docker engine answers and this is not root: the container tests skip"
            return
        fi
        mkdir -p build
        # No iptables rules and no bridge: every test container uses the host's network (loopback).
        dockerd --iptables=false --bridge=none >build/dockerd.log 2>&1 &
        STARTED_DOCKERD=$!
        trap stop_docker EXIT
        for _ in $(seq 120); do docker info >/dev/null 2>&1 && break; sleep 0.5; done
        docker info >/dev/null 2>&1 || { echo "containers: dockerd did not answer (build/dockerd.log)" >&2; exit 1; }
        echo "containers: started a Docker engine for the tests (pid $STARTED_DOCKERD)"
    fi
    local base=fmlirl-base:bookworm
    if ! docker image inspect "$base" >/dev/null 2>&1; then
        local tar
        tar=$(mktemp --suffix=.tar)
        mmdebstrap --quiet --variant=minbase --include=python3,python3-venv,ca-certificates \
            bookworm "$tar"
        docker import "$tar" "$base" >/dev/null
        rm -f "$tar"
        echo "containers: base image $base made with mmdebstrap"
    fi
    bash scripts/wheelhouse.sh
    export FMLTEST_BASE_IMAGE=$base FMLTEST_REQUIRE_DOCKER=1
}

prepare_browser() {
    # The status page's test (tests/server/test_ops.py) drives a real headless browser: Debian's
    # chromium, installed here as root with apt; otherwise that test skips, saying why.
    if ! command -v chromium >/dev/null; then
        if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
            echo "browser: chromium missing (install it as root): the status page test skips"
            return
        fi
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null
    fi
    export FMLTEST_REQUIRE_BROWSER=1
}

cmd=${1:-demo}
shift || true
case "$cmd" in
    demo|simulate)
        bootstrap
        exec "$VENV/bin/fml" "$cmd" "$@"
        ;;
    test)
        quick=0
        if [ "${1:-}" = "--quick" ]; then
            quick=1
            shift
        fi
        bootstrap
        # Test files spread over FMLIRL_TEST_WORKERS processes (2, one per core of the CI
        # machine; 0 runs them in this one), a whole file on one worker: its module fixtures
        # (the built image, a trained model) are made once, and its tests keep their order.
        workers=(-n "${FMLIRL_TEST_WORKERS:-2}" --dist loadfile)
        "$VENV/bin/ruff" check .
        "$VENV/bin/mypy" -p fmlirl
        if [ "$quick" = 1 ]; then
            # The slow tests (marked in place or listed in tests/conftest.py) are left out; so
            # are the wheel check and the container and browser set-up, whose tests are slow.
            bash scripts/check_proto.sh
            exec "$PY" -m pytest -m "not slow" "${workers[@]}" --durations=10 "$@"
        fi
        check_wheel
        bash scripts/check_proto.sh
        prepare_containers
        prepare_browser
        status=0
        # The slowest tests are listed, so a CI run's log says where its minutes went.
        "$PY" -m pytest "${workers[@]}" --durations=20 "$@" || status=$?
        exit "$status"
        ;;
    fml)
        bootstrap
        exec "$VENV/bin/fml" "$@"
        ;;
    *)
        echo "usage: bash scripts/run.sh {demo|simulate|test|fml} [args]" >&2
        exit 2
        ;;
esac
