"""The closed-loop action-perturbation protocol (README, "The protocol").

A perturbation corrupts the *executed* 7-DoF action (3 translation, 3 rotation, 1 gripper) during a
window of policy steps ``[start, start + length)``. Inside the window, in this order:

1. the translation dims (0-2) are replaced by a fixed vector for the first ``override_steps``
   window steps;
2. Gaussian noise is added to dims 0-2 (``translation_std``) and 3-5 (``rotation_std``);
3. the gripper rule rewrites dim 6 for the first ``gripper_steps`` window steps (``"flip"``:
   ``-g``; ``"close"``: ``+1``);
4. the result is clipped to ``[-1, 1]``.

Outside the window the policy's action passes unchanged. The policy is never told that a
perturbation happens; :class:`ActionPerturbationWrapper` reports what was applied in
``info["perturbation"]`` for analysis only.

Pairing: the noise comes from a generator private to the wrapper and keyed by the reset seed, so
in ``lerobot-eval`` (reset seed = ``eval.seed`` + episode index) every policy meets the same
perturbation in the same episode, whatever the policy or the simulator consume from their own
generators.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

__all__ = [
    "ACTION_DIM",
    "GRIPPER_MODES",
    "DEFAULT_LEVELS",
    "PAPER_PRINTED_VALUES",
    "METRES_PER_ACTION_UNIT",
    "PERTURBATION_LEVELS",
    "PERTURBATION_PRESETS",
    "SEEDLESS_EPISODE_OFFSET",
    "ActionPerturbationWrapper",
    "PerturbationProtocol",
    "perturb_action",
    "validate_action",
]

ACTION_DIM = 7
"""Length of a LIBERO action: translation (0-2), rotation (3-5), gripper (6)."""

GRIPPER_MODES = ("none", "flip", "close")
"""``"none"``: keep the policy's gripper; ``"flip"``: execute ``-g``; ``"close"``: execute ``+1``."""

SEEDLESS_EPISODE_OFFSET = 2**31
"""Added to the wrapper's reset counter to key episodes reset without a seed (see the wrapper)."""

# Gaussian normals drawn per active step (dims 0-5), whatever the stds are: see `perturb_action`.
_NOISE_DIMS = 6


