#!/usr/bin/env bash
# Lint and run the test suite offline on the CPU (LIBERO assets from ../shared/libero-assets or
# $LEROBOT_DSVLA_LIBERO_ASSETS). Without arguments it runs everything but the `slow` marker (each
# LIBERO suite still runs in a short form); arguments go to pytest instead, e.g. `-m slow`.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
.venv/bin/ruff check src tests benchmarks examples
.venv/bin/ruff format --check src tests benchmarks examples
if [ "$#" -eq 0 ]; then
  set -- -m "not slow"
fi
.venv/bin/python -m pytest "$@"
