"""DS-VLA policy: VLM features, action queries, state-conditioned FiLM and a dendritic spiking head.

One prediction runs ``n_rounds`` rounds. Round ``r`` encodes the state history ``S_r`` with a GRU,
modulates the action queries with it, and lets the head run one internal step per query, giving an
action chunk ``A_r``. ``S_{r+1} = U(A_r, S_r)`` feeds the next round; the head's neuron states carry
over (no reset) with gradients cut at the round boundary. With ``round_targets="same"`` every
round regresses the same chunk and the last round's is the output; with ``"consecutive"`` round
``r`` regresses the ``r``-th chunk of a longer label and the output is all chunks in order.

Use through LeRobot's CLIs (``lerobot-train --policy.type=dsvla``,
``lerobot-eval --policy.path=...``) or directly::

    policy = DSVLAPolicy.from_pretrained("path/or/hub-id")
    action = policy.select_action(batch)  # batch after the saved preprocessor
"""

import os
from collections import deque
from pathlib import Path
from typing import Any, Protocol

import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.act.modeling_act import ACTTemporalEnsembler
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from lerobot_dsvla.policies.dsvla.action_heads import HeadState, build_action_head_from_config
from lerobot_dsvla.policies.dsvla.checkpoint_files import check_safetensors
from lerobot_dsvla.policies.dsvla.configuration_dsvla import DSVLAConfig
from lerobot_dsvla.policies.dsvla.fusion import ActionQueryExtractor, GatedFiLM, StateHistoryEncoder
from lerobot_dsvla.policies.dsvla.vlm_backbone import VLMBackbone, load_vlm, save_vlm_files

BUNDLED_VLM_DIR = "vlm"


class DynamicsHook(Protocol):
    """Receives the head's per-step diagnostics during rollouts (see ``register_dynamics_hook``)."""

    def start_episode(self) -> None:
        """Called by ``reset``: a new episode starts."""

    def add(self, step: int, dynamics: dict[str, Tensor]) -> None:
        """Called after each prediction with its policy step and the final round's dynamics."""


class _HookHandle:
    def __init__(self, hooks: list[DynamicsHook], hook: DynamicsHook) -> None:
        self._hooks, self._hook = hooks, hook

    def remove(self) -> None:
        if self._hook in self._hooks:
            self._hooks.remove(self._hook)


ACTION_PAD_KEY = f"{ACTION}_is_pad"


def update_state_history(
    actions: Tensor, states: Tensor, mode: str, gain: float = 1.0, gripper_dim: int | None = 6
) -> Tensor:
    """The state update ``U`` between prediction rounds.

    Args:
        actions: The round's chunk ``[B, T, A]`` (normalised).
        states: The round's state history ``[B, H, S]`` (normalised), oldest first.
        mode: ``"overwrite"`` (NeuroVLA's public code): a zero history whose first ``min(T, H)`` rows
            hold the actions in dims ``0..A-1``; the dims past the action's (LIBERO: the second
            gripper finger, dim 7) keep their old values in every row.
            ``"integrate"``: the history shifted by ``T`` with predicted rows appended, each the last
            state plus ``gain`` times the running sum of the action dims (the gripper's excepted) in
            the first ``min(A, S)`` state dims.
        gain: Scale of the ``integrate`` update.
        gripper_dim: Action dim the ``integrate`` update leaves out (None: none). Any state and
            action sizes work: the modes touch the first ``min(A, S)`` dims and keep the rest.

    Returns:
        The next round's history ``[B, H, S]``.
    """
    batch, horizon, state_dim = states.shape
    chunk, action_dim = actions.shape[1], actions.shape[2]
    if mode == "overwrite":
        rows = min(chunk, horizon)
        dims = min(action_dim, state_dim)
        new = torch.zeros_like(states)
        new[:, :rows, :dims] = actions[:, :rows, :dims].to(states.dtype)
        new[:, :, dims:] = states[:, :, dims:]
        return new
    if mode == "integrate":
        dims = [d for d in range(min(action_dim, state_dim)) if d != gripper_dim]
        last = states[:, -1:, :].expand(batch, chunk, state_dim).clone()
        last[..., dims] = last[..., dims] + gain * torch.cumsum(actions[..., dims].to(states.dtype), dim=1)
        return torch.cat([states, last], dim=1)[:, -horizon:]
    raise ValueError(f"Unknown state_update {mode!r}; use 'overwrite' or 'integrate'.")


