#!/usr/bin/env bash
# Lint and run the test suite offline on the CPU (LIBERO assets from ../shared/libero-assets or
# $LEROBOT_DSVLA_LIBERO_ASSETS). Extra arguments go to pytest, e.g. `-m "not libero"`.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
.venv/bin/ruff check src tests benchmarks examples
.venv/bin/ruff format --check src tests benchmarks examples
.venv/bin/python -m pytest "$@"
