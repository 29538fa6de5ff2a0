"""What trains and how: the trainable-parameter filter and optax AdamW with warm-up, cosine decay and clipping.

LoRA factors (mvlad_jax.models.lora.LoRAParam) train when LoRA is enabled; TrainConfig.trainable adds groups
(action_rows, projector, camera_embed, vision, backbone, ego_encoder; see groups_filter). Everything else
is frozen: neither differentiated nor held in the optimiser state. The train state holds every trainable parameter
as a float32 master copy (mvlad_jax.train.state.to_master), so AdamW's moments, kept in the parameter dtype, are
float32 as well, whatever the model's param_dtype.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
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
  if config.ema_decay > 0:
    parts.append(params_ema(config.ema_decay))
  return optax.chain(*parts)


class ParamsEmaState(NamedTuple):
  """The moving average of the trainable parameters (the params' tree, float32) and the number of updates."""
  count: jax.Array
  ema: Any


def params_ema(decay: float) -> optax.GradientTransformation:
  """Polyak averaging as the chain's last link (beyond the paper; train.ema_decay): passes the updates through and
  keeps ema <- d ema + (1 - d) (params + updates) with d = min(decay, (1 + n) / (10 + n)) after n updates, so the
  average forgets the initial weights early. It lives in the optimiser state: sharded like the parameters, saved
  and resumed with them; evaluation, export and a stage started from this run read it (inference_params)."""

  def init(params):
    return ParamsEmaState(count=jnp.zeros((), jnp.int32), ema=jax.tree.map(jnp.asarray, params))

  def update(updates, state, params=None):
    if params is None:
      raise ValueError("params_ema needs the parameters (optax update(updates, state, params))")
    d = jnp.minimum(decay, (1.0 + state.count) / (10.0 + state.count))
    ema = jax.tree.map(lambda e, p, u: d * e + (1 - d) * (p + u).astype(e.dtype), state.ema, params, updates)
    return updates, ParamsEmaState(count=state.count + 1, ema=ema)

  return optax.GradientTransformation(init, update)


def inference_params(state) -> Any:
  """The trainable parameters to evaluate, export or start the next stage from: the moving average when the run kept
  one (train.ema_decay > 0), else the parameters themselves."""
  found = [s for s in jax.tree.leaves(state.opt_state, is_leaf=lambda x: isinstance(x, ParamsEmaState))
           if isinstance(s, ParamsEmaState)]
  return found[0].ema if found else state.params
