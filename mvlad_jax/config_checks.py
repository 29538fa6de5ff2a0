"""What a config value may be, checked once when a config is loaded: its type (overrides and JSON parsed by the
field's type hint), its range and its choices (the field's ``Literal``). A value that cannot work is a one-line
ConfigError naming its key at load time, not a traceback from deep inside training or decoding
(``train.global_batch_size=-4`` -> "config key 'train.global_batch_size' must be >= 1, got -4").

Only what is certainly wrong is refused (a non-positive size, a probability outside [0, 1], an unknown choice, a
URL where a local path goes); relations between keys (divisibility by the mesh, token budgets) are checked where they
are used, but for the few in ``check_values``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from typing import Any, Literal

from mvlad_jax.errors import ConfigError
from mvlad_jax.fileio import require_local

POSITIVE = (1, None)  # an int >= 1
NON_NEGATIVE = (0, None)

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
    "data.synth_scenes": POSITIVE, "data.ego_history_dropout": (0.0, 1.0),
    "data.route_perturbation": (0.0, 1.0), "data.route_perturbation_m": (0.0, None),
    "data.route_perturbation_deg": (0.0, 45.0), "data.oversample_hard": NON_NEGATIVE,
    "train.stage": (1, 2), "train.steps": NON_NEGATIVE, "train.epochs": NON_NEGATIVE,
    "train.global_batch_size": POSITIVE, "train.grad_accum_steps": POSITIVE, "train.learning_rate": (0.0, None),
    "train.warmup_steps": NON_NEGATIVE, "train.end_learning_rate_ratio": (0.0, None),
    "train.vision_warmup_steps": NON_NEGATIVE, "train.weight_decay": (0.0, None),
    "train.ema_decay": (0.0, 0.9999), "train.grad_clip_norm": (0.0, None), "train.adam_b1": (0.0, 1.0),
    "train.adam_b2": (0.0, 1.0), "train.mask_eps": (0.0, 1.0), "train.checkpoint_every": POSITIVE,
    "train.keep_checkpoints": POSITIVE, "train.log_every": POSITIVE, "train.action_soft_tau": (0.0, None),
    "decode.steps": POSITIVE, "decode.action_steps": (-1, None), "decode.block_length": POSITIVE,
    "decode.threshold": (0.0, 1.0), "decode.temperature": (0.0, None), "decode.batch_size": POSITIVE,
}


def leaf_fields(obj: Any, prefix: str = ""):
  """(dotted key, value, type hint) of every field of a config that is not a section, depth first."""
  hints = typing.get_type_hints(type(obj))
  for field in dataclasses.fields(obj):
    value = getattr(obj, field.name)
    if dataclasses.is_dataclass(value):
      yield from leaf_fields(value, f"{prefix}{field.name}.")
    else:
      yield prefix + field.name, value, hints[field.name]


def differences(old: Any, new: Any, limit: int = 6) -> str:
  """'key (old -> new), ...' for the leaf fields that differ between two configs of one class ('' when none)."""
  before = {key: value for key, value, _ in leaf_fields(old)}
  changed = [f"{key} ({before[key]!r} -> {value!r})" for key, value, _ in leaf_fields(new) if before.get(key) != value]
  return ", ".join(changed[:limit]) + (f" and {len(changed) - limit} more" if len(changed) > limit else "")


def check_config(config: Any, where: str = "config", section: str = "") -> None:
  """Raises ConfigError for the first value out of its range, then for the first outside its choices (every
  ``Literal`` field: ``decode.policy``, ``train.trainable``, ...); ``where`` names the config file. ``section``: the
  dotted prefix ("decode.") when ``config`` is one section of a Config, not the whole."""
  fields = {key: (value, hint) for key, value, hint in leaf_fields(config, section)}
  for key, (low, high) in ((key, bounds) for key, bounds in RANGES.items() if key.startswith(section)):
    value = fields[key][0]
    if isinstance(value, float) and not math.isfinite(value):
      raise ConfigError(f"{where}: config key {key!r} must be finite, got {value}")
    if (low is not None and value < low) or (high is not None and value > high):
      bound = f">= {low}" if high is None else f"in [{low}, {high}]"
      raise ConfigError(f"{where}: config key {key!r} must be {bound}, got {value}")
  for key, (value, hint) in fields.items():
    check_choice(value, hint, key, where)


def choices(hint: Any) -> tuple | None:
  """The allowed values of a ``Literal`` hint or of the items of ``tuple[Literal, ...]``; None for other hints."""
  if typing.get_origin(hint) is Literal:
    return typing.get_args(hint)
  if typing.get_origin(hint) is tuple:
    args = typing.get_args(hint)
    if len(args) == 2 and args[1] is Ellipsis and typing.get_origin(args[0]) is Literal:
      return typing.get_args(args[0])
  return None


def check_choice(value: Any, hint: Any, key: str, where: str = "") -> None:
  """ConfigError unless ``value`` (or each item of a tuple) is one of the hint's choices; no-op for other hints."""
  allowed = choices(hint)
  if allowed is None:
    return
  prefix = f"{where}: " if where else ""
  if typing.get_origin(hint) is tuple:
    bad = [v for v in value if v not in allowed]
    if bad:
      raise ConfigError(f"{prefix}config key {key!r} holds {', '.join(map(repr, bad))}; each item must be one of "
                        f"{', '.join(allowed)}")
  elif value not in allowed:
    raise ConfigError(f"{prefix}config key {key!r} must be one of {', '.join(allowed)}, got {value!r}")


