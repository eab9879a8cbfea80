"""Cost of :class:`ActionPerturbationWrapper` on LeRobot's LIBERO env, and on a trivial env.

Part 1, LIBERO (CPU rendering, ``--image-size`` square cameras). One LeRobot ``LiberoEnv`` is built
with LeRobot's own ``LiberoEnv`` config; the same env object is stepped directly ("plain") and
through two wrappers around it (``"none"`` and ``"d2"``), in alternating blocks of ``--block``
steps in one process, so the three share one simulator and the same action sequence per repeat.
The d2 blocks start at the perturbation window's first step (the wrapper's step counter is set
there before each block), so every timed d2 step is perturbed; since perturbed actions change the
physics (gripper closed, arm driven along +x), a fourth variant steps the plain env with the same
d2-perturbed actions computed outside the timer, which isolates the wrapper's own cost. Optionally (on by default) the
``libero_perturbed`` env built by :class:`LiberoPerturbedEnvConfig` (d2; its full wrapper stack on
its own simulator) is stepped in the same rotation. Resets happen outside the timed blocks.

Part 2, a trivial gym env whose ``step`` does nothing: the wrapper's own per-step cost in
microseconds, which the LIBERO ratio alone cannot resolve under render noise.

Example:
    ```bash
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_wrapper_overhead.py --repeats 5 --block 10
    ```
"""

from __future__ import annotations

import argparse
import atexit
import os
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from bench_common import machine_line, run_and_report

_DEFAULT_ASSETS = Path(__file__).resolve().parents[2] / "shared" / "libero-assets"


def set_env_defaults() -> None:
    """Offline CPU rendering, local LIBERO assets and a throw-away LIBERO config folder."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("LEROBOT_DSVLA_LIBERO_ASSETS", str(_DEFAULT_ASSETS))
    if "LIBERO_CONFIG_PATH" not in os.environ:
        folder = tempfile.mkdtemp(prefix="dsvla-bench-libero-config-")
        atexit.register(shutil.rmtree, folder, ignore_errors=True)
        os.environ["LIBERO_CONFIG_PATH"] = folder


def random_actions(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """``n`` actions uniform in [-1, 1] with the gripper held open (-1)."""
    actions = rng.uniform(-1.0, 1.0, size=(n, 7)).astype(np.float32)
    actions[:, 6] = -1.0
    return list(actions)


class Stepper:
    """One variant of the rotation: an env to step and how to prepare it before a block.

    Args:
        name: Row label.
        env: The env stepped in the timed block.
        before_block: Called untimed before each block (e.g. to move the wrapper into its window).
        reset: Called untimed when an episode ends (resets the underlying simulator).
        transform: Applied untimed to the block's actions before stepping (e.g. perturb them offline).
    """

    def __init__(
        self,
        name: str,
        env: gym.Env,
        before_block: Callable[[], None] | None = None,
        reset: Callable[[], None] | None = None,
        transform: Callable[[list[np.ndarray]], list[np.ndarray]] | None = None,
    ) -> None:
        self.name = name
        self.env = env
        self.before_block = before_block
        self.reset = reset or (lambda: env.reset(seed=0))
        self.transform = transform
        self.rates: list[float] = []
        self.resets = 0

    def block(self, actions: list[np.ndarray]) -> float:
        """Step through ``actions``; return the steps per second of the stepping alone."""
        if self.before_block is not None:
            self.before_block()
        if self.transform is not None:
            actions = self.transform(actions)
        elapsed = 0.0
        for action in actions:
            t0 = time.perf_counter()
            _, _, terminated, truncated, _ = self.env.step(action)
            elapsed += time.perf_counter() - t0
            if terminated or truncated:
                self.resets += 1
                self.reset()
        return len(actions) / elapsed


def in_window(wrapper: Any) -> Callable[[], None]:
    """A ``before_block`` that moves ``wrapper``'s step counter to its perturbation window's start."""

    def move() -> None:
        wrapper.policy_step = wrapper.protocol.start

    return move


def perturbed_offline(protocol: Any, seed: int = 0) -> Callable[[list[np.ndarray]], list[np.ndarray]]:
    """A ``transform`` giving the actions ``protocol`` executes from its window's first step on."""
    from lerobot_dsvla.envs.perturbation import perturb_action

    rng = np.random.default_rng(seed)

    def transform(actions: list[np.ndarray]) -> list[np.ndarray]:
        return [perturb_action(a, protocol.start + i, protocol, rng)[0] for i, a in enumerate(actions)]

    return transform