def _check_count(name: str, value: Any) -> int:
    """Return ``value`` as an int, or raise if it is not a non-negative integer."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(
            f"PerturbationProtocol.{name} must be a non-negative integer number of policy steps, "
            f"got {value!r} ({type(value).__name__})."
        )
    if value < 0:
        raise ValueError(
            f"PerturbationProtocol.{name} must be >= 0 (policy steps), got {value}. Use 0 to disable it."
        )
    return int(value)


def _check_std(name: str, value: Any) -> float:
    """Return ``value`` as a float, or raise if it is not a finite, non-negative number."""
    try:
        std = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"PerturbationProtocol.{name} must be a number, got {value!r}.") from None
    if not math.isfinite(std) or std < 0:
        raise ValueError(
            f"PerturbationProtocol.{name} is a standard deviation and must be finite and >= 0, "
            f"got {value!r}. Use 0.0 for no noise."
        )
    return std


@dataclass(frozen=True)
class PerturbationProtocol:
    """One level of the action-perturbation protocol: a window of policy steps and what happens in it.

    Steps are policy steps counted from 0 at each reset (LIBERO's settle no-ops run inside
    ``reset`` and are not counted). All fields are validated on construction; use :meth:`replace`
    or :meth:`from_level` with overrides to derive variants.

    Attributes:
        start: First perturbed policy step.
        length: Number of perturbed steps; the window is ``[start, start + length)``. 0 disables
            the perturbation.
        translation_std: Standard deviation of the noise added to dims 0-2.
        rotation_std: Standard deviation of the noise added to dims 3-5.
        translation_override: Vector written into dims 0-2 (before the noise) during the first
            ``override_steps`` window steps, or ``None``.
        override_steps: Number of window steps with the translation overwrite (<= ``length``).
        gripper_mode: ``"none"``, ``"flip"`` (execute ``-g``) or ``"close"`` (execute ``+1``).
        gripper_steps: Number of window steps the gripper rule applies to (<= ``length``).
        seed: Base seed of the perturbation's private generator; combined with the reset seed.
    """

    start: int = 10
    length: int = 0
    translation_std: float = 0.0
    rotation_std: float = 0.0
    translation_override: tuple[float, float, float] | None = None
    override_steps: int = 0
    gripper_mode: str = "none"
    gripper_steps: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        # Frozen dataclass: normalise through object.__setattr__ so that CLI-parsed values (lists,
        # numpy scalars) end up as plain, hashable Python types.
        for name in ("start", "length", "override_steps", "gripper_steps"):
            object.__setattr__(self, name, _check_count(name, getattr(self, name)))
        for name in ("translation_std", "rotation_std"):
            object.__setattr__(self, name, _check_std(name, getattr(self, name)))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) or self.seed < 0:
            raise ValueError(f"PerturbationProtocol.seed must be a non-negative integer, got {self.seed!r}.")
        object.__setattr__(self, "seed", int(self.seed))

        if self.translation_override is not None:
            override = self.translation_override
            try:
                values = tuple(float(v) for v in override)
            except (TypeError, ValueError):
                values = ()
            if len(values) != 3 or not all(math.isfinite(v) for v in values):
                raise ValueError(
                    "PerturbationProtocol.translation_override must be 3 finite numbers (x, y, z "
                    f"translation command) or None, got {override!r}."
                )
            object.__setattr__(self, "translation_override", values)
        if self.override_steps > 0 and self.translation_override is None:
            raise ValueError(
                f"PerturbationProtocol.override_steps={self.override_steps} needs a translation_override "
                "vector (e.g. (0.5, 0.0, 0.0)); set one, or set override_steps=0."
            )

        if self.gripper_mode not in GRIPPER_MODES:
            raise ValueError(
                f"PerturbationProtocol.gripper_mode must be one of {list(GRIPPER_MODES)}, "
                f"got {self.gripper_mode!r}."
            )
        for name in ("override_steps", "gripper_steps"):
            if getattr(self, name) > self.length:
                raise ValueError(
                    f"PerturbationProtocol.{name}={getattr(self, name)} is longer than the window "
                    f"(length={self.length}); it counts window steps, so it must be <= length."
                )

    @property
    def end(self) -> int:
        """First policy step after the window (``start + length``)."""
        return self.start + self.length

    @property
    def is_identity(self) -> bool:
        """True if the protocol never changes an in-bounds action.

        An empty window, or a window with no noise, no overwrite and no gripper rule. (In a
        non-empty window, an action outside ``[-1, 1]`` would still be clipped.)
        """
        if self.length == 0:
            return True
        overwrites = self.override_steps > 0
        grips = self.gripper_mode != "none" and self.gripper_steps > 0
        return self.translation_std == 0 and self.rotation_std == 0 and not overwrites and not grips

    def active(self, step: int) -> bool:
        """Whether policy step ``step`` (0-based) lies inside the window."""
        return self.start <= step < self.end

    def validate_horizon(self, horizon: int) -> None:
        """Raise if the window does not fit in an episode of ``horizon`` policy steps.

        Args:
            horizon: Maximum number of policy steps of an episode.

        Raises:
            ValueError: If the window ends after the horizon.
        """
        if self.length > 0 and self.end > horizon:
            raise ValueError(
                f"The perturbation window [{self.start}, {self.end}) ends at policy step {self.end}, past "
                f"the episode horizon of {horizon} steps; lower start/length or raise the horizon."
            )

    def replace(self, **changes: Any) -> PerturbationProtocol:
        """Return a copy with ``changes`` applied (validated like a new protocol)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-serialisable dict of the fields (the override vector as a list)."""
        data = dataclasses.asdict(self)
        if data["translation_override"] is not None:
            data["translation_override"] = list(data["translation_override"])
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PerturbationProtocol:
        """Inverse of :meth:`to_dict`; unknown keys raise a ValueError."""
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise ValueError(
                f"Unknown PerturbationProtocol field(s) {unknown}; valid fields are {sorted(fields)}."
            )
        return cls(**data)

    @classmethod
    def from_level(cls, level: str, **overrides: Any) -> PerturbationProtocol:
        """The preset for ``level`` (one of :data:`PERTURBATION_LEVELS`), with ``overrides`` applied.

        Args:
            level: Preset name, case-insensitive.
            **overrides: Field values replacing the preset's.

        Raises:
            ValueError: If the level is unknown or an override is invalid.
        """
        key = level.strip().lower() if isinstance(level, str) else level
        if key not in PERTURBATION_PRESETS:
            raise ValueError(
                f"Unknown perturbation level {level!r}; valid levels are {', '.join(PERTURBATION_LEVELS)}."
            )
        return PERTURBATION_PRESETS[key].replace(**overrides) if overrides else PERTURBATION_PRESETS[key]


PAPER_PRINTED_VALUES: dict[str, dict[str, float]] = {
    "d1": {"translation_std": 0.1, "rotation_std": 0.002},
}
"""Values the paper prints that differ from the adopted presets.

