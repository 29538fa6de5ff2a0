"""Hugging Face SigLIP vision folders <-> our "siglip" checkpoint, through mvlad_jax.convert.engine.

A SiglipVisionModel / SiglipModel folder (config.json + safetensors, single or sharded) converts to a checkpoint of
kind "siglip": ``mvlad_jax.load_checkpoint(path)`` gives a SiglipVisionTower whose call on NHWC float32 pixels in
[-1, 1] returns HF's ``last_hidden_state`` (feature_layer -1). Only the vision tower is converted (a SiglipModel's
text tower is left out); the tower's tensors our model does not hold (the attention-pooling ``head.*``) are kept
byte for byte in the checkpoint (engine.PASSTHROUGH_FILE) and written back by ``export_plan``, which describes a
transformers-5 SiglipVisionModel folder (keys without prefix). HF -> ours -> HF is bit-identical. Every check (keys,
shapes, dtypes) happens before anything is written.

``load_hf_tensors`` copies in-memory HF tensors into a built tower through the same table (tests, notebooks).

The vision tables of the conversion mapping (mvlad_jax.convert.mapping format), which llada_v.py reads too: SigLIP
tower and LLaDA-V projector. Rows are (our path relative to the table's ``prefix``, HF key, transform); ``{layer}``
keys stack on our leading ``layers`` axis. Every transform is a pure permutation of elements, so HF -> ours -> HF is
bit-identical.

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

import dataclasses
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from mvlad_jax.config import Config, LoRAConfig, VisionConfig
from mvlad_jax.convert import engine
from mvlad_jax.convert.hf_config import read_hf_config
from mvlad_jax.convert.mapping import Entry, Table
from mvlad_jax.convert.safetensors_io import TensorInfo
from mvlad_jax.errors import CheckpointError

KIND = "siglip"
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


def llada_v_vision_tables() -> list[Table]:
  """The vision part of a LLaDA-V folder, for an MVLAD model (its backbone is mapping.LLAMA_BACKBONE): the tower and
  the mlp2x_gelu projector."""
  hf = LLADA_V_PROJECTOR_PREFIX
  projector = Table(name="mlp2x_gelu_projector", detect=hf + "0.weight", prefix="vision/projector",
                    entries=tuple(Entry(ours, hf + key, t) for ours, key, t in PROJECTOR_ROWS))
  return [tower_table(LLADA_V_TOWER_PREFIX, "vision/tower", "llada_v_tower"), projector]


def detect_tower_prefix(keys: Iterable[str]) -> str | None:
  """The HF prefix of the SigLIP tower among ``keys`` (see the module docstring), or None."""
  keys = set(keys)
  return next((p for p in TOWER_PREFIXES if p + PATCH_KEY in keys), None)


def tower_keys(hf_prefix: str, num_layers: int) -> set[str]:
  return {key for _, _, key in tower_table(hf_prefix).hf_keys(num_layers)}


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
  layers = 0  # consecutive encoder.layers.N from 0 (LLaDA-V keeps 26 of SigLIP's 27)
  while f"{hf_prefix}encoder.layers.{layers}.layer_norm1.weight" in shapes:
    layers += 1
  return dataclasses.replace(
      base, image_size=image_size, patch_size=int(patch), num_channels=int(channels), hidden_size=int(hidden),
      intermediate_size=int(shapes[hf_prefix + "encoder.layers.0.mlp.fc1.weight"][0]),
      num_layers=layers, num_heads=heads,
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


def plan(hf_dir: Path) -> engine.ImportPlan:
  """Checks a SigLIP folder; returns what to write."""
  hf_config = read_hf_config(engine.hf_folder(hf_dir))
  tensors = engine.tensor_table(hf_dir)
  prefix = detect_tower_prefix(tensors)
  if prefix is None or prefix == LLADA_V_TOWER_PREFIX:
    raise CheckpointError(f"{hf_dir}: no SigLIP vision tower (no key {PATCH_KEY!r} or "
                          f"{SIGLIP_MODEL_PREFIX + PATCH_KEY!r})")
  where = str(hf_dir / "config.json")
  shapes = {k: v.shape for k, v in tensors.items()}
  vision = vision_config_from_hf(hf_config, shapes, prefix, where=where)
  declared = (hf_config.get("vision_config") or hf_config).get("num_hidden_layers")
  if declared is not None and declared != vision.num_layers:
    raise CheckpointError(f"{where}: num_hidden_layers {declared}, but the weights hold {vision.num_layers} layers")
  used = tower_keys(prefix, vision.num_layers)
  passthrough = tower_passthrough_keys(tensors, prefix, vision.num_layers)
  outside = {k for k in tensors if prefix and not k.startswith(prefix)}  # a SiglipModel's text tower: left out
  engine.check_keys(tensors, used, str(hf_dir), known=set(passthrough) | outside)
  dtypes = {tensors[k].dtype for k in used}
  unknown = sorted(d for d in dtypes if d not in engine.SAFETENSORS_DTYPES)
  if unknown:
    raise CheckpointError(f"{hf_dir}: tensor dtype {unknown[0]} is not supported "
                          f"({', '.join(engine.SAFETENSORS_DTYPES)})")
  if len(dtypes) != 1:
    raise CheckpointError(f"{hf_dir}: vision tensors mix dtypes {sorted(dtypes)}")
  dtype = engine.SAFETENSORS_DTYPES[dtypes.pop()]
  vision = dataclasses.replace(vision, param_dtype=dtype, compute_dtype="float32" if dtype == "float32" else "bfloat16",
                               remat="none")
  config = Config(name=f"siglip-{hf_dir.name}", vision=vision, lora=LoRAConfig(enabled=False))
  ours = engine.abstract_params(config, KIND)
  steps = engine.plan([(tower_table(prefix), vision.num_layers)], ours, str(hf_dir), tensors)
  return engine.ImportPlan(config, KIND, steps, tensors, ours,
                           passthrough={k: k[len(prefix):] for k in passthrough})


def export_plan(source: engine.Source) -> tuple[list[engine.Step], dict, str]:
  """(steps, config.json, dtype) of a transformers-5 SiglipVisionModel folder for a "siglip" checkpoint."""
  vision = source.config.vision
  steps = engine.plan([(tower_table(""), vision.num_layers)], source.params, str(source.dir))
  hf = hf_vision_config(vision, vision.param_dtype,
                                     use_head=any(k.startswith("head.") for k in source.kept))
  return steps, hf, vision.param_dtype


def load_hf_tensors(tower: Any, tensors: dict[str, np.ndarray], hf_prefix: str | None = None) -> None:
  """Copies in-memory HF SigLIP tensors (e.g. a torch state_dict as numpy) into a built SiglipVisionTower, through
  the same table as the converter (for tests, benchmarks and notebooks; folders go through dispatch.hf_to_jax)."""
  import jax.numpy as jnp
  from flax import nnx

  from mvlad_jax.tree_paths import nest

  prefix = detect_tower_prefix(tensors) if hf_prefix is None else hf_prefix
  if prefix is None:
    raise CheckpointError("no SigLIP vision tower among the tensors (no embeddings.patch_embedding.weight)")
  state = nnx.state(tower, nnx.Param)
  flat = {"/".join(map(str, p)): np.array(v[...]) for p, v in nnx.to_flat_state(state)}
  infos = {k: TensorInfo(Path("<memory>"), "", tuple(np.shape(v)), 0, 0) for k, v in tensors.items()}
  table = tower_table(prefix)
  for step in engine.plan([(table, tower.config.num_layers)], flat, "tensors", infos):
    value = step.transform.to_ours(np.asarray(tensors[step.key]), step.shape)
    if step.layer is None:
      flat[step.path] = value.astype(flat[step.path].dtype)
    else:
      flat[step.path][step.layer] = value
  nnx.replace_by_pure_dict(state, nest((path, jnp.asarray(value)) for path, value in flat.items()))
  nnx.update(tower, state)