def bench_libero(args: argparse.Namespace) -> tuple[list[Stepper], float]:
    """Build the LIBERO variants and time them in rotation; return them and the plain step time."""
    from lerobot_dsvla.envs.libero_setup import prepare_libero

    prepare_libero()
    from lerobot.envs.configs import LiberoEnv

    from lerobot_dsvla.envs import ActionPerturbationWrapper
    from lerobot_dsvla.envs.configs import LiberoPerturbedEnvConfig

    sizes = {"observation_height": args.image_size, "observation_width": args.image_size}
    t0 = time.perf_counter()
    vec = LiberoEnv(task=args.suite, task_ids=[args.task_id], **sizes).create_envs(n_envs=1)
    plain = vec[args.suite][args.task_id].envs[0]
    wrap_none = ActionPerturbationWrapper(plain, "none")
    wrap_d2 = ActionPerturbationWrapper(plain, "d2")
    if args.block > wrap_d2.protocol.length:
        raise SystemExit(f"--block must be <= the d2 window length ({wrap_d2.protocol.length})")

    def reset_shared() -> None:
        # Each wrapper's reset resets the shared simulator; the last one leaves it at seed 0.
        wrap_none.reset(seed=0)
        wrap_d2.reset(seed=0)

    reset_shared()
    steppers = [
        Stepper("LeRobot LiberoEnv, plain", plain, reset=reset_shared),
        Stepper('ActionPerturbationWrapper(plain, "none")', wrap_none, reset=reset_shared),
        Stepper(
            'ActionPerturbationWrapper(plain, "d2"), in window', wrap_d2, in_window(wrap_d2), reset_shared
        ),
        Stepper(
            "plain, fed d2-perturbed actions (perturbed untimed)",
            plain,
            reset=reset_shared,
            transform=perturbed_offline(wrap_d2.protocol),
        ),
    ]
    if args.config_env:
        cfg = LiberoPerturbedEnvConfig(task=args.suite, task_ids=[args.task_id], perturb="d2", **sizes)
        stack = cfg.create_envs(n_envs=1)[args.suite][args.task_id].envs[0]
        stack.reset(seed=0)
        outer = stack
        while not isinstance(outer, ActionPerturbationWrapper):
            outer = outer.env
        steppers.append(Stepper("libero_perturbed d2 stack (own sim), in window", stack, in_window(outer)))
    print(f"LIBERO envs built and reset in {time.perf_counter() - t0:.1f} s")

    rng = np.random.default_rng(0)
    for stepper in steppers:  # warm-up block, untimed
        stepper.block(random_actions(rng, args.block))
    for rep in range(args.repeats):
        actions = random_actions(rng, args.block)
        # The first variant of the rotation changes every repeat, so no variant always runs first.
        k = rep % len(steppers)
        for stepper in steppers[k:] + steppers[:k]:
            stepper.rates.append(stepper.block(actions))
    for env in {id(s.env): s.env for s in steppers}.values():
        env.close()
    return steppers, 1.0 / statistics.median(steppers[0].rates)


