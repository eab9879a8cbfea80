"""What the benchmark scripts share: the line that names the machine, and the ``--json`` switch.

The scripts run as ``python benchmarks/bench_*.py``, so this folder is on ``sys.path`` and they
import this module by its file name.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
from collections.abc import Callable
from typing import Any


def machine_line(*env_vars: str) -> str:
    """One line naming the processor, core count, GPU, torch version and threading.

    Args:
        env_vars: Environment variables to add to the line beside ``OMP_NUM_THREADS`` (e.g.
            ``"MUJOCO_GL"``); unset ones read ``unset``.

    Returns:
        ``"machine: processor=..., os.cpu_count()=..., <GPU or no GPU>, torch X, torch threads=N, ..."``.
    """
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    variables = ", ".join(
        f"{name}={os.environ.get(name, 'unset')}" for name in ("OMP_NUM_THREADS", *env_vars)
    )
    return (
        f"machine: processor={platform.processor() or platform.machine()!r}, os.cpu_count()={os.cpu_count()}, "
        f"{gpu}, torch {torch.__version__}, torch threads={torch.get_num_threads()}, {variables}"
    )


def run_and_report(
    run: Callable[[argparse.Namespace], dict[str, Any]], args: argparse.Namespace, as_json: bool
) -> dict[str, Any]:
    """Run a benchmark that prints its tables as it goes, or print only its result as JSON.

    Args:
        run: The benchmark; prints tables and returns its figures.
        args: Its parsed arguments.
        as_json: Silence the tables and print the returned figures as one JSON object instead.

    Returns:
        The figures ``run`` returned.
    """
    if not as_json:
        return run(args)
    with contextlib.redirect_stdout(io.StringIO()):
        result = run(args)
    print(json.dumps(result, indent=2))
    return result


def print_result(result: dict[str, Any], as_json: bool) -> None:
    """Print a benchmark's figures as one JSON object, or as ``key: value`` lines."""
    if as_json:
        print(json.dumps(result, indent=2))
        return
    for key, value in result.items():
        print(f"{key}: {json.dumps(value, indent=2) if isinstance(value, dict) else value}")