def check_values(config: Any) -> None:
  """The cross-field checks a config file must pass at load time (ConfigError naming the field)."""
  if config.model.extra_vocab_size > config.action.num_codes:
    raise ConfigError(f"model.extra_vocab_size {config.model.extra_vocab_size} exceeds action.num_codes "
                      f"{config.action.num_codes}: the rows past the codebook have no code (the decoder could choose "
                      "one, and dequantize would clip it silently); set them equal")
  data = config.data
  if data.ego_state == "embed" and not 1 <= data.ego_slots < data.max_instruction_tokens:
    raise ConfigError(f"data.ego_slots must be in [1, data.max_instruction_tokens), got {data.ego_slots}")
  if data.route_input and data.ego_state != "embed":
    raise ConfigError(f"data.route_input needs data.ego_state 'embed' (the route enters as numbers), got "
                      f"{data.ego_state!r}")
  if data.route_perturbation and not data.route_input:
    raise ConfigError("data.route_perturbation needs data.route_input (it moves the car off the route it reads)")


def check_local_paths(config: Any) -> None:
  """Every path field (``*_dir``, ``*_path``, ``*_root``, ``*checkpoint``) must be a local or mounted path, not a URL."""
  for key, value, _ in leaf_fields(config):
    if key.endswith(("_dir", "_path", "_root", "checkpoint")):
      require_local(value, key)


# ----------------------------------------------------------------------------------------------------------------------
# Parsing a value by its field's type: a command-line string (coerce) or a JSON value (from_json_value)


def coerce(raw: Any, hint: Any, key: str) -> Any:
  """``raw`` (a command-line string, or an already typed value) as the type ``hint`` of config key ``key``."""
  if not isinstance(raw, str):
    if matches(raw, hint):
      return raw
    raise ConfigError(f"config key {key!r} expects {type_name(hint)}, got {type(raw).__name__} {raw!r}")
  text = raw.strip()
  origin = typing.get_origin(hint)
  if origin in (typing.Union, types.UnionType):
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if text.lower() in ("none", "null"):
      return None
    return coerce(text, args[0], key)
  if origin is Literal:
    check_choice(text, hint, key)
    return text
  if hint is bool:
    if text.lower() in ("true", "1", "yes"):
      return True
    if text.lower() in ("false", "0", "no"):
      return False
    raise ConfigError(f"config key {key!r} expects a bool, got {raw!r}")
  if hint in (int, float):
    try:
      return hint(text)
    except ValueError:
      raise ConfigError(f"config key {key!r} expects {'an int' if hint is int else 'a float'}, got {raw!r}") from None
  if hint is str:
    return text
  if origin is tuple:
    if text.startswith("["):
      try:
        return from_json_value(json.loads(text), hint, key)
      except json.JSONDecodeError as e:
        raise ConfigError(f"config key {key!r}: malformed JSON list {raw!r} ({e})") from None
    items = [v.strip() for v in text.strip("()").split(",") if v.strip()]
    return parse_tuple(items, hint, key, coerce, "config key {key!r} expects {n} comma-separated values, got {m}")
  raise ConfigError(f"config key {key!r} has type {type_name(hint)}, which cannot be set from the command line")


