#!/usr/bin/env bash
# Lint and run the test suite offline on the CPU (LIBERO assets from ../shared/libero-assets or
# $LEROBOT_DSVLA_LIBERO_ASSETS). Without arguments it runs everything but the `slow` marker (each
# LIBERO suite still runs in a short form); arguments go to pytest instead, e.g. `-m slow`.
# Tests run in parallel processes (pytest-xdist), one per core up to 4; DSVLA_TEST_WORKERS=N
# chooses N (0: in this process only, e.g. for a debugger).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}" HF_HUB_OFFLINE=1 OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
.venv/bin/ruff check src tests benchmarks examples
.venv/bin/ruff format --check src tests benchmarks examples
if [ "$#" -eq 0 ]; then
  set -- -m "not slow"
fi
# (GNU nproc would honour the OMP_NUM_THREADS=1 set above.)
cores="$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc 2>/dev/null || echo 1)"
workers="${DSVLA_TEST_WORKERS:-$((cores < 4 ? cores : 4))}"
# worksteal: an idle worker takes queued tests from a busy one, so one long test (the two-process
# training) does not leave the other cores waiting.
.venv/bin/python -m pytest -n "$workers" --dist worksteal "$@"