class DSVLAModel(nn.Module):
    """The network: VLM -> action queries -> (GRU state, gated FiLM) -> action head, per round."""

    def __init__(self, config: DSVLAConfig, vlm: nn.Module, processor: Any) -> None:
        super().__init__()
        self.config = config
        compute_dtype = torch.bfloat16 if config.dtype == "bfloat16" else None
        self.vlm = VLMBackbone(vlm, processor, config.vlm_layers, config.image_size, compute_dtype)
        self.vlm.freeze(config.freeze_vlm, config.freeze_vision_tower)
        self.queries = ActionQueryExtractor(
            num_queries=config.chunk_size,
            dim=config.query_dim,
            kv_dim=self.vlm.hidden_size,
            num_layers=len(config.vlm_layers),
            num_heads=config.query_num_heads,
            mlp_ratio=config.query_mlp_ratio,
        )
        self.state_encoder = StateHistoryEncoder(
            config.state_dim, config.gru_hidden_size, config.gru_num_layers
        )
        self.film = GatedFiLM(config.query_dim, config.gru_hidden_size, config.film_proj_dim)
        self.action_head = build_action_head_from_config(config)

    def encode(self, images: list[Tensor], instructions: list[str]) -> Tensor:
        """Action-query features ``Z`` ``[B, chunk_size, query_dim]`` from cameras and instruction."""
        hidden, mask = self.vlm(images, instructions)
        return self.queries(hidden, mask)

    def forward(
        self, features: Tensor, states: Tensor, record_dynamics: bool = False
    ) -> tuple[list[Tensor], list[dict[str, Tensor]]]:
        """Run the prediction rounds.

        Args:
            features: ``Z`` ``[B, chunk_size, query_dim]``.
            states: Normalised state history ``[B, state_history, state_dim]``, oldest first.
            record_dynamics: Also return the head's per-round diagnostics.

        Returns:
            One chunk ``[B, chunk_size, action_dim]`` per round, and per-round dynamics (empty
            dicts unless requested or for the MLP head).
        """
        with torch.autocast(features.device.type, enabled=False):
            # Membrane arithmetic and threshold tests in float32, whatever autocast surrounds the call.
            return self._rounds(features.float(), states.float(), record_dynamics)

    def _rounds(
        self, features: Tensor, states: Tensor, record_dynamics: bool
    ) -> tuple[list[Tensor], list[dict[str, Tensor]]]:
        chunks: list[Tensor] = []
        dynamics: list[dict[str, Tensor]] = []
        head_state: HeadState | None = None
        for round_index in range(self.config.n_rounds):
            modulated = self.film(features, self.state_encoder(states))
            out = self.action_head(modulated, head_state, record_dynamics=record_dynamics)
            chunks.append(out.actions)
            dynamics.append(out.dynamics or {})
            head_state = out.state
            if round_index + 1 < self.config.n_rounds:
                # Round r + 1 conditions on round r's chunk as data, not as a gradient path, in line
                # with the TBPTT cut of the neuron states at the same boundary.
                states = update_state_history(
                    out.actions.detach(),
                    states,
                    self.config.state_update,
                    self.config.integrate_gain,
                    self.config.resolved_gripper_dim,
                )
        return chunks, dynamics


