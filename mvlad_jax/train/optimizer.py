"""What trains and how: the trainable-parameter filter and optax AdamW with warm-up, cosine decay and clipping.

LoRA factors (mvlad_jax.models.lora.LoRAParam) train when LoRA is enabled; TrainConfig.trainable adds groups
(action_rows, projector, camera_embed, vision, backbone; see mvlad_jax.models.lora.trainable_filter). Everything else
is frozen: neither differentiated nor held in the optimiser state. The train state holds every trainable parameter
as a float32 master copy (mvlad_jax.train.state.to_master), so AdamW's moments, kept in the parameter dtype, are
float32 as well, whatever the model's param_dtype.
"""

from __future__ import annotations

import optax
from flax import nnx

from mvlad_jax.config import Config, TrainConfig
from mvlad_jax.models import lora


def trainable_filter(config: Config) -> nnx.filterlib.Filter:
  """The parameters the optimiser updates: LoRA (when enabled) plus the groups named by train.trainable."""
  return lora.trainable_filter(config.train.trainable, config.lora)


def learning_rate_schedule(config: TrainConfig, total_steps: int) -> optax.Schedule:
  """Linear warm-up from 0 to learning_rate, then cosine decay to learning_rate * end_learning_rate_ratio."""
  warmup = min(config.warmup_steps, max(total_steps - 1, 0))
  return optax.warmup_cosine_decay_schedule(
      init_value=0.0, peak_value=config.learning_rate, warmup_steps=warmup,
      decay_steps=max(total_steps, warmup + 1), end_value=config.learning_rate * config.end_learning_rate_ratio)


def make_optimizer(config: TrainConfig, total_steps: int) -> optax.GradientTransformation:
  """Global-norm clipping then AdamW on the trainable parameters only (fp32 moments of the fp32 masters)."""
  parts = []
  if config.grad_clip_norm > 0:
    parts.append(optax.clip_by_global_norm(config.grad_clip_norm))
  parts.append(optax.adamw(learning_rate_schedule(config, total_steps), b1=config.adam_b1, b2=config.adam_b2,
                           weight_decay=config.weight_decay))
  return optax.chain(*parts)