def parse_tuple(items: list, hint: Any, key: str, parse, mismatch: str) -> tuple:
  """``items`` as ``hint`` (``tuple[X, ...]`` or a fixed-length tuple), each parsed by ``parse(item, hint, key)``;
  ``mismatch`` formats the error for a wrong count (``{key}``, ``{n}`` expected, ``{m}`` given)."""
  args = typing.get_args(hint)
  if len(args) == 2 and args[1] is Ellipsis:
    return tuple(parse(v, args[0], key) for v in items)
  if len(items) != len(args):
    raise ConfigError(mismatch.format(key=key, n=len(args), m=len(items)))
  return tuple(parse(v, a, key) for v, a in zip(items, args))


def matches(value: Any, hint: Any) -> bool:
  origin = typing.get_origin(hint)
  if origin in (typing.Union, types.UnionType):
    return any(matches(value, a) for a in typing.get_args(hint))
  if origin is Literal:
    return value in typing.get_args(hint)
  if hint is type(None):
    return value is None
  if hint is float:
    return isinstance(value, (int, float)) and not isinstance(value, bool)
  if hint is int:
    return isinstance(value, int) and not isinstance(value, bool)
  if origin is tuple:
    return isinstance(value, tuple)
  return isinstance(value, hint)


def type_name(hint: Any) -> str:
  if typing.get_origin(hint) is Literal:
    return "one of " + ", ".join(map(str, typing.get_args(hint)))
  return getattr(hint, "__name__", str(hint))


def from_json_value(value: Any, hint: Any, key: str) -> Any:
  origin = typing.get_origin(hint)
  if origin is tuple and isinstance(value, list):
    return parse_tuple(value, hint, key, from_json_value, "{key}: expects {n} values, got {m}")
  if origin in (typing.Union, types.UnionType):
    if value is None:
      return None
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return from_json_value(value, args[0], key)
  if hint is float and isinstance(value, int) and not isinstance(value, bool):
    return float(value)
  if not matches(value, hint):
    raise ConfigError(f"{key}: expects {type_name(hint)}, got {value!r}")
  return value


def with_new_axis_rules(mesh: Any, defaults: Any) -> Any:
  """A stored config.json lists the logical-axis rules of the day it was written. Logical names the code has gained
  since (e.g. "lora_rank", for LoRA factors without an "embed" dim) get today's default rule, after the stored rules
  so that those keep priority; without it an older checkpoint fails to build ("Resource axis: lora_rank ... not
  found in mesh"). A name the stored rules list, even as replicated (None), is left as stored."""
  known = {name for name, _ in mesh.logical_axis_rules}
  extra = tuple(rule for rule in defaults.logical_axis_rules if rule[0] not in known)
  return dataclasses.replace(mesh, logical_axis_rules=tuple(mesh.logical_axis_rules) + extra) if extra else mesh


# Keys removed from the config, with the value that meant "off": a stored config.json written before the removal
# still loads when it holds that value (the key is dropped); any other value cannot be honoured and is an error.
RETIRED = {("DataConfig", "synth_recovery"): 0,  # recovery samples: no gain on issue 17
           ("DataConfig", "ego_dropout"): 0.0, ("TrainConfig", "action_min_mask"): 0.0}  # issue 12: lost, no effect


def is_retired(cls_name: str, key: str, value: Any, where: str) -> bool:
  if (cls_name, key) not in RETIRED:
    return False
  if value != RETIRED[cls_name, key]:
    raise ConfigError(f"{where}: config key {key!r} = {value!r} was removed from mvlad_jax (only "
                      f"{RETIRED[cls_name, key]!r}, its off value, still loads); this run needs an older version")
  return True
