"""Configuration of the DS-VLA policy (``--policy.type=dsvla``).

Every choice the method leaves open is a field here, with the default this project settled on
(see the README's "Design decisions" table). The config imports nothing heavy, so LeRobot's
plugin discovery stays fast.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.optim import AdamWConfig, CosineDecayWithWarmupSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

logger = logging.getLogger(__name__)

HEAD_TYPES = ("dendritic", "lif", "mlp")
COMPUTE_DTYPES = ("float32", "bfloat16")
STATE_UPDATES = ("overwrite", "integrate")
ROUND_TARGETS = ("same", "consecutive")
ACTION_SPACES = ("delta", "eef_target")
# Dataset names of action dims 0-2 when they hold end-effector targets (lerobot-dsvla-record
# --action-space eef_target writes them).
EEF_TARGET_NAMES = ("target_x", "target_y", "target_z")
# The five hidden states before the last one, one cross-attention block each (NeuroVLA's public
# configuration: qformer_start_layer=-6, qformer_end_layer=-1).
DEFAULT_VLM_LAYERS = (-6, -5, -4, -3, -2)
DEFAULT_VLM = "Qwen/Qwen2.5-VL-3B-Instruct"
LIBERO_CAMERAS = (f"{OBS_IMAGES}.image", f"{OBS_IMAGES}.image2")
LIBERO_ACTION_DIM = 7
LIBERO_GRIPPER_DIM = 6


@PreTrainedConfig.register_subclass("dsvla")
@dataclass
class DSVLAConfig(PreTrainedConfig):
    """Configuration class for DS-VLA: a VLM, eight action queries, a state-conditioned FiLM and a
    dendritic spiking action head, run for two prediction rounds.

    The defaults reproduce the paper's setting on LIBERO (two 224x224 cameras, an 8-d state with a
    16-step history, 7-d delta actions in chunks of 8). ``configs/policy/`` holds ready-made files
    for the paper's setting and for a tiny CPU setting.

    Args:
        n_obs_steps: Must stay 1: the state history is read through ``state_history``.
        chunk_size: Actions predicted per round; also the number of action queries and of the
            head's internal steps per round.
        n_action_steps: Actions executed from each predicted chunk before re-planning. The default 1
            re-plans every control step, which closed-loop recovery relies on. At most
            ``chunk_size`` (``chunk_size * n_rounds`` with ``round_targets="consecutive"``).
        temporal_ensemble_coeff: If set, predict every control step and execute the exponentially
            weighted mean of every prediction made for the current step, with weights
            ``exp(-coeff * i)``, ``i = 0`` the oldest (LeRobot's ACT temporal ensembling; ACT uses
            0.01). Needs ``n_action_steps=1``. Off (None) by default, as in the paper.
        state_history: Number of past states (current one included) fed to the GRU.
        vlm_model_name: Hugging Face id or local folder of an image-text-to-text model.
        vlm_layers: Indices into the VLM's hidden states (``-1`` = last); one cross-attention block
            per selected layer, applied in the given order, all sharing one key/value projection
            ``W_p``. The default is the five states before the last, ``hidden_states[-6:-1]``.
        vlm_revision: Optional Hub revision of the VLM.
        vlm_torch_dtype: dtype the VLM weights are loaded in ("auto", "float32", "bfloat16", ...).
            Trainable weights are then kept in float32 whatever it says (the master weights AdamW
            updates), so "bfloat16" saves memory for the frozen parts only.
        dtype: Compute precision, LeRobot's policy field (``lerobot-train`` maps it to accelerate's
            ``mixed_precision``). "bfloat16": the VLM computes under bf16 autocast (in training and at
            inference alike) while trainable weights and optimizer state stay float32 and the state
            encoder, FiLM and spiking head compute in float32 (autocast off there). "float32": all
            float32.
        trust_remote_code: Let ``transformers`` run code shipped with the VLM. Off unless you opt in.
        vlm_image_backend: Image-processor backend of the VLM processor ("pil", "torchvision" or
            "auto" for the processor's default). "pil" is much faster for a few small images.
        freeze_vlm: Keep the whole VLM fixed.
        freeze_vision_tower: Keep only the VLM's vision encoder fixed.
        image_size: Side of the square images given to the VLM.
        query_dim: Width of the action queries and of the head input.
        query_num_heads: Attention heads of the query cross-attention.
        query_mlp_ratio: Hidden width of the query MLP as a multiple of ``query_dim``.
        gru_hidden_size: Hidden width of the state GRU.
        gru_num_layers: Layers of the state GRU.
        film_proj_dim: Width of the FiLM projections ``p_Z`` and ``p_S``.
        head_type: "dendritic" (DH-LIF, the method), "lif" (one branch per neuron) or "mlp"
            (OpenVLA-OFT-style regression head), all behind the same backbone, queries and FiLM.
        head_hidden_size: Neurons per spiking layer.
        head_num_layers: Spiking layers.
        head_num_branches: Dendritic branches per neuron (``lif`` forces 1).
        use_inhibitory_gate: Neuron-wise inhibitory gate; False is the ungated ablation.
        surrogate_slope: Slope of the fast-sigmoid surrogate gradient.
        tbptt_steps: Internal steps between gradient detachments of the neuron states.
        mask_seed: Seed of the fixed dendritic masks (the masks are also saved with the weights).
        n_rounds: Prediction rounds; the final chunk is the last round's.
        state_update: How round r's chunk rewrites the state history for round r + 1.
        integrate_gain: Gain of the ``integrate`` update (normalised state units per normalised
            action unit).
        round_loss_weights: Weight of each round's L1 loss.
        round_targets: ``"same"`` (the paper's reading): every round regresses the same
            ``chunk_size`` actions and the policy outputs the last round's chunk.
            ``"consecutive"`` (NeuroVLA's public code): round ``r`` regresses actions
            ``r * chunk_size .. (r + 1) * chunk_size - 1`` of a ``chunk_size * n_rounds`` label, and
            the policy outputs all rounds' chunks back to back.
        binarize_gripper: Snap the de-normalised gripper command to -1 / +1 (LIBERO's convention),
            when the action has a gripper dim.
        gripper_dim: Index of the binary gripper command in the action. None (the default) derives it
            from the features: the last dim of a 7-d action (LIBERO's x, y, z, roll, pitch, yaw,
            gripper), no gripper dim otherwise (e.g. an SO-100's 6 joint positions).
        action_space: What action dims 0-2 of the training data are. ``"delta"`` (the paper): LIBERO's
            translation commands. ``"eef_target"``: the end-effector position each command aims at, in
            metres (data recorded with ``lerobot-dsvla-record --action-space eef_target``); the
            post-processor turns predictions back into deltas from the current state, so a policy that
            replays the demonstrations' waypoints corrects any drift of the arm by construction, and
            the checkpoint runs in a plain LIBERO env. None (the default) follows the dataset: its
            action names ``target_x, target_y, target_z`` mean ``"eef_target"``, anything else
            ``"delta"``; an explicit value must agree with them.
        eef_target_metres_per_unit: Controller-goal motion per translation action unit used by that
            conversion (LIBERO's operational-space controller: 0.05 m).
        action_feature_names: Names of the dataset's action dims; ``make_policy`` fills it in.
        record_dynamics_dir: Kept so that configs saved by lerobot-dsvla 0.1 load; must stay None. The
            head's dynamics are recorded by a hook the benchmark attaches
            (``lerobot-dsvla-benchmark --record-dynamics``; ``DSVLAPolicy.register_dynamics_hook``).
        optimizer_lr: Learning rate of everything but the VLM.
        optimizer_lr_vlm: Learning rate of the VLM (when it trains).
    """

    # Input / output structure.
    n_obs_steps: int = 1
    chunk_size: int = 8
    n_action_steps: int = 1
    temporal_ensemble_coeff: float | None = None
    state_history: int = 16

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    # Vision-language backbone.
    vlm_model_name: str = DEFAULT_VLM
    vlm_layers: list[int] = field(default_factory=lambda: list(DEFAULT_VLM_LAYERS))
    vlm_revision: str | None = None
    vlm_torch_dtype: str = "auto"
    dtype: str = "float32"
    trust_remote_code: bool = False
    vlm_image_backend: str = "pil"
    freeze_vlm: bool = False
    freeze_vision_tower: bool = False
    image_size: int = 224

    # Action queries.
    query_dim: int = 768
    query_num_heads: int = 8
    query_mlp_ratio: int = 4

    # State encoder and FiLM fusion.
    gru_hidden_size: int = 64
    gru_num_layers: int = 2
    film_proj_dim: int = 256

    # Action head.
    head_type: str = "dendritic"
    head_hidden_size: int = 1536
    head_num_layers: int = 3
    head_num_branches: int = 2
    use_inhibitory_gate: bool = True
    surrogate_slope: float = 25.0
    tbptt_steps: int = 8
    mask_seed: int = 0

    # Prediction rounds and loss.
    n_rounds: int = 2
    state_update: str = "overwrite"
    integrate_gain: float = 1.0
    round_loss_weights: list[float] = field(default_factory=lambda: [1.0, 1.0])
    round_targets: str = "same"

    # Action post-processing.
    binarize_gripper: bool = True
    gripper_dim: int | None = None
    action_space: str | None = None
    eef_target_metres_per_unit: float = 0.05
    action_feature_names: list[str] | None = None

    # Analysis: per-step head dynamics written during rollouts (None records nothing).
    record_dynamics_dir: str | None = None

    # Training presets.
    optimizer_lr: float = 1e-4
    optimizer_lr_vlm: float = 1e-5
    optimizer_betas: tuple[float, float] = (0.9, 0.95)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 1_000
    scheduler_decay_steps: int = 30_000
    scheduler_decay_lr: float = 2.5e-6

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.n_obs_steps != 1:
            raise ValueError(
                f"n_obs_steps must be 1 for DS-VLA (got {self.n_obs_steps}); the state history length "
                "is set with `state_history`."
            )
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}.")
        if self.n_rounds < 1:
            raise ValueError(f"n_rounds must be >= 1, got {self.n_rounds}.")
        if self.round_targets not in ROUND_TARGETS:
            raise ValueError(f"round_targets must be one of {ROUND_TARGETS}, got {self.round_targets!r}.")
        if not 1 <= self.n_action_steps <= self.output_horizon:
            raise ValueError(
                f"n_action_steps must be between 1 and {self.output_horizon} (the actions one prediction "
                f"outputs: chunk_size={self.chunk_size}"
                + (f" x n_rounds={self.n_rounds}" if self.round_targets == "consecutive" else "")
                + f"), got {self.n_action_steps}."
            )
        if self.record_dynamics_dir is not None:
            raise ValueError(
                "policy.record_dynamics_dir is no longer read: the head's dynamics are recorded by a hook "
                "that the benchmark attaches. Use `lerobot-dsvla-benchmark --record-dynamics`, or "
                "`python -m lerobot_dsvla.benchmark.eval_launcher --dsvla.dynamics_dir=DIR <lerobot-eval "
                "arguments>`, or call DSVLAPolicy.register_dynamics_hook from Python."
            )
        if self.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            raise ValueError(
                "temporal_ensemble_coeff needs n_action_steps=1 (it predicts every step and blends the "
                f"overlapping predictions); got n_action_steps={self.n_action_steps}."
            )
        if self.state_history < 1:
            raise ValueError(f"state_history must be >= 1, got {self.state_history}.")
        if self.head_type not in HEAD_TYPES:
            raise ValueError(f"head_type must be one of {HEAD_TYPES}, got {self.head_type!r}.")
        if self.state_update not in STATE_UPDATES:
            raise ValueError(f"state_update must be one of {STATE_UPDATES}, got {self.state_update!r}.")
        if self.action_space is not None and self.action_space not in ACTION_SPACES:
            raise ValueError(
                f"action_space must be one of {ACTION_SPACES} or None (follow the dataset's action names), "
                f"got {self.action_space!r}."
            )
        self._check_state_update_fits_the_actions()
        if not self.eef_target_metres_per_unit > 0:
            raise ValueError(
                f"eef_target_metres_per_unit must be > 0, got {self.eef_target_metres_per_unit}."
            )
        if len(self.round_loss_weights) != self.n_rounds:
            raise ValueError(
                f"round_loss_weights needs one weight per round: n_rounds={self.n_rounds} but "
                f"{len(self.round_loss_weights)} weights were given ({self.round_loss_weights})."
            )
        if any(w < 0 for w in self.round_loss_weights) or sum(self.round_loss_weights) <= 0:
            raise ValueError(
                f"round_loss_weights must be non-negative with a positive sum, got {self.round_loss_weights}."
            )
        if not self.vlm_layers:
            raise ValueError("vlm_layers must select at least one hidden layer, e.g. [-1].")
        if self.dtype not in COMPUTE_DTYPES:
            raise ValueError(
                f"dtype must be one of {COMPUTE_DTYPES} (the compute precision; trainable weights stay "
                f"float32 either way), got {self.dtype!r}."
            )
        if self.query_dim % self.query_num_heads != 0:
            raise ValueError(
                f"query_dim={self.query_dim} must be divisible by query_num_heads={self.query_num_heads}."
            )
        if self.head_type == "dendritic" and self.head_num_branches < 2:
            raise ValueError(
                "A dendritic head needs head_num_branches >= 2; use head_type='lif' for point neurons."
            )
        if self.tbptt_steps < 1:
            raise ValueError(f"tbptt_steps must be >= 1, got {self.tbptt_steps}.")
        if self.image_size % 28 != 0:
            raise ValueError(
                f"image_size must be a multiple of 28 (Qwen-VL patch 14 x merge 2), got {self.image_size}."
            )

    # ---- LeRobot's policy-config contract ---------------------------------------------------

    @property
    def observation_delta_indices(self) -> list[int]:
        # LeRobot applies one list to every observation key, images included. The plugin narrows
        # the frames loaded for images to the current one (see `lerobot_dsvla.data`); the model
        # accepts either layout.
        return list(range(1 - self.state_history, 1))

    def delta_indices_for(self, key: str) -> list[int] | None:
        """Delta indices for one dataset key (used by the plugin's per-key loader)."""
        if key == OBS_STATE:
            return self.observation_delta_indices
        if key.startswith(OBS_IMAGES):
            return [0]
        if key == ACTION:
            return self.action_delta_indices
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.output_horizon))

    @property
    def output_horizon(self) -> int:
        """Actions one prediction outputs (and the training label's length)."""
        return self.chunk_size * self.n_rounds if self.round_targets == "consecutive" else self.chunk_size

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
        )

    def validate_features(self) -> None:
        """Check that the dataset or env provides what DS-VLA reads.

        Raises:
            ValueError: If a camera, the state or the action is missing or has the wrong size.
        """
        images = [k for k, f in self.input_features.items() if f.type is FeatureType.VISUAL]
        if not images:
            raise ValueError(
                "DS-VLA needs at least one camera input (a feature of type VISUAL such as "
                f"{LIBERO_CAMERAS[0]!r}); the input features are {sorted(self.input_features)}. "
                "Map your camera keys with --rename_map if they are named differently."
            )
        if len(images) == 1:
            logger.warning(
                "DS-VLA gets one camera (%s); the paper's setting uses two (%s). If the dataset has a second "
                "camera under another name, map it with --rename_map.",
                images[0],
                " and ".join(LIBERO_CAMERAS),
            )
        if OBS_STATE not in self.input_features:
            raise ValueError(
                f"DS-VLA needs the robot state {OBS_STATE!r} as input; the input features are "
                f"{sorted(self.input_features)}."
            )
        if ACTION not in self.output_features:
            raise ValueError(
                f"DS-VLA needs an {ACTION!r} output feature; got {sorted(self.output_features)}."
            )
        names = self.action_feature_names
        targets = names is not None and tuple(names[:3]) == EEF_TARGET_NAMES
        if self.action_space is None:  # follow the dataset
            self.action_space = "eef_target" if targets else "delta"
        elif names is not None and targets != (self.action_space == "eef_target"):
            wanted = "eef_target" if targets else "delta"
            raise ValueError(
                f"The dataset's action dims are named {list(names[:3])} ("
                + ("end-effector targets" if targets else "not end-effector targets")
                + f") but policy.action_space={self.action_space!r}: train with "
                f"--policy.action_space={wanted}, or leave it unset to follow the dataset."
            )
        self._check_state_update_fits_the_actions()
        action_dim = self.action_dim
        if self.action_space == "eef_target" and (action_dim < 3 or self.state_dim < 3):
            raise ValueError(
                "action_space='eef_target' needs the end-effector position in action dims 0-2 and state "
                f"dims 0-2; the action has {action_dim} dims and the state {self.state_dim}."
            )
        if self.gripper_dim is not None and not 0 <= self.gripper_dim < action_dim:
            raise ValueError(
                f"gripper_dim={self.gripper_dim} is outside the action's {action_dim} dims. Set "
                "--policy.gripper_dim to the index of a binary gripper command, or leave it unset (None) "
                "to derive it from the features."
            )

    def _check_state_update_fits_the_actions(self) -> None:
        if self.action_space == "eef_target" and self.state_update == "integrate":
            raise ValueError(
                "state_update='integrate' adds the predicted actions to the state as deltas, which "
                "action_space='eef_target' actions are not; use state_update='overwrite'."
            )

    @property
    def camera_keys(self) -> list[str]:
        """Camera feature keys in a fixed order (LIBERO's agent view first, then the wrist)."""
        return sorted(self.image_features)

    @property
    def state_dim(self) -> int:
        return self.robot_state_feature.shape[-1]

    @property
    def action_dim(self) -> int:
        return self.action_feature.shape[-1]

    @property
    def resolved_gripper_dim(self) -> int | None:
        """The gripper dim in use: ``gripper_dim`` if set, else 6 for a 7-d action, else None."""
        if self.gripper_dim is not None:
            return self.gripper_dim
        return LIBERO_GRIPPER_DIM if self.action_dim == LIBERO_ACTION_DIM else None
