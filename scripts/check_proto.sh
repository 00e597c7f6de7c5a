#!/usr/bin/env bash
# Fail (non-zero, with a diff) when the committed generated code in proto/v1/ differs from
# what scripts/gen_proto.sh produces now, or when a generated file is missing or left over.
# The generated code records the protoc version, so use the pinned grpcio-tools (dev extra).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT
bash scripts/gen_proto.sh "$OUT"
status=0
shopt -s nullglob
for f in "$OUT"/*; do
    name=$(basename "$f")
    if ! diff -u "proto/v1/$name" "$f"; then
        echo "check_proto: proto/v1/$name is stale: run scripts/gen_proto.sh" >&2
        status=1
    fi
done
for f in proto/v1/*_pb2*.py proto/v1/*_pb2*.pyi; do
    if [ ! -e "$OUT/$(basename "$f")" ]; then
        echo "check_proto: $f is not generated from any .proto: remove it" >&2
        status=1
    fi
done
if [ "$status" -eq 0 ]; then echo "check_proto: generated code is up to date"; fi
exit "$status"
