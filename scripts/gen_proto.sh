#!/usr/bin/env bash
# Regenerate the committed protobuf/gRPC code of the federation wire protocol.
#
#   bash scripts/gen_proto.sh            write into proto/v1/ (beside federation.proto)
#   bash scripts/gen_proto.sh OUT_DIR    write the same files into OUT_DIR instead (check_proto.sh)
#
# The source lives at proto/v1/*.proto and the generated modules import as fmlirl.proto.v1
# (src/fmlirl/proto links to proto/). protoc's virtual proto path (-Ifmlirl/proto=proto) names
# the file fmlirl/proto/v1/federation.proto, so the generated grpc module does
# `from fmlirl.proto.v1 import federation_pb2`, which resolves from the source tree (editable
# install) and from a wheel alike, with no post-processing.
# Needs grpcio-tools (the dev extra); the interpreter is $PYTHON, else ${FMLIRL_VENV:-.venv}.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-${FMLIRL_VENV:-.venv}/bin/python}
if [ ! -x "$PY" ]; then PY=python3; fi
DEST=${1:-proto/v1}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
"$PY" -m grpc_tools.protoc \
    -Ifmlirl/proto=proto \
    --python_out="$TMP" --pyi_out="$TMP" --grpc_python_out="$TMP" \
    proto/v1/*.proto
mkdir -p "$DEST"
for f in "$TMP"/fmlirl/proto/v1/*; do
    cp "$f" "$DEST/$(basename "$f")"
done