The paper gives d1's translation std as 0.1 yet says d2 *increases* it to 0.010; ``d1`` uses 0.005,
which completes the 0.005 / 0.010 / 0.015 progression, and ``d1_printed`` runs the printed value.
"""

_D1 = PerturbationProtocol(
    start=10, length=10, translation_std=0.005, rotation_std=0.002, gripper_mode="flip", gripper_steps=10
)

PERTURBATION_PRESETS: dict[str, PerturbationProtocol] = {
    "none": PerturbationProtocol(),
    # Steps 10-19; the gripper flip lasts the whole window.
    "d1": _D1,
    # d1 with the translation std the paper prints (0.1), so both readings can be reported side by side.
    "d1_printed": _D1.replace(**PAPER_PRINTED_VALUES["d1"]),
    # Steps 10-34.
    "d2": PerturbationProtocol(
        start=10,
        length=25,
        translation_std=0.010,
        rotation_std=0.004,
        translation_override=(0.50, 0.0, 0.0),
        override_steps=10,
        gripper_mode="close",
        gripper_steps=18,
    ),
    # Steps 10-44.
    "d3": PerturbationProtocol(
        start=10,
        length=35,
        translation_std=0.015,
        rotation_std=0.008,
        translation_override=(0.65, -0.40, 0.0),
        override_steps=12,
        gripper_mode="close",
        gripper_steps=25,
    ),
}
"""The paper's difficulty levels as this project adopts them (README, "The protocol"), in display order."""

METRES_PER_ACTION_UNIT = 0.05
"""Controller-goal displacement of a translation action of 1.0 in LIBERO's OSC controller (5 cm)."""

PERTURBATION_LEVELS: tuple[str, ...] = tuple(PERTURBATION_PRESETS)
"""Every level name, in display order (clean first, then by difficulty): the one list to import."""

DEFAULT_LEVELS: tuple[str, ...] = tuple(lv for lv in PERTURBATION_LEVELS if lv != "d1_printed")
"""The levels a benchmark runs unless told otherwise: clean and the three adopted difficulties."""


def validate_action(action: Any) -> np.ndarray:
    """Check a policy action and return it as a new float32 array of shape (7,).

    Args:
        action: The policy's output, anything ``np.asarray`` turns into numbers.

    Raises:
        ValueError: If it is not numeric, not shaped (7,), or has NaN/inf entries (those must
            never reach the simulator).
    """
    if action is None:
        raise ValueError(
            f"The policy's action is None; an action must be {ACTION_DIM} finite floats in [-1, 1] "
            "(3 translation, 3 rotation, 1 gripper: -1 open, +1 close), e.g. np.zeros(7, np.float32)."
        )
    try:
        with np.errstate(over="ignore"):  # values beyond float32 range become inf, reported below
            arr = np.array(action, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"The policy's action must be numeric (array-like of {ACTION_DIM} floats), got "
            f"{type(action).__name__}: {e}"
        ) from None
    if arr.shape != (ACTION_DIM,):
        got = f"a single number ({action!r})" if arr.ndim == 0 else f"shape {arr.shape}"
        raise ValueError(
            f"The policy's action must be one unbatched array of {ACTION_DIM} floats (3 translation, "
            f"3 rotation, 1 gripper), shape ({ACTION_DIM},); got {got}."
        )
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ValueError(
            f"The policy's action has non-finite values (NaN/inf) in dims {bad.tolist()}: "
            f"{np.array2string(arr, precision=4)}. This is the policy's output; it is not sent to "
            "the simulator."
        )
    return arr


