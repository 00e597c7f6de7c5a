#!/usr/bin/env bash
# One entry point that also does all the set-up on a fresh machine:
#   bash scripts/run.sh demo [fml demo flags]           the main job: server + clients over gRPC
#   bash scripts/run.sh simulate [fml simulate flags]   Algorithm 1 in one process
#   bash scripts/run.sh test [pytest args]               lint, types, packaging, tests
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

cmd=${1:-demo}
shift || true
case "$cmd" in
    demo|simulate)
        bootstrap
        exec "$VENV/bin/fml" "$cmd" "$@"
        ;;
    test)
        bootstrap
        "$VENV/bin/ruff" check .
        "$VENV/bin/mypy" -p fmlirl
        check_wheel
        bash scripts/check_proto.sh
        exec "$PY" -m pytest "$@"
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
