"""The mapping table between Hugging Face SigLIP / LLaDA-V vision weights and mvlad_jax.models.vision, as data.

Each row is (our parameter path, HF key suffix, transform). A suffix with ``{layer}`` is a per-layer key; those rows are
stacked on the leading ``layers`` axis on import and split on export. Import and export both read the same rows, and
every transform is an exact permutation of elements, so HF -> ours -> HF is bit-identical.

HF key prefixes (``detect_prefix``): SiglipVisionModel saved by transformers >= 5 has none; older SiglipVisionModel
and SiglipModel files use ``vision_model.``; LLaDA-V uses ``model.vision_tower.vision_tower.vision_model.`` for the
tower and ``model.mm_projector.{0,2}.`` for the mlp2x_gelu projector. Tower paths are relative to the tower module;
projector paths are relative to the MultiCameraEncoder.

Tensors under the prefix that our model does not use (SigLIP's attention-pooling ``head.*``) are listed by
``unused_keys`` so a converter can carry them through unchanged.
"""

from __future__ import annotations

from typing import Callable, Mapping

import numpy as np

from mvlad_jax.config import VisionConfig
from mvlad_jax.errors import CheckpointError

LLADA_V_TOWER_PREFIX = "model.vision_tower.vision_tower.vision_model."
LLADA_V_PROJECTOR_PREFIX = "model.mm_projector."
SIGLIP_PREFIXES = ("vision_model.", "")

# transform name -> (HF array -> ours, ours -> HF). "linear": torch weight [out, in] <-> kernel [in, out];
# "conv": torch conv weight [out, channels, patch, patch] <-> kernel [patch, patch, channels, out].
TRANSFORMS: dict[str, tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], np.ndarray]]] = {
    "identity": (lambda a: a, lambda a: a),
    "linear": (lambda a: a.T, lambda a: a.T),
    "conv": (lambda a: a.transpose(2, 3, 1, 0), lambda a: a.transpose(3, 2, 0, 1)),
}

TOWER_TABLE: tuple[tuple[str, str, str], ...] = (
    ("patch_kernel", "embeddings.patch_embedding.weight", "conv"),
    ("patch_bias", "embeddings.patch_embedding.bias", "identity"),
    ("position_embed", "embeddings.position_embedding.weight", "identity"),
    ("encoder.norm1.scale", "encoder.layers.{layer}.layer_norm1.weight", "identity"),
    ("encoder.norm1.bias", "encoder.layers.{layer}.layer_norm1.bias", "identity"),
    ("encoder.query.kernel", "encoder.layers.{layer}.self_attn.q_proj.weight", "linear"),
    ("encoder.query.bias", "encoder.layers.{layer}.self_attn.q_proj.bias", "identity"),
    ("encoder.key.kernel", "encoder.layers.{layer}.self_attn.k_proj.weight", "linear"),
    ("encoder.key.bias", "encoder.layers.{layer}.self_attn.k_proj.bias", "identity"),
    ("encoder.value.kernel", "encoder.layers.{layer}.self_attn.v_proj.weight", "linear"),
    ("encoder.value.bias", "encoder.layers.{layer}.self_attn.v_proj.bias", "identity"),
    ("encoder.out.kernel", "encoder.layers.{layer}.self_attn.out_proj.weight", "linear"),
    ("encoder.out.bias", "encoder.layers.{layer}.self_attn.out_proj.bias", "identity"),
    ("encoder.norm2.scale", "encoder.layers.{layer}.layer_norm2.weight", "identity"),
    ("encoder.norm2.bias", "encoder.layers.{layer}.layer_norm2.bias", "identity"),
    ("encoder.fc1.kernel", "encoder.layers.{layer}.mlp.fc1.weight", "linear"),
    ("encoder.fc1.bias", "encoder.layers.{layer}.mlp.fc1.bias", "identity"),
    ("encoder.fc2.kernel", "encoder.layers.{layer}.mlp.fc2.weight", "linear"),
    ("encoder.fc2.bias", "encoder.layers.{layer}.mlp.fc2.bias", "identity"),
    ("post_norm.scale", "post_layernorm.weight", "identity"),
    ("post_norm.bias", "post_layernorm.bias", "identity"),
)

PROJECTOR_TABLE: tuple[tuple[str, str, str], ...] = (
    ("projector.fc1.kernel", "0.weight", "linear"),
    ("projector.fc1.bias", "0.bias", "identity"),
    ("projector.fc2.kernel", "2.weight", "linear"),
    ("projector.fc2.bias", "2.bias", "identity"),
)


def detect_prefix(keys) -> str:
  """The key prefix of the vision tower among ``keys`` (LLaDA-V, SiglipModel / old SiglipVisionModel, or none)."""
  keys = set(keys)
  for prefix in (LLADA_V_TOWER_PREFIX, *SIGLIP_PREFIXES):
    if prefix + "embeddings.patch_embedding.weight" in keys:
      return prefix
  raise CheckpointError("no SigLIP vision tower found: no key ending in embeddings.patch_embedding.weight")


def count_layers(keys, prefix: str) -> int:
  """Number of encoder layers present: consecutive ``{prefix}encoder.layers.N.`` indices from 0."""
  keys = set(keys)
  n = 0
  while f"{prefix}encoder.layers.{n}.layer_norm1.weight" in keys:
    n += 1
  return n