class NullArm(gym.Env):
    """A gym env with LIBERO's 7-d action space whose ``step`` does no work."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (7,), dtype=np.float32)

    def __init__(self) -> None:
        self._obs = np.zeros(1, np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return self._obs, {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self._obs, 0.0, False, False, {}


def bench_trivial(args: argparse.Namespace) -> dict[str, float]:
    """Median microseconds per step on :class:`NullArm`, plain and wrapped, in rotation."""
    from lerobot_dsvla.envs import ActionPerturbationWrapper

    base = NullArm()
    base.reset(seed=0)
    none = ActionPerturbationWrapper(NullArm(), "none", horizon=1000)
    d2 = ActionPerturbationWrapper(NullArm(), "d2", horizon=1000)
    d2_out = ActionPerturbationWrapper(NullArm(), "d2", horizon=1000)
    for env in (none, d2, d2_out):
        env.reset(seed=0)

    def outside() -> None:
        d2_out.policy_step = d2_out.protocol.end  # past the window: validation and bookkeeping only

    d2_len = d2.protocol.length
    steppers = [
        Stepper("NullArm, plain", base),
        Stepper('wrapper "none"', none, reset=lambda: None),
        Stepper('wrapper "d2", in window', d2, in_window(d2)),
        Stepper('wrapper "d2", outside window', d2_out, outside),
    ]
    rng = np.random.default_rng(1)
    actions = random_actions(rng, d2_len)  # a d2 window's worth: every d2 step is perturbed
    times: dict[str, list[float]] = {s.name: [] for s in steppers}
    for rep in range(args.trivial_repeats + 2):
        for s in steppers:
            per_block = []
            for _ in range(args.trivial_blocks):
                per_block.append(1.0 / s.block(actions))
            if rep >= 2:  # two warm-up rounds
                times[s.name].append(statistics.median(per_block) * 1e6)
    return {name: statistics.median(v) for name, v in times.items()}


def main(argv: list[str] | None = None) -> None:
    """Parse flags, run both parts and print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=8, help="timed LIBERO blocks per variant")
    parser.add_argument("--block", type=int, default=10, help="LIBERO steps per block (<= 25, d2's window)")
    parser.add_argument("--image-size", type=int, default=64, help="camera height and width")
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--task-id", type=int, default=0)
    parser.add_argument(
        "--config-env",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also step the libero_perturbed env of LiberoPerturbedEnvConfig (a second simulator)",
    )
    parser.add_argument("--trivial-repeats", type=int, default=20, help="timed rounds on the trivial env")
    parser.add_argument("--trivial-blocks", type=int, default=40, help="blocks of 25 steps per round")
    parser.add_argument("--skip-libero", action="store_true", help="only time the trivial env")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")
    args = parser.parse_args(argv)

    set_env_defaults()
    run_and_report(run, args, args.json)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Both parts, printing the tables; returns the medians for ``--json``."""
    result: dict[str, Any] = {"machine": machine_line("MUJOCO_GL")}
    print(result["machine"])
    plain_step_s = None
    if not args.skip_libero:
        steppers, plain_step_s = bench_libero(args)
        print(
            f"\nLIBERO {args.suite} task {args.task_id}, {args.image_size}x{args.image_size} cameras, "
            f"{args.repeats} blocks of {args.block} steps per variant in rotation (starting variant shifted each repeat; after 1 warm-up block), "
            "random actions in [-1, 1] with gripper -1; median of the per-block rates\n"
        )
        print("| env | median steps/s | ratio to plain | resets |")
        print("|---|---:|---:|---:|")
        ref = statistics.median(steppers[0].rates)
        result["libero_steps_per_s"] = {}
        for s in steppers:
            rate = statistics.median(s.rates)
            result["libero_steps_per_s"][s.name] = rate
            print(f"| {s.name} | {rate:.2f} | {rate / ref:.3f} | {s.resets} |")

    us = bench_trivial(args)
    print(
        f"\nTrivial env: {args.trivial_repeats} rounds x {args.trivial_blocks} blocks of 25 steps per variant "
        "in rotation; median over rounds of the per-round median us/step\n"
    )
    header = "| env | median us/step | overhead vs plain, us |"
    header += " overhead / plain LIBERO step |" if plain_step_s else ""
    print(header)
    print("|---|---:|---:|" + ("---:|" if plain_step_s else ""))
    base_us = us["NullArm, plain"]
    result["trivial_us_per_step"] = dict(us)
    result["plain_libero_step_s"] = plain_step_s
    for name, value in us.items():
        row = f"| {name} | {value:.1f} | {value - base_us:.1f} |"
        if plain_step_s:
            row += f" {(value - base_us) * 1e-6 / plain_step_s:.2e} |"
        print(row)
    return result


if __name__ == "__main__":
    main()
