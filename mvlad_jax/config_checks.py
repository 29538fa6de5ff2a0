"""Range and choice checks of a loaded config: a value that cannot work is a ConfigError naming its key at load time,
not a traceback from deep inside training (``train.global_batch_size=-4`` -> "config key 'train.global_batch_size'
must be >= 1, got -4").

Only what is certainly wrong is refused (a non-positive size, a probability outside [0, 1], an unknown choice);
relations between keys (divisibility by the mesh, token budgets) are checked where they are used.
"""

from __future__ import annotations

import math
from typing import Any

from mvlad_jax.errors import ConfigError

POSITIVE = (1, None)  # an int >= 1
NON_NEGATIVE = (0, None)
DTYPES = ("float32", "bfloat16", "float16")
REMATS = ("none", "full", "dots_saveable", "dots_with_no_batch_dims_saveable")

# dotted key -> (low, high) inclusive (None = unbounded), for ints and floats.
RANGES: dict[str, tuple[float | None, float | None]] = {
    **{f"model.{k}": POSITIVE for k in ("vocab_size", "d_model", "num_layers", "num_heads", "num_kv_heads",
                                        "mlp_hidden_size", "max_sequence_length")},
    "model.extra_vocab_size": NON_NEGATIVE, "model.attention_query_chunk": NON_NEGATIVE,
    "model.rope_theta": (1e-12, None), "model.rms_norm_eps": (0.0, None),
    **{f"model.{k}": NON_NEGATIVE for k in ("mask_token_id", "eos_token_id", "bos_token_id")},
    "lora.rank": POSITIVE, "lora.alpha": (0.0, None),
    **{f"vision.{k}": POSITIVE for k in ("image_size", "patch_size", "num_channels", "hidden_size",
                                         "intermediate_size", "num_layers", "num_heads", "pool",
                                         "projector_hidden_size")},
    "vision.feature_layer": (-1, None), "vision.layer_norm_eps": (0.0, None),
    "action.num_codes": POSITIVE, "action.num_waypoints": POSITIVE, "action.embed_dim": NON_NEGATIVE,
    "action.embed_steps": NON_NEGATIVE, "action.embed_batch_size": POSITIVE, "action.embed_lr": (0.0, None),
    "action.soft_topk_start": POSITIVE, "action.soft_topk_end": POSITIVE, "action.soft_tau": (1e-12, None),
    "action.contrastive_tau": (1e-12, None),
    "data.past_steps": NON_NEGATIVE, "data.future_steps": POSITIVE, "data.max_instruction_tokens": POSITIVE,
    "data.max_reasoning_tokens": NON_NEGATIVE, "data.image_size": POSITIVE, "data.num_workers": NON_NEGATIVE,
    "data.prefetch": NON_NEGATIVE, "data.max_boxes": NON_NEGATIVE, "data.max_qa_per_keyframe": NON_NEGATIVE,
    "data.synth_scenes": POSITIVE,
    "train.stage": (1, 2), "train.steps": NON_NEGATIVE, "train.epochs": NON_NEGATIVE,
    "train.global_batch_size": POSITIVE, "train.grad_accum_steps": POSITIVE, "train.learning_rate": (0.0, None),
    "train.warmup_steps": NON_NEGATIVE, "train.end_learning_rate_ratio": (0.0, None),
    "train.weight_decay": (0.0, None), "train.grad_clip_norm": (0.0, None), "train.adam_b1": (0.0, 1.0),
    "train.adam_b2": (0.0, 1.0), "train.mask_eps": (0.0, 1.0), "train.checkpoint_every": POSITIVE,
    "train.keep_checkpoints": POSITIVE, "train.log_every": POSITIVE,
    "decode.steps": POSITIVE, "decode.action_steps": NON_NEGATIVE, "decode.block_length": POSITIVE,
    "decode.threshold": (0.0, 1.0), "decode.temperature": (0.0, None), "decode.batch_size": POSITIVE,
}

CHOICES: dict[str, tuple[str, ...]] = {
    "model.param_dtype": DTYPES, "model.compute_dtype": DTYPES, "model.remat": REMATS,
    "model.attention": ("xla", "cudnn", "splash"), "lora.dtype": DTYPES,
    "vision.param_dtype": DTYPES, "vision.compute_dtype": DTYPES, "vision.remat": REMATS,
    "action.mode": ("waypoint", "displacement"),
    "decode.policy": ("action_priority", "global_confidence", "semi_ar"), "decode.schedule": ("fixed", "threshold"),
}


def _get(config: Any, dotted: str) -> Any:
  value = config
  for part in dotted.split("."):
    value = getattr(value, part)
  return value


def check_config(config: Any, where: str = "config") -> None:
  """Raises ConfigError for the first value out of its range or choices (``where`` names the config file)."""
  for key, (low, high) in RANGES.items():
    value = _get(config, key)
    if isinstance(value, float) and not math.isfinite(value):
      raise ConfigError(f"{where}: config key {key!r} must be finite, got {value}")
    if low is not None and value < low:
      bound = f">= {low}" if high is None else f"in [{low}, {high}]"
      raise ConfigError(f"{where}: config key {key!r} must be {bound}, got {value}")
    if high is not None and value > high:
      raise ConfigError(f"{where}: config key {key!r} must be in [{low}, {high}], got {value}")
  for key, allowed in CHOICES.items():
    value = _get(config, key)
    if value not in allowed:
      raise ConfigError(f"{where}: config key {key!r} must be one of {', '.join(allowed)}, got {value!r}")
