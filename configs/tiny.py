"""A tiny MVLAD that trains on the CPU in minutes: used by the tests and by `make demo`.

Backbone and vision tower are random-init and small; the data is the synthetic nuScenes-format world, synthesised
into the cache folder (data.synth_cache_dir, default $MVLAD_CACHE or ~/.cache/mvlad_jax) when missing.
Variants: `configs/tiny.py` (or `:stage1`) is stage 1; `configs/tiny.py:stage2` the joint stage.
"""

import dataclasses

from mvlad_jax import config as C
from mvlad_jax.errors import ConfigError


def get_config(arg: str = "") -> C.Config:
  if arg not in ("", "stage1", "stage2"):
    raise ConfigError(f"configs/tiny.py: unknown variant {arg!r} (stage1, stage2)")
  config = C.Config(
      name="tiny",
      model=C.LLaDAConfig(
          vocab_size=512, d_model=64, num_layers=2, num_heads=4, num_kv_heads=4, mlp_hidden_size=192,
          rope_theta=10000.0, max_sequence_length=1024, extra_vocab_size=64,
          # Special token ids of the in-process tokenizer (mvlad_jax.data.tokenizer.SPECIAL_TOKENS).
          mask_token_id=3, eos_token_id=1, bos_token_id=0,
          param_dtype="float32", compute_dtype="float32", remat="none"),
      lora=C.LoRAConfig(enabled=True, rank=8, alpha=16.0),
      vision=C.VisionConfig(
          image_size=64, patch_size=8, hidden_size=64, intermediate_size=128, num_layers=2, num_heads=4,
          feature_layer=-1, pool=2, projector_hidden_size=64, param_dtype="float32", compute_dtype="float32",
          remat="none"),
      action=C.ActionConfig(num_codes=64, embed_steps=300, embed_batch_size=256),
      data=C.DataConfig(
          version="v1.0-synth", max_instruction_tokens=136, max_reasoning_tokens=40, image_size=64,
          synth_if_missing=True, synth_scenes=40),
      mesh=C.MeshConfig(shape=(-1, 1, 1)),
      train=C.TrainConfig(
          stage=1, steps=300, global_batch_size=16, learning_rate=3e-3, warmup_steps=20, checkpoint_every=100,
          trainable=("action_rows", "projector", "camera_embed", "vision", "backbone"), log_every=10),
      decode=C.DecodeConfig(steps=8, batch_size=16),
  )
  if arg == "stage2":  # joint actions + reasoning
    config = dataclasses.replace(config, name="tiny_stage2", train=dataclasses.replace(config.train, stage=2))
  return config
