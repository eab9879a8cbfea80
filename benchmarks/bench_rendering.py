"""What LIBERO's CPU rendering costs, and what its offscreen buffer settings change.

One LeRobot ``LiberoEnv`` (``libero_object`` task 0, ``--image-size`` square cameras, built with this
package's ``libero_perturbed`` config) is rendered and stepped under each variant of the offscreen
buffer in turn, in rounds, in one process, so machine load falls on every variant alike:

- ``libero``: LIBERO's own buffer (640 x 480, 4x multisampling), what recording and evaluation use;
- ``no_msaa``: the same buffer without multisampling (``model.vis.quality.offsamples = 0``);
- ``small``: a buffer the size of the cameras, multisampled;
- ``small_no_msaa``: both.

Each round times ``--renders`` renders of the two cameras and ``--steps`` env steps (zero motion,
gripper open) per variant; the table gives medians over all rounds, the ratio to ``libero`` and the
mean absolute pixel change of the two camera images against ``libero`` (0-255 scale).

Example:
    ```bash
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_rendering.py --rounds 3
    ```
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np
from bench_common import machine_line, run_and_report
from bench_wrapper_overhead import set_env_defaults

CAMERAS = ("agentview", "robot0_eye_in_hand")
# name: (multisampling, buffer the size of the cameras); otherwise LIBERO's own buffer settings.
VARIANTS: dict[str, tuple[bool, bool]] = {
    "libero": (True, False),
    "no_msaa": (False, False),
    "small": (True, True),
    "small_no_msaa": (False, True),
}


def build_env(image_size: int) -> Any:
    """The base LeRobot LIBERO env of ``libero_object`` task 0, reset."""
    from lerobot_dsvla.envs.libero_setup import prepare_libero

    prepare_libero()
    from lerobot.envs.libero import _get_suite

    from lerobot_dsvla.envs.configs import LiberoPerturbedEnvConfig

    config = LiberoPerturbedEnvConfig(
        task="libero_object", observation_height=image_size, observation_width=image_size, hard_reset=False
    )
    (make,) = config.base_env_fns(_get_suite("libero_object"), "libero_object", 0, n_envs=1)
    env = make()
    env.reset(seed=0)
    return env


def use_variant(
    sim: Any, defaults: tuple[int, int, int], variant: tuple[bool, bool], image_size: int
) -> None:
    """Rebuild the MuJoCo render context with a variant's offscreen buffer."""
    multisampling, camera_sized = variant
    samples, width, height = defaults
    sim.model.vis.quality.offsamples = samples if multisampling else 0
    sim.model.vis.global_.offwidth = image_size if camera_sized else width
    sim.model.vis.global_.offheight = image_size if camera_sized else height
    context = sim._render_context_offscreen
    context.con.free()
    context._set_mujoco_context_and_buffers()


def run(args: argparse.Namespace) -> dict[str, Any]:
    from lerobot_dsvla.experts.pick_place import raw_env_of

    env = build_env(args.image_size)
    sim = raw_env_of(env).sim
    defaults = (
        sim.model.vis.quality.offsamples,
        sim.model.vis.global_.offwidth,
        sim.model.vis.global_.offheight,
    )
    size = args.image_size
    renders: dict[str, list[float]] = {name: [] for name in VARIANTS}
    steps: dict[str, list[float]] = {name: [] for name in VARIANTS}
    images: dict[str, list[np.ndarray]] = {}
    still = np.zeros(7, dtype=np.float32)
    still[6] = -1.0
    for name, variant in VARIANTS.items():  # every variant's images of one and the same state
        use_variant(sim, defaults, variant, size)
        images[name] = [sim.render(size, size, camera_name=camera) for camera in CAMERAS]
    for _ in range(args.rounds):
        for name, variant in VARIANTS.items():
            use_variant(sim, defaults, variant, size)
            for _ in range(args.renders):
                start = time.perf_counter()
                for camera in CAMERAS:
                    sim.render(size, size, camera_name=camera)
                renders[name].append(time.perf_counter() - start)
            for _ in range(args.steps):
                start = time.perf_counter()
                env.step(still)
                steps[name].append(time.perf_counter() - start)
    env.close()

    print(machine_line("MUJOCO_GL"))
    print(
        f"LIBERO buffer {defaults[1]} x {defaults[2]}, {defaults[0]}x multisampling; cameras {size} x {size}; "
        f"{args.rounds} rounds of {args.renders} renders and {args.steps} steps per variant"
    )
    print("| variant | two renders, ms | ratio | env step, ms | ratio | mean pixel change |")
    print("|---|---:|---:|---:|---:|---:|")
    base_render = statistics.median(renders["libero"]) * 1e3
    base_step = statistics.median(steps["libero"]) * 1e3
    result: dict[str, Any] = {}
    for name in VARIANTS:
        render_ms = statistics.median(renders[name]) * 1e3
        step_ms = statistics.median(steps[name]) * 1e3
        change = float(
            np.mean(
                [
                    np.abs(a.astype(int) - b.astype(int)).mean()
                    for a, b in zip(images[name], images["libero"], strict=True)
                ]
            )
        )
        result[name] = {"render_ms": render_ms, "step_ms": step_ms, "pixel_change": change}
        print(
            f"| {name} | {render_ms:.1f} | {base_render / render_ms:.2f}x | {step_ms:.1f} | "
            f"{base_step / step_ms:.2f}x | {change:.2f} |"
        )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--renders", type=int, default=20)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--json", action="store_true", help="print the figures as JSON only")
    args = parser.parse_args()
    set_env_defaults()
    run_and_report(run, args, args.json)


if __name__ == "__main__":
    main()
