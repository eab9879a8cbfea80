"""Several processes: ``accelerate launch --multi_gpu --num_processes 2 lerobot-train`` on the CPU with
the tiny preset, and the FSDP config of the 3B full fine-tune."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from lerobot_dsvla.policies.dsvla.modeling_dsvla import DSVLAPolicy
from lerobot_dsvla.tools.tiny_backbone import qwen2_5_vl_3b_config, write_tiny_backbone
from tests.helpers import TASK, write_libero_like_dataset

REPO = Path(__file__).resolve().parents[1]
FSDP_CONFIG = REPO / "configs" / "accelerate" / "fsdp_qwen2_5_vl_3b.yaml"
BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_libero_like_dataset(tmp_path_factory.mktemp("data") / "libero_like", n_episodes=2, length=20)


@pytest.fixture(scope="module")
def backbone(tmp_path_factory):
    return write_tiny_backbone(tmp_path_factory.mktemp("vlm"))


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def two_process_train(dataset: Path, backbone: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    """Two gloo processes on the CPU: ``--multi_gpu`` makes accelerate start them with torchrun, and the
    preset's ``device=cpu`` makes lerobot-train's Accelerator run them as MULTI_CPU. (``--cpu`` alone
    starts a single process whatever ``--num_processes`` says.)"""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    command = [
        str(BIN / "accelerate"), "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
        "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", str(free_port()),
        str(BIN / "lerobot-train"),
        f"--config_path={REPO / 'configs/policy/dsvla_tiny_cpu.json'}",
        f"--policy.vlm_model_name={backbone}", "--policy.head_hidden_size=32",
        "--dataset.repo_id=local/libero_like", f"--dataset.root={dataset}",
        "--steps=2", "--batch_size=2", "--save_freq=2", "--log_freq=1",
        f"--output_dir={out}", "--wandb.enable=false", *extra,
    ]  # fmt: skip
    # Its own process group, so that a timeout (or an interrupted test) takes the torchrun workers
    # down too instead of leaving them waiting on their peer.
    process = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        stdin=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        stdout, stderr = process.communicate(timeout=900)
    finally:
        if process.poll() is None or _group_alive(process.pid):
            _kill_group(process.pid)
    return subprocess.CompletedProcess(command, process.returncode, stdout, stderr)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _kill_group(pgid: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pgid, signal.SIGKILL)


def check_run(result: subprocess.CompletedProcess, out: Path) -> DSVLAPolicy:
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-4000:]
    assert "Expected to have finished reduction" not in log  # DDP's unused-parameter error
    # LeRobot builds DDP with find_unused_parameters=True; DDP says so when every trainable parameter
    # got a gradient (nothing unused: no optimizer state is wasted on parts the policy never uses).
    assert "did not find any unused parameters" in log
    assert log.count("Checkpoint policy after step 2") == 1  # written by the main process only
    steps = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert steps == ["000002", "last"], steps
    from lerobot.common.train_utils import load_training_num_processes

    assert load_training_num_processes(out / "checkpoints" / "last") == 2  # the world size that trained
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    policy = DSVLAPolicy.from_pretrained(checkpoint)
    from lerobot.policies.factory import make_pre_post_processors

    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    obs = {
        "observation.images.image": torch.rand(3, 64, 64),
        "observation.images.image2": torch.rand(3, 64, 64),
        "observation.state": torch.zeros(8),
        "task": TASK,
    }
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 7) and torch.isfinite(action).all()
    return policy


def test_two_processes_train_and_checkpoint_once(dataset, backbone, tmp_path):
    out = tmp_path / "train"
    result = two_process_train(dataset, backbone, out)
    check_run(result, out)


@pytest.mark.slow
@pytest.mark.parametrize(
    "extra",
    [
        ["--policy.use_inhibitory_gate=false"],
        ["--policy.head_type=lif"],
        ["--policy.head_type=mlp"],
        ["--policy.freeze_vlm=true"],
        ["--policy.freeze_vision_tower=true"],
    ],
    ids=["ungated", "lif", "mlp", "freeze_vlm", "freeze_vision_tower"],
)
def test_two_processes_matrix(dataset, backbone, tmp_path, extra):
    out = tmp_path / "train"
    policy = check_run(two_process_train(dataset, backbone, out, *extra), out)
    if "--policy.freeze_vlm=true" in extra:
        assert not any(p.requires_grad for p in policy.model.vlm.parameters())


def test_fsdp_config_parses_and_wraps_the_real_layer_classes():
    from accelerate.commands.config.config_args import load_config_from_file
    from accelerate.utils import DistributedType
    from accelerate.utils.dataclasses import get_module_class_from_name
    from transformers import Qwen2_5_VLForConditionalGeneration
    from transformers.models.qwen2_5_vl import modeling_qwen2_5_vl

    config = load_config_from_file(str(FSDP_CONFIG))
    assert config.distributed_type == DistributedType.FSDP
    assert config.mixed_precision == "bf16" and config.num_processes == 8
    raw = yaml.safe_load(FSDP_CONFIG.read_text())["fsdp_config"]
    assert raw["fsdp_auto_wrap_policy"] == "TRANSFORMER_BASED_WRAP"
    assert raw["fsdp_use_orig_params"] is True  # two lr groups and frozen parts in one unit
    names = [n.strip() for n in raw["fsdp_transformer_layer_cls_to_wrap"].split(",")]
    with torch.device("meta"):  # the stand-in's exact architecture, no memory
        model = Qwen2_5_VLForConditionalGeneration(qwen2_5_vl_3b_config())
    counts = {}
    for name in names:
        cls = getattr(modeling_qwen2_5_vl, name)  # exists in transformers' Qwen2.5-VL module
        assert get_module_class_from_name(model, name) is cls  # what accelerate's wrap policy resolves
        counts[name] = sum(isinstance(m, cls) for m in model.modules())
    assert counts == {"Qwen2_5_VLDecoderLayer": 36, "Qwen2_5_VLVisionBlock": 32}
