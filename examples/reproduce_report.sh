#!/usr/bin/env bash
# Tables, plots (success vs difficulty, per-suite bars, gating ablation, trajectories, head
# dynamics) and summary.json from benchmark folders, e.g. one per shard of a job array, plus the
# analytical head cost. Usage: examples/reproduce_report.sh REPORT_DIR BENCHMARK_DIR...
set -euo pipefail
report="${1:?usage: $0 REPORT_DIR BENCHMARK_DIR...}"; shift
lerobot-dsvla-report "$@" --output-dir "$report"
lerobot-dsvla-cost --json > "$report/head_cost.json"
lerobot-dsvla-cost
