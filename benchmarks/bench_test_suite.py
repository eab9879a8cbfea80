"""Wall time of a pytest selection, serial against parallel workers, and optionally against another tree.

Runs are interleaved (A, B, A, B, ...) so that the load of a shared machine falls on every variant
alike; the table gives each variant's median and its ratio to the first. A tree other than this one
is run with its own ``src/`` and ``tests/`` and this checkout's virtualenv (``PYTHONPATH``), so two
commits can be compared without installing either::

    git worktree add /tmp/old a5cfbef
    .venv/bin/python benchmarks/bench_test_suite.py --tree old=/tmp/old --repeats 2

Example:
    .venv/bin/python benchmarks/bench_test_suite.py -m "not libero and not slow" --workers 0 2
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from bench_common import machine_line, print_result

REPO = Path(__file__).resolve().parents[1]
PYTEST = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"]


def tree_env(tree: Path) -> dict[str, str]:
    """Environment that makes ``tree``'s own sources the imported package."""
    env = {**os.environ, "PYTHONPATH": str(tree / "src"), "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    env.setdefault("MUJOCO_GL", "egl")
    return env


def collect(tree: Path, marker: str) -> list[str]:
    """Node ids of the tests ``pytest -m marker`` selects in ``tree``."""
    command = [*PYTEST, "--collect-only", "-m", marker, "tests"]
    result = subprocess.run(command, cwd=tree, env=tree_env(tree), capture_output=True, text=True)
    return [line for line in result.stdout.splitlines() if line.startswith("tests/") and "::" in line]


def run_selection(tree: Path, marker: str, workers: int, ids: list[str] | None = None) -> tuple[float, int]:
    """Run ``pytest -m marker`` (or only ``ids``) in ``tree`` with ``workers`` xdist workers (0: serial).

    Returns:
        Wall seconds and the number of passed tests.

    Raises:
        RuntimeError: pytest failed; its last output lines are in the message.
    """
    env = tree_env(tree)
    command = [*PYTEST, "-m", marker, *(ids or ["tests"])]
    if workers > 0:
        command += ["-n", str(workers), "--dist", "worksteal"]  # as scripts/test.sh runs them
    start = time.perf_counter()
    result = subprocess.run(
        command, cwd=tree, env=env, capture_output=True, text=True, stdin=subprocess.DEVNULL
    )
    wall = time.perf_counter() - start
    tail = (result.stdout + result.stderr).strip().splitlines()[-1:]
    if result.returncode != 0:
        raise RuntimeError(f"pytest failed in {tree} (workers={workers}): {' '.join(tail)}")
    passed = re.search(r"(\d+) passed", tail[0] if tail else "")
    return wall, int(passed.group(1)) if passed else 0


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-m", "--marker", default="not libero and not slow", help="pytest -m selection")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2], help="xdist workers (0: serial)")
    parser.add_argument(
        "--tree", action="append", default=[], metavar="NAME=PATH", help="another checkout, run serially"
    )
    parser.add_argument("--repeats", type=int, default=2, help="interleaved runs per variant")
    parser.add_argument(
        "--common-tests",
        action="store_true",
        help="run in every tree only the tests (by node id) that every tree has: the same tests, timed",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = parser.parse_args(argv)

    variants: list[tuple[str, Path, int]] = []
    for spec in args.tree:
        name, _, path = spec.partition("=")
        variants.append((f"{name}, serial", Path(path).resolve(), 0))
    variants += [(f"this tree, {w or 'serial'}{' workers' if w else ''}", REPO, w) for w in args.workers]

    ids: list[str] | None = None
    if args.common_tests:
        trees = {tree for _, tree, _ in variants}
        ids = sorted(set.intersection(*(set(collect(tree, args.marker)) for tree in trees)))
    walls: dict[str, list[float]] = {name: [] for name, _, _ in variants}
    tests: dict[str, int] = {}
    for _ in range(args.repeats):
        for name, tree, workers in variants:
            wall, passed = run_selection(tree, args.marker, workers, ids)
            walls[name].append(wall)
            tests[name] = passed
    first = statistics.median(walls[variants[0][0]])
    result: dict[str, Any] = {
        "machine": machine_line(),
        "selection": args.marker + (f", the {len(ids)} tests every tree has" if ids is not None else ""),
        "load_average_at_end": os.getloadavg()[0],
        "variants": {
            name: {
                "tests": tests[name],
                "median_s": round(statistics.median(w), 1),
                "runs_s": [round(x, 1) for x in w],
                "ratio_to_first": round(statistics.median(w) / first, 3),
            }
            for name, w in walls.items()
        },
    }
    if args.json:
        print_result(result, True)
        return
    print(result["machine"])
    print(f"selection: -m {result['selection']!r}; {args.repeats} interleaved runs per variant")
    print(f"{'variant':<34} {'tests':>6} {'median s':>9} {'ratio':>6}  runs")
    for name, row in result["variants"].items():
        print(
            f"{name:<34} {row['tests']:>6} {row['median_s']:>9} {row['ratio_to_first']:>6}  {row['runs_s']}"
        )


if __name__ == "__main__":
    main()
