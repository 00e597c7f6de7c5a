#!/usr/bin/env bash
# Here, where pip reaches the registries: the wheels scripts/gpu_check.sh installs on a GPU machine
# that reaches nothing. That machine's image has Python 3.12, a CUDA torch, numpy, safetensors,
# tqdm, pytest and hypothesis, and lacks the rest of what the learners import; these are the
# versions .venv runs. Writes .whl/ (git-ignored; name it in the device run's carry).
set -euo pipefail
cd "$(dirname "$0")/.."
PKGS=(gymnasium==1.4.0 farama-notifications==0.0.6 mujoco==4.2.0 mujoco-core==4.2.0 glfw==2.11.1
      pyopengl==4.0.0 pydantic==2.14.4 pydantic-core==2.50.5 annotated-types==0.7.0
      typing-inspection==0.4.5 structlog==26.1.0 cryptography==51.0.1 cffi==2.1.1 pycparser==3.12
      dill==0.4.1)
mkdir -p .whl
PY="${PYTHON:-.venv/bin/python}"
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
    --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .whl "${PKGS[@]}"
du -sh .whl