def import_rows(tensors: Mapping[str, np.ndarray], rows, prefix: str, num_layers: int,
                where: str = "checkpoint") -> dict[str, np.ndarray]:
  """HF tensors -> {our path: array} for ``rows`` (per-layer rows stacked over ``num_layers``)."""
  out = {}
  for ours, suffix, transform in rows:
    to_ours = TRANSFORMS[transform][0]
    keys = [prefix + suffix.format(layer=i) for i in range(num_layers)] if "{layer}" in suffix else [prefix + suffix]
    missing = [k for k in keys if k not in tensors]
    if missing:
      raise CheckpointError(f"{where}: missing tensor {missing[0]}")
    arrays = [np.ascontiguousarray(to_ours(np.asarray(tensors[k]))) for k in keys]
    out[ours] = np.stack(arrays) if "{layer}" in suffix else arrays[0]
  return out


def export_rows(params: Mapping[str, np.ndarray], rows, prefix: str) -> dict[str, np.ndarray]:
  """{our path: array} -> HF tensors for ``rows`` (the inverse of ``import_rows``)."""
  out = {}
  for ours, suffix, transform in rows:
    if ours not in params:
      raise CheckpointError(f"export: our parameter {ours} is missing")
    to_hf = TRANSFORMS[transform][1]
    value = np.asarray(params[ours])
    if "{layer}" in suffix:
      for i in range(value.shape[0]):
        out[prefix + suffix.format(layer=i)] = np.ascontiguousarray(to_hf(value[i]))
    else:
      out[prefix + suffix] = np.ascontiguousarray(to_hf(value))
  return out


def import_tower(tensors: Mapping[str, np.ndarray], prefix: str, num_layers: int,
                 where: str = "checkpoint") -> dict[str, np.ndarray]:
  return import_rows(tensors, TOWER_TABLE, prefix, num_layers, where)


def export_tower(params: Mapping[str, np.ndarray], prefix: str) -> dict[str, np.ndarray]:
  return export_rows(params, TOWER_TABLE, prefix)


def unused_keys(keys, prefix: str, num_layers: int) -> list[str]:
  """Keys under ``prefix`` that the tower table does not read (e.g. SigLIP's pooling ``head.*``)."""
  used = {prefix + s.format(layer=i) for _, s, _ in TOWER_TABLE for i in range(num_layers)}
  return sorted(k for k in keys if k.startswith(prefix) and k not in used and
                not (prefix == "" and k.startswith(("text_model.", "model.", "lm_head"))))


def vision_config_from_hf(hf_config: Mapping, tensors_shapes: Mapping[str, tuple], prefix: str,
                          base: VisionConfig = VisionConfig()) -> VisionConfig:
  """A VisionConfig for a HF SigLIP config dict (SiglipVisionConfig, or SiglipConfig's ``vision_config``), with the
  shapes found in the weights taking precedence; fields HF does not describe keep ``base``'s values.

  feature_layer becomes -1 (HF last_hidden_state) for SigLIP folders; the caller sets LLaDA-V's choice.
  """
  import dataclasses

  hf = dict(hf_config.get("vision_config") or hf_config)
  act = hf.get("hidden_act", "gelu_pytorch_tanh")
  if act not in ("gelu_pytorch_tanh", "gelu_new", "gelu_fast"):
    raise CheckpointError(f"vision config: hidden_act {act!r} is not the tanh GELU SigLIP uses")
  conv = tensors_shapes[prefix + "embeddings.patch_embedding.weight"]  # [hidden, channels, patch, patch]
  positions = tensors_shapes[prefix + "embeddings.position_embedding.weight"][0]
  fc1 = tensors_shapes[prefix + "encoder.layers.0.mlp.fc1.weight"]  # [intermediate, hidden]
  grid = int(round(positions ** 0.5))
  if grid * grid != positions:
    raise CheckpointError(f"vision position embedding has {positions} rows, not a square grid")
  patch = int(conv[2])
  image_size = int(hf.get("image_size", base.image_size))
  if image_size // patch != grid:
    image_size = grid * patch
  layers = count_layers(tensors_shapes.keys(), prefix)
  return dataclasses.replace(
      base, image_size=image_size, patch_size=patch, num_channels=int(conv[1]), hidden_size=int(conv[0]),
      intermediate_size=int(fc1[0]), num_layers=layers,
      num_heads=int(hf.get("num_attention_heads", base.num_heads)),
      layer_norm_eps=float(hf.get("layer_norm_eps", base.layer_norm_eps)), feature_layer=-1)


def hf_vision_config(config: VisionConfig) -> dict:
  """The SiglipVisionConfig dict (config.json of a SiglipVisionModel folder) for ``config``."""
  return {
      "architectures": ["SiglipVisionModel"], "model_type": "siglip_vision_model",
      "hidden_size": config.hidden_size, "intermediate_size": config.intermediate_size,
      "num_hidden_layers": config.num_layers, "num_attention_heads": config.num_heads,
      "num_channels": config.num_channels, "image_size": config.image_size, "patch_size": config.patch_size,
      "hidden_act": "gelu_pytorch_tanh", "layer_norm_eps": config.layer_norm_eps, "attention_dropout": 0.0,
  }