def perturb_action(
    action: np.ndarray, step: int, protocol: PerturbationProtocol, rng: np.random.Generator
) -> tuple[np.ndarray, dict[str, Any]]:
    """Apply ``protocol`` to the policy's ``action`` at policy step ``step``.

    Pure function: the input is never modified. Outside the window the returned action has the
    input's values and ``rng`` is not touched. Inside it, exactly 6 standard normals are drawn per
    step, also when a std is 0, so the random stream (and hence the perturbation at every later
    step) does not depend on which components a protocol enables.

    Args:
        action: The policy's action, shape (7,).
        step: Policy step index, 0-based from the reset.
        protocol: What to apply.
        rng: The perturbation's private generator.

    Returns:
        The executed action (a new float32 array, shape (7,)) and a record with keys ``active``
        (bool), ``window_step`` (int, -1 outside the window), ``translation_overridden`` (bool),
        ``gripper_overridden`` (bool), ``noise`` (float64 array of the 6 values added to dims 0-5,
        zeros outside the window).
    """
    return _apply_protocol(validate_action(action), step, protocol, rng)


def _apply_protocol(
    policy_action: np.ndarray, step: int, protocol: PerturbationProtocol, rng: np.random.Generator
) -> tuple[np.ndarray, dict[str, Any]]:
    """:func:`perturb_action` on an action that :func:`validate_action` already checked."""
    executed = policy_action.copy()
    record: dict[str, Any] = {
        "active": False,
        "window_step": -1,
        "translation_overridden": False,
        "gripper_overridden": False,
        "noise": np.zeros(_NOISE_DIMS),
    }
    if not protocol.active(step):
        return executed, record

    window_step = step - protocol.start
    a = executed.astype(np.float64)
    # 1. Overwrite translation (before the noise, so the overwritten dims are noisy too).
    overridden = window_step < protocol.override_steps
    if overridden:
        a[:3] = protocol.translation_override
    # 2. Noise on dims 0-5; always 6 draws (see docstring).
    scale = np.repeat([protocol.translation_std, protocol.rotation_std], 3)
    noise = rng.standard_normal(_NOISE_DIMS) * scale
    a[:6] += noise
    # 3. Gripper rule (dim 6 never gets noise).
    gripper = protocol.gripper_mode != "none" and window_step < protocol.gripper_steps
    if gripper:
        a[6] = -a[6] if protocol.gripper_mode == "flip" else 1.0
    # 4. Clip last, so no stage can push the command out of the action space.
    np.clip(a, -1.0, 1.0, out=a)

    record.update(
        active=True,
        window_step=window_step,
        translation_overridden=overridden,
        gripper_overridden=gripper,
        noise=noise,
    )
    return a.astype(np.float32), record


class ActionPerturbationWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Corrupts the executed 7-DoF actions of an env according to a :class:`PerturbationProtocol`.

    Policy steps are counted from 0 at every reset. Observations are unchanged: the policy is not
    told about the perturbation. Each ``step`` adds to ``info`` a flat dict ``"perturbation"``
    (numpy values, so vector envs stack it per sub-env) with ``active``, ``step``,
    ``window_step`` (-1 outside the window), ``policy_action``, ``executed_action``,
    ``translation_overridden``, ``gripper_overridden`` and ``noise`` (the 6 values added to dims
    0-5). The protocol itself is the wrapper's ``protocol`` attribute.

    The noise comes from a private generator re-created at every reset from the key
    ``[protocol.seed, seed]`` (``reset(seed=seed)``) or ``[protocol.seed, 2**31 + k]`` when no seed
    is given, ``k`` counting this wrapper's resets from 0. In ``lerobot-eval`` the reset seed is
    ``eval.seed`` + episode index, so the same episode gets the same perturbation for every policy.

    Example:
        >>> import gymnasium as gym
        >>> import numpy as np
        >>> class Arm(gym.Env):
        ...     observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
        ...     action_space = gym.spaces.Box(-1.0, 1.0, (7,))
        ...     def reset(self, *, seed=None, options=None):
        ...         super().reset(seed=seed)
        ...         return np.zeros(1, np.float32), {}
        ...     def step(self, action):
        ...         return np.zeros(1, np.float32), 0.0, False, False, {}
        >>> env = ActionPerturbationWrapper(Arm(), "d2", horizon=220)
        >>> _ = env.reset(seed=7)
        >>> policy_action = np.array([0.1, 0.2, 0.0, 0.0, 0.0, 0.0, -1.0], np.float32)
        >>> for _ in range(10):  # steps 0-9: before the window, passed through untouched
        ...     _, _, _, _, info = env.step(policy_action)
        >>> bool((info["perturbation"]["executed_action"] == policy_action).all())
        True
        >>> _, _, _, _, info = env.step(policy_action)  # step 10: first window step
        >>> p = info["perturbation"]
        >>> bool(p["active"]), int(p["step"]), int(p["window_step"])
        (True, 10, 0)
        >>> p["executed_action"][[0, 6]].round(1)  # x overwritten to 0.5 (+ noise), gripper closed
        array([0.5, 1. ], dtype=float32)
        >>> env.policy_step, env.episode_key
        (11, (0, 7))
    """

    def __init__(
        self,
        env: gym.Env,
        protocol: PerturbationProtocol | str | Mapping[str, Any] = "none",
        horizon: int | None = None,
    ) -> None:
        """Wrap ``env``.

        Args:
            env: Env with a ``Box`` action space of shape (7,).
            protocol: A protocol, a preset name (see :data:`PERTURBATION_PRESETS`), or a dict of
                protocol fields.
            horizon: Episode length in policy steps to check the window against; defaults to the
                env's ``_max_episode_steps`` when it has one.

        Raises:
            ValueError: If the action space is not a 7-d Box, the protocol is invalid, or the
                window ends past the horizon.
        """
        if isinstance(protocol, str):
            resolved = PerturbationProtocol.from_level(protocol)
        elif isinstance(protocol, PerturbationProtocol):
            resolved = protocol
        elif isinstance(protocol, Mapping):
            resolved = PerturbationProtocol.from_dict(protocol)
        else:
            raise ValueError(
                "protocol must be a PerturbationProtocol, a level name "
                f"{list(PERTURBATION_PRESETS)} or a dict of fields, got {type(protocol).__name__}."
            )

        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or space.shape != (ACTION_DIM,):
            raise ValueError(
                f"ActionPerturbationWrapper needs a Box action space of shape ({ACTION_DIM},) (3 "
                f"translation, 3 rotation, 1 gripper), but the env has {space}."
            )

        if horizon is None:
            try:
                horizon = env.get_wrapper_attr("_max_episode_steps")
            except AttributeError:
                horizon = None
        if horizon is not None:
            resolved.validate_horizon(int(horizon))

        # Record a JSON-friendly form so that the env spec can be serialised and rebuilt.
        gym.utils.RecordConstructorArgs.__init__(self, protocol=resolved.to_dict(), horizon=horizon)
        gym.Wrapper.__init__(self, env)

        self.protocol: PerturbationProtocol = resolved
        self.horizon: int | None = None if horizon is None else int(horizon)
        self.policy_step: int = 0
        self.episode_key: tuple[int, int] | None = None
        self._episode_counter = 0
        self._rng: np.random.Generator | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the env, the policy-step count and the perturbation's generator."""
        if seed is None:
            key = (self.protocol.seed, SEEDLESS_EPISODE_OFFSET + self._episode_counter)
        else:
            if int(seed) < 0:
                raise ValueError(f"reset seed must be a non-negative integer, got {seed}.")
            key = (self.protocol.seed, int(seed))
        self._episode_counter += 1
        self.episode_key = key
        self._rng = np.random.default_rng(np.random.SeedSequence(list(key)))
        self.policy_step = 0
        return super().reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Validate the policy's action, perturb it, and step the env with the executed action.

        Raises:
            ValueError: If the action is not a finite float array of shape (7,).
            gymnasium.error.ResetNeeded: If called before ``reset``.
        """
        if self._rng is None:
            raise gym.error.ResetNeeded("Call reset() before step() on ActionPerturbationWrapper.")
        policy_action = validate_action(action)
        executed, record = _apply_protocol(policy_action, self.policy_step, self.protocol, self._rng)
        obs, reward, terminated, truncated, info = self.env.step(executed)
        info = {
            **info,
            "perturbation": {
                "active": np.bool_(record["active"]),
                "step": np.int64(self.policy_step),
                "window_step": np.int64(record["window_step"]),
                "policy_action": policy_action,
                "executed_action": executed,
                "translation_overridden": np.bool_(record["translation_overridden"]),
                "gripper_overridden": np.bool_(record["gripper_overridden"]),
                "noise": np.asarray(record["noise"], dtype=np.float64),
            },
        }
        self.policy_step += 1
        return obs, reward, terminated, truncated, info
