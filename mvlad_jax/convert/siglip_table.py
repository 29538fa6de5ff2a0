"""The vision tables of the conversion mapping (mvlad_jax.convert.mapping format): SigLIP tower and LLaDA-V projector.

Rows are (our path relative to the table's ``prefix``, HF key, transform); ``{layer}`` keys stack on our leading
``layers`` axis. Every transform is a pure permutation of elements, so HF -> ours -> HF is bit-identical.

HF key prefixes of the tower (``detect_tower_prefix``):
  ""                                              SiglipVisionModel saved by transformers >= 5
  "vision_model."                                 SiglipModel, and SiglipVisionModel saved by transformers 4
  "model.vision_tower.vision_tower.vision_model." LLaDA-V (its projector: "model.mm_projector.{0,2}.")
Our prefixes: "" for a converted SigLIP folder (the model is a SiglipVisionTower), "vision/tower" and
"vision/projector" inside MVLAD.

Tensors under the tower prefix that our model does not hold (SigLIP's attention-pooling ``head.*``) are returned by
``tower_passthrough_keys``; converters carry them through unchanged.
"""

from __future__ import annotations

from typing import Iterable

from mvlad_jax.config import VisionConfig
from mvlad_jax.convert.mapping import Entry, Table
from mvlad_jax.errors import CheckpointError

LLADA_V_TOWER_PREFIX = "model.vision_tower.vision_tower.vision_model."
LLADA_V_PROJECTOR_PREFIX = "model.mm_projector."
SIGLIP_MODEL_PREFIX = "vision_model."
TOWER_PREFIXES = (LLADA_V_TOWER_PREFIX, SIGLIP_MODEL_PREFIX, "")
PATCH_KEY = "embeddings.patch_embedding.weight"

# (our path in SiglipVisionTower, HF key suffix, transform)
TOWER_ROWS: tuple[tuple[str, str, str], ...] = (
    ("patch_kernel", "embeddings.patch_embedding.weight", "conv_hwio"),  # mapping.CONV_HWIO
    ("patch_bias", "embeddings.patch_embedding.bias", "same"),
    ("position_embed", "embeddings.position_embedding.weight", "same"),
    ("encoder/norm1/scale", "encoder.layers.{layer}.layer_norm1.weight", "same"),
    ("encoder/norm1/bias", "encoder.layers.{layer}.layer_norm1.bias", "same"),
    ("encoder/query/kernel", "encoder.layers.{layer}.self_attn.q_proj.weight", "linear"),
    ("encoder/query/bias", "encoder.layers.{layer}.self_attn.q_proj.bias", "same"),
    ("encoder/key/kernel", "encoder.layers.{layer}.self_attn.k_proj.weight", "linear"),
    ("encoder/key/bias", "encoder.layers.{layer}.self_attn.k_proj.bias", "same"),
    ("encoder/value/kernel", "encoder.layers.{layer}.self_attn.v_proj.weight", "linear"),
    ("encoder/value/bias", "encoder.layers.{layer}.self_attn.v_proj.bias", "same"),
    ("encoder/out/kernel", "encoder.layers.{layer}.self_attn.out_proj.weight", "linear"),
    ("encoder/out/bias", "encoder.layers.{layer}.self_attn.out_proj.bias", "same"),
    ("encoder/norm2/scale", "encoder.layers.{layer}.layer_norm2.weight", "same"),
    ("encoder/norm2/bias", "encoder.layers.{layer}.layer_norm2.bias", "same"),
    ("encoder/fc1/kernel", "encoder.layers.{layer}.mlp.fc1.weight", "linear"),
    ("encoder/fc1/bias", "encoder.layers.{layer}.mlp.fc1.bias", "same"),
    ("encoder/fc2/kernel", "encoder.layers.{layer}.mlp.fc2.weight", "linear"),
    ("encoder/fc2/bias", "encoder.layers.{layer}.mlp.fc2.bias", "same"),
    ("post_norm/scale", "post_layernorm.weight", "same"),
    ("post_norm/bias", "post_layernorm.bias", "same"),
)

# LLaDA-V's mlp2x_gelu mm_projector: Sequential(Linear, GELU, Linear) -> our Projector fc1 / fc2.
PROJECTOR_ROWS: tuple[tuple[str, str, str], ...] = (
    ("fc1/kernel", "0.weight", "linear"),
    ("fc1/bias", "0.bias", "same"),
    ("fc2/kernel", "2.weight", "linear"),
    ("fc2/bias", "2.bias", "same"),
)


def tower_table(hf_prefix: str, our_prefix: str = "", name: str = "siglip_tower") -> Table:
  """The SigLIP tower table for HF keys under ``hf_prefix`` and our paths under ``our_prefix``."""
  return Table(name=name, detect=hf_prefix + PATCH_KEY, prefix=our_prefix,
               entries=tuple(Entry(ours, hf_prefix + hf, t) for ours, hf, t in TOWER_ROWS))


def projector_table(hf_prefix: str = LLADA_V_PROJECTOR_PREFIX, our_prefix: str = "vision/projector") -> Table:
  return Table(name="mlp2x_gelu_projector", detect=hf_prefix + "0.weight", prefix=our_prefix,
               entries=tuple(Entry(ours, hf_prefix + hf, t) for ours, hf, t in PROJECTOR_ROWS))


