#!/usr/bin/env bash
# Train DS-VLA at the paper's dimensions on the public LIBERO datasets (needs Hub access and
# GPUs; NUM_GPUS defaults to all visible ones), then run the paper-protocol benchmark and report.
set -euo pipefail
num_gpus="${NUM_GPUS:-$(python -c 'import torch; print(max(1, torch.cuda.device_count()))')}"
out="${OUT:-outputs/dsvla_libero}"
# Full fine-tune sharded with FSDP (fp32 master weights, bf16 compute; see the README's Precision).
accelerate launch --config_file configs/accelerate/fsdp_qwen2_5_vl_3b.yaml --num_processes="$num_gpus" \
  "$(which lerobot-train)" \
  --config_path=configs/policy/dsvla_paper.json \
  --dataset.repo_id=HuggingFaceVLA/libero \
  --output_dir="$out/train"
# The ungated ablation: same command with --policy.use_inhibitory_gate=false --output_dir=$out/train_ungated
lerobot-dsvla-benchmark --policy "dsvla=$out/train/checkpoints/last/pretrained_model" \
  --suites libero_spatial,libero_object,libero_goal,libero_10 --levels none,d1,d2,d3 \
  --n-episodes 50 --device cuda --record-dynamics --output-dir "$out/benchmark"
lerobot-dsvla-report "$out/benchmark" --output-dir "$out/report"
