"""The paper's setup on LLaDA-8B: LoRA r=256, bf16, global batch 32, 8 epochs, 4 devices.

Variants: `configs/llada8b.py:stage1` (action-centric warm-up, the default) and `configs/llada8b.py:stage2` (joint VLA
fine-tuning: stage 1's setup with reasoning targets added; start it from the stage-1 workdir's last checkpoint:
`--config.train.init_checkpoint=WORKDIR1`).

Six cameras at 384 px through SigLIP2-so400m (layer 26 features), pooled 2x2 (729 -> 196 tokens a camera), so the
sequence is 6 * 196 vision tokens + instruction + 6 action tokens. Start from a converted LLaDA-V or LLaDA-8B
checkpoint: `mvlad convert hf-to-jax --hf-dir ... --out CKPT`, then `--config.train.init_checkpoint=CKPT`.
"""

import dataclasses

from mvlad_jax import config as C
from mvlad_jax.errors import ConfigError


def fsdp_mesh() -> C.MeshConfig:
  """ZeRO-3 style FSDP over every device: weights, optimiser state and the batch are all split over "fsdp"."""
  remap = {"batch": "fsdp"}
  rules = tuple((name, remap.get(name, axis)) for name, axis in C.MeshConfig().logical_axis_rules)
  return dataclasses.replace(C.MeshConfig(), shape=(1, -1, 1), logical_axis_rules=rules)


def get_config(arg: str = "stage1") -> C.Config:
  if arg not in ("stage1", "stage2"):
    raise ConfigError(f"configs/llada8b.py: unknown variant {arg!r} (stage1, stage2)")
  config = C.Config(
      name="llada8b_stage1",
      model=C.LLaDAConfig(extra_vocab_size=256, remat="full"),
      lora=C.LoRAConfig(enabled=True, rank=256, alpha=256.0),
      # LLaDA-V stores SigLIP2-so400m without its last layer: 26 layers, features = layer 26 before post-LN.
      vision=C.VisionConfig(num_layers=26, feature_layer=26, pool=2),
      action=C.ActionConfig(num_codes=256),
      data=C.DataConfig(version="v1.0-trainval", max_instruction_tokens=160, max_reasoning_tokens=128,
                        image_size=384, num_workers=8),
      mesh=fsdp_mesh(),  # FSDP over the 4 devices, the batch split over them too
      train=C.TrainConfig(stage=1, epochs=8, global_batch_size=32, learning_rate=2e-4, warmup_steps=200,
                          trainable=("action_rows", "projector", "camera_embed"), checkpoint_every=1000),
      decode=C.DecodeConfig(steps=32, batch_size=8),
  )
  if arg == "stage2":
    # The stage-2 mix, explicit: one nuScenes-QA question per drive keyframe (config.py, DataConfig), so about half
    # of each batch plans and explains (Nu-X) and half answers; 8 epochs count over the ~28k drive keyframes.
    data = dataclasses.replace(config.data, use_qa=True, max_qa_per_keyframe=1)
    config = dataclasses.replace(config, name="llada8b_stage2", data=data,
                                 train=dataclasses.replace(config.train, stage=2))
  return config
