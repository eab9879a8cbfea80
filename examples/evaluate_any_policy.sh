#!/usr/bin/env bash
# Evaluate any LeRobot policy (checkpoint folder or Hub id) on LIBERO under every perturbation
# level, then make the report. Usage: examples/evaluate_any_policy.sh POLICY [SUITE] [EPISODES]
set -euo pipefail
policy="${1:?usage: $0 POLICY [SUITE] [EPISODES]}"
suite="${2:-libero_goal}"
episodes="${3:-50}"
name="$(basename "$policy")"
lerobot-dsvla-benchmark --policy "$name=$policy" --suites "$suite" --levels none,d1,d2,d3 \
  --n-episodes "$episodes" --output-dir "outputs/benchmark_$name"
lerobot-dsvla-report "outputs/benchmark_$name" --output-dir "outputs/report_$name"