class DSVLAPolicy(PreTrainedPolicy):
    """DS-VLA as a LeRobot policy.

    Args:
        config: The policy config; its input/output features must already be set (LeRobot's
            ``make_policy`` does it from the dataset or env).
        dataset_stats: Unused by the model (normalisation lives in the processors); accepted for
            LeRobot's factory.
        bundled_vlm_dir: Folder with the VLM's config and processor saved next to a checkpoint; the
            weights then come from the checkpoint instead of a download.
    """

    config_class = DSVLAConfig
    name = "dsvla"

    def __init__(
        self,
        config: DSVLAConfig,
        dataset_stats: dict[str, dict[str, Tensor]] | None = None,
        bundled_vlm_dir: str | Path | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(config)
        config.validate_features()
        self.config = config
        source = str(bundled_vlm_dir) if bundled_vlm_dir is not None else config.vlm_model_name
        vlm, processor = load_vlm(
            source,
            revision=None if bundled_vlm_dir is not None else config.vlm_revision,
            torch_dtype=config.vlm_torch_dtype,
            trust_remote_code=config.trust_remote_code,
            weights=bundled_vlm_dir is None,
            image_backend=config.vlm_image_backend,
        )
        self.model = DSVLAModel(config, vlm, processor)
        self._dynamics_hooks: list[DynamicsHook] = []
        self.last_dynamics: list[dict[str, Tensor]] = []
        self.reset()

    # ---- analysis hooks ----------------------------------------------------------------------

    def register_dynamics_hook(self, hook: DynamicsHook) -> _HookHandle:
        """Have ``hook`` receive the head's per-step dynamics during rollouts.

        While a hook is registered, predictions also compute the head's diagnostics (firing rates,
        gate values, branch-state magnitudes); ``reset`` calls ``hook.start_episode()`` and each
        prediction ``hook.add(step, dynamics)``. The benchmark attaches
        :class:`lerobot_dsvla.benchmark.dynamics_recorder.DynamicsRecorder` this way.

        Returns:
            A handle whose ``remove()`` detaches the hook.
        """
        self._dynamics_hooks.append(hook)
        return _HookHandle(self._dynamics_hooks, hook)

    @property
    def record_dynamics(self) -> bool:
        """Whether predictions compute the head's diagnostics (a dynamics hook is registered)."""
        return bool(getattr(self, "_dynamics_hooks", None))

    # ---- checkpoints ----------------------------------------------------------------------

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        super()._save_pretrained(save_directory, state_dict)
        save_vlm_files(self.model.vlm.model, self.model.vlm.processor, Path(save_directory) / BUNDLED_VLM_DIR)

    @classmethod
    def from_pretrained(
        cls,
        pretrained_name_or_path: str | Path,
        *,
        config: PreTrainedConfig | None = None,
        revision: str | None = None,
        cache_dir: str | Path | None = None,
        local_files_only: bool = False,
        token: str | bool | None = None,
        **kwargs: Any,
    ) -> "DSVLAPolicy":
        """Load a checkpoint (local folder or Hub id), rebuilding the VLM from the files bundled with
        it so that only the checkpoint itself needs to be reachable."""
        _check_checkpoint_location(pretrained_name_or_path)
        hub = {
            "revision": revision,
            "cache_dir": cache_dir,
            "local_files_only": local_files_only,
            "token": token,
        }
        if config is None:
            config = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub)
        bundled = _bundled_vlm_dir(pretrained_name_or_path, **hub)
        return super().from_pretrained(
            pretrained_name_or_path, config=config, bundled_vlm_dir=bundled, **hub, **kwargs
        )

    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg: Any | None = None,
        dataset_meta: Any | None = None,
    ) -> Any:
        """LeRobot's model card with the method, the backbone and the training data named."""
        card = super().generate_model_card(dataset_repo_id, model_type, license, tags, cfg, dataset_meta)
        config = self.config
        backbone = config.vlm_model_name
        if "/" in backbone and not Path(backbone).exists():
            card.data.base_model = backbone
        card.data.tags = sorted(set(card.data.tags or []) | {"dsvla", "spiking-neural-network", "dendritic"})
        gate = "with" if config.use_inhibitory_gate else "without"
        section = (
            "## DS-VLA\n\n"
            "A vision-language-action policy whose action head is built from dendritic spiking neurons "
            "(DH-LIF: multi-branch leaky integrate-and-fire units with learned branch decays), "
            f"{gate} the neuron-wise inhibitory gate.\n\n"
            f"- **Backbone (VLM):** `{backbone}`, hidden layers {config.vlm_layers}\n"
            f"- **Action head:** `{config.head_type}`, {config.head_num_layers} layers x {config.head_hidden_size} "
            f"neurons x {config.head_num_branches} branches; {config.n_rounds} prediction rounds of "
            f"{config.chunk_size} actions\n"
            f"- **Training data:** `{dataset_repo_id}`\n"
            "- **Code:** the `lerobot_policy_dsvla` plugin (`pip install` it, then `lerobot-eval "
            "--policy.path=<this repo>`; `--env.type=libero_perturbed` evaluates under action perturbations)\n\n"
        )
        card.text = section + card.text
        return card

    # ---- training ---------------------------------------------------------------------------

    def get_optim_params(self) -> list[dict[str, Any]]:
        """Two parameter groups: the VLM at ``optimizer_lr_vlm``, everything else at the preset lr."""
        vlm_params = [p for p in self.model.vlm.parameters() if p.requires_grad]
        vlm_ids = {id(p) for p in self.model.vlm.parameters()}
        other = [p for p in self.parameters() if p.requires_grad and id(p) not in vlm_ids]
        groups: list[dict[str, Any]] = [{"params": other}]
        if vlm_params:
            groups.append({"params": vlm_params, "lr": self.config.optimizer_lr_vlm})
        return groups

    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[Tensor, dict[str, float]]:
        """L1 loss of every round's chunk against its target chunk (padding masked).

        With ``round_targets="same"`` every round's target is the whole ``chunk_size`` label; with
        ``"consecutive"`` round ``r`` is scored on label steps ``r * chunk_size`` onwards.

        Args:
            batch: A training batch after the preprocessor.
            reduction: ``"mean"``: one scalar, the mean over every valid step of the batch.
                ``"none"``: one loss per sample ``[B]`` (each the mean over its own valid steps), as
                ``lerobot-train``'s sample-weighting path asks for.

        Returns:
            The loss and the per-round L1 values (batch means) for logging.
        """
        if reduction not in ("mean", "none"):
            raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}.")
        if ACTION not in batch:
            raise KeyError(f"Training batch has no {ACTION!r} key; got {sorted(batch)}.")
        target = batch[ACTION]
        if target.ndim == 2:
            target = target.unsqueeze(1)
        if target.shape[-1] != self.config.action_dim:
            raise ValueError(
                f"Actions have {target.shape[-1]} dims but the policy was built for {self.config.action_dim}."
            )
        horizon = self.config.output_horizon
        if target.shape[1] != horizon:
            raise ValueError(
                f"Expected action labels of {horizon} steps (round_targets={self.config.round_targets!r}), "
                f"got {target.shape[1]}: the dataset must load `action_delta_indices` (LeRobot does this "
                "from the config)."
            )
        chunks, _ = self.model(self._encode(batch), self._state_history(batch))
        valid = torch.ones(target.shape[:2], dtype=target.dtype, device=target.device)
        if ACTION_PAD_KEY in batch:
            valid = (~batch[ACTION_PAD_KEY].bool()).to(target.dtype)
        size = self.config.chunk_size
        consecutive = self.config.round_targets == "consecutive"
        loss = target.new_zeros(()) if reduction == "mean" else target.new_zeros(target.shape[0])
        info: dict[str, float] = {}
        for round_index, (weight, chunk) in enumerate(
            zip(self.config.round_loss_weights, chunks, strict=True)
        ):
            steps = slice(round_index * size, (round_index + 1) * size) if consecutive else slice(0, size)
            round_target, round_valid = target[:, steps], valid[:, steps]
            errors = ((chunk - round_target).abs() * round_valid.unsqueeze(-1)).sum(dim=(1, 2))
            counts = round_valid.sum(dim=1) * target.shape[-1]
            round_loss = errors.sum() / counts.sum().clamp_min(1.0)
            info[f"l1_round{round_index}"] = round_loss.item()
            if reduction == "mean":
                loss = loss + weight * round_loss
            else:
                loss = loss + weight * errors / counts.clamp_min(1.0)
        return loss, info

    # ---- inference --------------------------------------------------------------------------

    def reset(self) -> None:
        """Clear the state history and the action queue (call at every episode start)."""
        self._queues: dict[str, deque[Tensor]] = {
            OBS_STATE: deque(maxlen=self.config.state_history),
            ACTION: deque(maxlen=self.config.n_action_steps),
        }
        self._ensembler = (
            ACTTemporalEnsembler(self.config.temporal_ensemble_coeff, self.config.output_horizon)
            if self.config.temporal_ensemble_coeff is not None
            else None
        )
        self._episode_step = 0
        for hook in getattr(self, "_dynamics_hooks", ()):
            hook.start_episode()

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any]) -> Tensor:
        """Predict the output actions ``[B, output_horizon, action_dim]`` (normalised).

        The final round's chunk, or with ``round_targets="consecutive"`` all rounds' chunks in order.
        """
        self.eval()
        chunks, dynamics = self.model(
            self._encode(batch), self._state_history(batch), record_dynamics=self.record_dynamics
        )
        if self.record_dynamics:
            self.last_dynamics = dynamics
        if self.config.round_targets == "consecutive":
            return torch.cat(chunks, dim=1)
        return chunks[-1]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any]) -> Tensor:
        """Next action ``[B, action_dim]`` (normalised).

        The state history is kept here (LeRobot's ``populate_queues``): each call appends the current
        state, and an episode's first call fills the history with copies of its first state. Without
        temporal ensembling the policy re-plans every ``n_action_steps`` steps; with it, it predicts
        every step and executes the exponentially weighted mean of all predictions made for this
        step (ACT's temporal ensembling, oldest prediction weighted most for a positive coefficient).
        """
        self.eval()
        state = batch.get(OBS_STATE)
        if state is None:
            raise KeyError(_missing_state_message(batch))
        if state.ndim == 3:  # Already a history (e.g. replayed from a dataset): keep the last state.
            state = state[:, -1]
        populate_queues(self._queues, {OBS_STATE: state})
        if self._ensembler is not None:
            action = self._ensembler.update(self._predict_from_history(batch))
        else:
            if not self._queues[ACTION]:
                chunk = self._predict_from_history(batch)
                self._queues[ACTION].extend(chunk[:, : self.config.n_action_steps].transpose(0, 1))
            action = self._queues[ACTION].popleft()
        self._episode_step += 1
        return action

    def _predict_from_history(self, batch: dict[str, Any]) -> Tensor:
        history = dict(batch)
        history[OBS_STATE] = torch.stack(list(self._queues[OBS_STATE]), dim=1)
        chunk = self.predict_action_chunk(history)
        for hook in self._dynamics_hooks:
            hook.add(self._episode_step, self.last_dynamics[-1])
        return chunk

    # ---- inputs -----------------------------------------------------------------------------

    def _encode(self, batch: dict[str, Any]) -> Tensor:
        images = []
        for key in self.config.camera_keys:
            if key not in batch:
                raise KeyError(
                    f"Camera {key!r} is missing from the batch (it has {sorted(k for k in batch if 'image' in k)}). "
                    "The policy was trained with cameras "
                    f"{self.config.camera_keys}; map yours with --rename_map."
                )
            image = batch[key]
            if image.ndim == 5:  # [B, T, C, H, W] when every observation key got the state history.
                image = image[:, -1]
            images.append(image)
        tasks = batch.get("task")
        if tasks is None:
            raise KeyError(
                "The batch has no 'task' (language instruction); LeRobot's datasets and envs add it."
            )
        if isinstance(tasks, str):
            tasks = [tasks]
        return self.model.encode(images, list(tasks))

    def _state_history(self, batch: dict[str, Any]) -> Tensor:
        if OBS_STATE not in batch:
            raise KeyError(_missing_state_message(batch))
        states = batch[OBS_STATE]
        if states.shape[-1] != self.config.state_dim:
            raise ValueError(
                f"{OBS_STATE} has {states.shape[-1]} dims but the policy was built for {self.config.state_dim} "
                "(the state feature of its training data; LeRobot's LIBERO state is 8-d: eef position 3, "
                "axis-angle 3, gripper 2)."
            )
        if states.ndim == 2:
            states = states.unsqueeze(1)
        history = self.config.state_history
        if states.shape[1] < history:  # Pad with the oldest state, as at an episode start.
            pad = states[:, :1].expand(-1, history - states.shape[1], -1)
            states = torch.cat([pad, states], dim=1)
        return states[:, -history:].float()