def llada_v_vision_tables() -> list[Table]:
  """The vision part of a LLaDA-V folder, for an MVLAD model (its backbone is mapping.LLAMA_BACKBONE)."""
  return [tower_table(LLADA_V_TOWER_PREFIX, "vision/tower", "llada_v_tower"), projector_table()]


def detect_tower_prefix(keys: Iterable[str]) -> str | None:
  """The HF prefix of the SigLIP tower among ``keys`` (see the module docstring), or None."""
  keys = set(keys)
  return next((p for p in TOWER_PREFIXES if p + PATCH_KEY in keys), None)


def count_layers(keys: Iterable[str], hf_prefix: str) -> int:
  """Encoder layers present: consecutive ``encoder.layers.N`` from 0 (LLaDA-V keeps 26 of SigLIP's 27)."""
  keys = set(keys)
  n = 0
  while f"{hf_prefix}encoder.layers.{n}.layer_norm1.weight" in keys:
    n += 1
  return n


def tower_keys(hf_prefix: str, num_layers: int) -> set[str]:
  table = tower_table(hf_prefix)
  return {key for _, _, key in table.hf_keys(num_layers)}


def tower_passthrough_keys(keys: Iterable[str], hf_prefix: str, num_layers: int) -> list[str]:
  """Vision keys under ``hf_prefix`` our tower does not hold (the pooling ``head.*``); with the empty prefix of a
  bare SiglipVisionModel, only ``head.`` keys count (other keys belong to nothing we know)."""
  used = tower_keys(hf_prefix, num_layers)
  if hf_prefix == "":
    return sorted(k for k in keys if k.startswith("head.") and k not in used)
  return sorted(k for k in keys if k.startswith(hf_prefix) and k not in used)


def vision_config_from_hf(hf_config: dict, shapes: dict[str, tuple[int, ...]], hf_prefix: str,
                          base: VisionConfig = VisionConfig(), where: str = "config.json") -> VisionConfig:
  """A VisionConfig from a SiglipVisionConfig dict (or SiglipConfig's ``vision_config``) and the tensor shapes.

  Shapes decide the sizes (they are what the weights are); HF's config gives heads, eps and image size; fields HF
  does not describe keep ``base``'s values. feature_layer is -1 (HF last_hidden_state); LLaDA-V callers set theirs.
  """
  import dataclasses

  hf = dict(hf_config.get("vision_config") or hf_config)
  act = hf.get("hidden_act", "gelu_pytorch_tanh")
  if act not in ("gelu_pytorch_tanh", "gelu_new", "gelu_fast"):
    raise CheckpointError(f"{where}: hidden_act {act!r} is not supported (SigLIP uses gelu_pytorch_tanh)")
  for key in (hf_prefix + PATCH_KEY, hf_prefix + "embeddings.position_embedding.weight",
              hf_prefix + "encoder.layers.0.mlp.fc1.weight"):
    if key not in shapes:
      raise CheckpointError(f"{where}: missing tensor {key!r}")
  hidden, channels, patch, patch_w = shapes[hf_prefix + PATCH_KEY]
  positions = shapes[hf_prefix + "embeddings.position_embedding.weight"][0]
  grid = int(round(positions ** 0.5))
  if grid * grid != positions or patch != patch_w:
    raise CheckpointError(f"{where}: {positions} position rows / patch {patch}x{patch_w} is not a square grid")
  image_size = int(hf.get("image_size") or base.image_size)
  if image_size // patch != grid:
    raise CheckpointError(f"{where}: image_size {image_size} / patch {patch} is not the weights' {grid}x{grid} grid")
  heads = int(hf.get("num_attention_heads") or base.num_heads)
  if hidden % heads:
    raise CheckpointError(f"{where}: hidden size {hidden} is not divisible by num_attention_heads {heads}")
  return dataclasses.replace(
      base, image_size=image_size, patch_size=int(patch), num_channels=int(channels), hidden_size=int(hidden),
      intermediate_size=int(shapes[hf_prefix + "encoder.layers.0.mlp.fc1.weight"][0]),
      num_layers=count_layers(shapes, hf_prefix), num_heads=heads,
      layer_norm_eps=float(hf.get("layer_norm_eps", base.layer_norm_eps)), feature_layer=-1)


def hf_vision_config(config: VisionConfig, dtype: str, use_head: bool) -> dict:
  """config.json of a SiglipVisionModel folder for ``config``."""
  return {
      "architectures": ["SiglipVisionModel"], "model_type": "siglip_vision_model", "dtype": dtype,
      "hidden_size": config.hidden_size, "intermediate_size": config.intermediate_size,
      "num_hidden_layers": config.num_layers, "num_attention_heads": config.num_heads,
      "num_channels": config.num_channels, "image_size": config.image_size, "patch_size": config.patch_size,
      "hidden_act": "gelu_pytorch_tanh", "layer_norm_eps": config.layer_norm_eps, "attention_dropout": 0.0,
      "vision_use_head": use_head,
  }
