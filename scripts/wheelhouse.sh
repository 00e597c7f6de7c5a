#!/usr/bin/env bash
# Fill deploy/wheelhouse/ with every wheel the image needs, so that `docker build` installs with
# no network (deploy/Dockerfile): the CPU torch wheel the image pins, the dependencies in
# pyproject.toml, and setuptools + wheel to build the project's own wheel. Linux x86_64,
# CPython 3.11 wheels only (the image's platform). Kept while pyproject.toml and the Dockerfile
# are unchanged (a stamp of both); otherwise made afresh.
#   bash scripts/wheelhouse.sh      (the interpreter: $PYTHON, else ${FMLIRL_VENV:-.venv})
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-${FMLIRL_VENV:-.venv}/bin/python}
DEST=deploy/wheelhouse
want=$(cat pyproject.toml deploy/Dockerfile | sha256sum | cut -d' ' -f1)
if [ -f "$DEST/.stamp" ] && [ "$(cat "$DEST/.stamp")" = "$want" ]; then
    echo "wheelhouse: up to date ($(ls "$DEST"/*.whl | wc -l) wheels)"
    exit 0
fi
torch=$(sed -n 's/^ARG TORCH=//p' deploy/Dockerfile)
reqs=$(mktemp)
trap 'rm -f "$reqs"' EXIT
"$PY" -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > "$reqs"
# The image's platform: Debian bookworm (glibc 2.36), x86_64, CPython 3.11. pip does not widen
# --platform to older manylinux tags by itself, so every glibc up to the image's is named.
platforms=(--platform manylinux2014_x86_64 --platform manylinux1_x86_64)
for minor in $(seq 5 36); do platforms+=(--platform "manylinux_2_${minor}_x86_64"); done
find "$DEST" -name '*.whl' -delete
"$PY" -m pip download -q --only-binary=:all: "${platforms[@]}" --python-version 3.11 \
    --implementation cp --abi cp311 --abi abi3 --abi none -d "$DEST" \
    "$torch" -r "$reqs" "setuptools>=68" wheel 2> >(grep -v "^WARNING: Location" >&2)
echo "$want" > "$DEST/.stamp"
echo "wheelhouse: $(ls "$DEST"/*.whl | wc -l) wheels, $(du -sh "$DEST" | cut -f1)"
