"""What trains and how: the trainable-parameter filter and optax AdamW with warm-up, cosine decay and clipping.

LoRA factors (mvlad_jax.models.lora.LoRAParam) train when LoRA is enabled; TrainConfig.trainable adds groups
(action_rows, projector, camera_embed, vision, backbone, ego_encoder; see groups_filter). Everything else
is frozen: neither differentiated nor held in the optimiser state. The train state holds every trainable parameter
as a float32 master copy (mvlad_jax.train.state.to_master), so AdamW's moments, kept in the parameter dtype, are
float32 as well, whatever the model's param_dtype.
"""

from __future__ import annotations

from typing import Sequence

import optax
from flax import nnx

from mvlad_jax.config import Config, LoRAConfig, TrainConfig
from mvlad_jax.errors import ConfigError
from mvlad_jax.models.lora import LoRAParam

# What TrainConfig.trainable may name, besides LoRA (always trainable when enabled).
TRAINABLE_GROUPS = ("action_rows", "backbone", "vision", "projector", "camera_embed", "ego_encoder")


def trainable_filter(config: Config) -> nnx.filterlib.Filter:
  """The parameters the optimiser updates: LoRA (when enabled) plus the groups named by train.trainable."""
  return groups_filter(config.train.trainable, config.lora)


def groups_filter(trainable: Sequence[str], lora: LoRAConfig | None = None) -> nnx.filterlib.Filter:
  """The nnx filter of the parameters the optimiser updates.

  LoRA factors train whenever ``lora.enabled``. ``trainable`` (TrainConfig.trainable) adds groups:
    action_rows   the extra vocabulary rows (``extra_embed``, ``extra_head``);
    backbone      every parameter outside the ``vision`` and ``ego_encoder`` subtrees (the whole LLaDA, extra rows
                  included);
    ego_encoder   the numeric ego-state encoder (models/ego_encoder.py, data.ego_state="embed");
    vision        the vision subtree except its projector and camera embedding;
    projector     anything under a ``projector`` path; camera_embed: the ``camera_embed`` parameter.
  """
  unknown = [g for g in trainable if g not in TRAINABLE_GROUPS]
  if unknown:
    raise ConfigError(f"train.trainable: unknown group(s) {unknown} (known: {', '.join(TRAINABLE_GROUPS)})")
  vision = nnx.PathContains("vision")
  head_parts = nnx.Any(nnx.PathContains("projector"), nnx.PathContains("camera_embed"))
  groups = {
      "action_rows": nnx.Any(nnx.PathContains("extra_embed"), nnx.PathContains("extra_head")),
      "backbone": nnx.Not(nnx.Any(vision, nnx.PathContains("ego_encoder"))),
      "vision": nnx.All(vision, nnx.Not(head_parts)),
      "projector": nnx.PathContains("projector"),
      "camera_embed": nnx.PathContains("camera_embed"),
      "ego_encoder": nnx.PathContains("ego_encoder"),
  }
  selected = [groups[g] for g in trainable]
  if lora is None or lora.enabled:
    selected.append(nnx.OfType(LoRAParam))
  if not selected:
    return nnx.Nothing
  return nnx.All(nnx.Param, nnx.Any(*selected))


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
