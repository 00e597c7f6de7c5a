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

typecheck() {
    # mypy cannot follow the editable install's package-dir mapping (it would see every
    # fmlirl.* import as Any): give it a tree of links laid out as the installed package.
    local tree=build/typecheck
    rm -rf "$tree"
    "$PY" - "$tree" <<'PYEOF'
import os, pathlib, sys, tomllib
tree = pathlib.Path(sys.argv[1])
dirs = tomllib.loads(pathlib.Path("pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
for pkg, src in sorted(dirs.items(), key=lambda kv: kv[0].count(".")):
    dest = tree.joinpath(*pkg.split("."))
    dest.mkdir(parents=True, exist_ok=True)
    for f in pathlib.Path(src).iterdir():
        if f.suffix in (".py", ".pyi") or f.name == "py.typed":
            (dest / f.name).symlink_to(os.path.relpath(f.resolve(), dest))
PYEOF
    (cd "$tree" && "../../$VENV/bin/mypy" --config-file ../../pyproject.toml -p fmlirl)
}

check_wheel() {
    # The package-dir mapping only works for listed packages: build the wheel and check that it
    # holds every module of the source tree.
    local dir
    dir=$(mktemp -d)
    "$PY" -m pip wheel -q --no-deps --no-build-isolation . -w "$dir" >/dev/null
    "$PY" - "$dir" <<'PYEOF'
import pathlib, sys, tomllib, zipfile
wheel = next(pathlib.Path(sys.argv[1]).glob("*.whl"))
names = set(zipfile.ZipFile(wheel).namelist())
cfg = tomllib.loads(pathlib.Path("pyproject.toml").read_text())["tool"]["setuptools"]
missing = []
for pkg, src in cfg["package-dir"].items():
    for f in pathlib.Path(src).rglob("*.py"):
        rel = f.relative_to(src)
        if "__pycache__" in rel.parts:
            continue
        name = "/".join([*pkg.split("."), *rel.parts])
        if name not in names:
            missing.append(name)
if missing:
    sys.exit(f"wheel {wheel.name} lacks {missing}: add their packages to pyproject.toml")
print(f"wheel {wheel.name}: all {len(names)} files present")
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
        typecheck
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
