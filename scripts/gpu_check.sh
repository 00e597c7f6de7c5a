#!/usr/bin/env bash
# On a GPU machine (the device tool's, or any with a CUDA torch), in the repository root:
#   bash scripts/gpu_check.sh OUT
# Under ten minutes on an H100: the device tests (tests/irl/test_device.py: cuda starts where cpu
# starts, updates agree to float rounding, groups leave on the CPU), then `fml bench device`
# (equivalence on a tiny run, then a Hopper 256x256 learner's local steps timed on cuda against
# the CPU). Writes OUT/pytest.log, OUT/device-check.md and OUT/device-check.json; docs/gpu.md
# shows the last result. Without network there: run scripts/gpu_wheels.sh here first and carry
# .whl (the packages the machine's image lacks); with a full environment it is not needed.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${1:?usage: bash scripts/gpu_check.sh OUT}"
mkdir -p "$OUT"
PY="${PYTHON:-python3}"
if [ -d .whl ]; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/site .whl/*.whl || exit 1
    export PYTHONPATH="/tmp/site:$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
else
    export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
fi
export PYTHONUNBUFFERED=1 MUJOCO_GL=egl
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv 2>&1 | tee "$OUT/gpu.txt"
"$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())" \
    | tee -a "$OUT/gpu.txt"
status=0
timeout 240 "$PY" -m pytest -q -p no:cacheprovider tests/irl/test_device.py 2>&1 \
    | tee "$OUT/pytest.log" || status=1
timeout 300 "$PY" -m fmlirl.cli.main bench device --out "$OUT" || status=1
exit $status