def _missing_state_message(batch: dict[str, Any]) -> str:
    return (
        f"The batch has no {OBS_STATE!r} (it has {sorted(batch)}). DS-VLA reads the robot state: a "
        "LeRobot dataset or env must provide it under that key (LeRobot's LIBERO env processor builds it "
        "from the end-effector pose and gripper); map a differently named state with --rename_map."
    )


def _check_checkpoint_location(pretrained_name_or_path: str | Path) -> None:
    """Fail with a clear message for a local path that holds no checkpoint (Hub ids pass)."""
    text = str(pretrained_name_or_path)
    path = Path(text)
    looks_local = path.is_absolute() or text.startswith(".") or text.count("/") != 1 or path.exists()
    if not looks_local:
        return
    if not path.is_dir():
        raise FileNotFoundError(
            f"No DS-VLA checkpoint at {text!r}: the folder does not exist. Pass a checkpoint folder (e.g. "
            "outputs/train/<run>/checkpoints/last/pretrained_model) or a Hub id 'namespace/name'."
        )
    missing = [name for name in ("config.json", "model.safetensors") if not (path / name).is_file()]
    if missing:
        raise FileNotFoundError(
            f"{text!r} is not a policy checkpoint: it lacks {', '.join(missing)}. LeRobot writes them under "
            "<output_dir>/checkpoints/<step>/pretrained_model."
        )
    # A truncated copy: name the file, rather than safetensors' bare "incomplete metadata".
    check_safetensors(path / "model.safetensors")


def _bundled_vlm_dir(pretrained_name_or_path: str | Path, **hub: Any) -> Path | None:
    """The ``vlm/`` folder of a local or Hub checkpoint, if it has one."""
    path = Path(pretrained_name_or_path)
    if path.is_dir():
        bundled = path / BUNDLED_VLM_DIR
        return bundled if (bundled / "config.json").is_file() else None
    if os.path.exists(str(pretrained_name_or_path)):
        return None
    from huggingface_hub import snapshot_download

    try:
        root = snapshot_download(
            repo_id=str(pretrained_name_or_path),
            allow_patterns=[f"{BUNDLED_VLM_DIR}/*"],
            revision=hub.get("revision"),
            cache_dir=hub.get("cache_dir"),
            local_files_only=hub.get("local_files_only", False),
            token=hub.get("token"),
        )
    except Exception:  # noqa: BLE001 - an older checkpoint without vlm/ falls back to the VLM id.
        return None
    bundled = Path(root) / BUNDLED_VLM_DIR
    return bundled if (bundled / "config.json").is_file() else None
