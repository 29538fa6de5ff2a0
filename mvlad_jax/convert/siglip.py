"""Hugging Face SigLIP vision folders <-> our "siglip" checkpoint, through mvlad_jax.convert.engine.

A SiglipVisionModel / SiglipModel folder (config.json + safetensors, single or sharded) converts to a checkpoint of
kind "siglip": ``mvlad_jax.load_checkpoint(path)`` gives a SiglipVisionTower whose call on NHWC float32 pixels in
[-1, 1] returns HF's ``last_hidden_state`` (feature_layer -1). Only the vision tower is converted (a SiglipModel's
text tower is left out); the tower's tensors our model does not hold (the attention-pooling ``head.*``) are kept
byte for byte in the checkpoint (engine.PASSTHROUGH_FILE) and written back by ``export_plan``, which describes a
transformers-5 SiglipVisionModel folder (keys without prefix). HF -> ours -> HF is bit-identical. Every check (keys,
shapes, dtypes) happens before anything is written.

``load_hf_tensors`` copies in-memory HF tensors into a built tower through the same table (tests, notebooks).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from mvlad_jax.config import Config, LoRAConfig
from mvlad_jax.convert import engine, siglip_table
from mvlad_jax.convert.hf_config import read_hf_config
from mvlad_jax.convert.safetensors_io import TensorInfo
from mvlad_jax.errors import CheckpointError

KIND = "siglip"


def _uniform_dtype(tensors: dict[str, TensorInfo], keys, where: str) -> str:
  dtypes = {tensors[k].dtype for k in keys}
  unknown = sorted(d for d in dtypes if d not in engine.SAFETENSORS_DTYPES)
  if unknown:
    raise CheckpointError(f"{where}: tensor dtype {unknown[0]} is not supported "
                          f"({', '.join(engine.SAFETENSORS_DTYPES)})")
  if len(dtypes) != 1:
    raise CheckpointError(f"{where}: vision tensors mix dtypes {sorted(dtypes)}")
  return engine.SAFETENSORS_DTYPES[dtypes.pop()]


def plan(hf_dir: Path) -> engine.ImportPlan:
  """Checks a SigLIP folder; returns what to write."""
  hf_config = read_hf_config(engine.hf_folder(hf_dir))
  tensors = engine.tensor_table(hf_dir)
  prefix = siglip_table.detect_tower_prefix(tensors)
  if prefix is None or prefix == siglip_table.LLADA_V_TOWER_PREFIX:
    raise CheckpointError(f"{hf_dir}: no SigLIP vision tower (no key {siglip_table.PATCH_KEY!r} or "
                          f"{siglip_table.SIGLIP_MODEL_PREFIX + siglip_table.PATCH_KEY!r})")
  where = str(hf_dir / "config.json")
  shapes = {k: v.shape for k, v in tensors.items()}
  vision = siglip_table.vision_config_from_hf(hf_config, shapes, prefix, where=where)
  declared = (hf_config.get("vision_config") or hf_config).get("num_hidden_layers")
  if declared is not None and declared != vision.num_layers:
    raise CheckpointError(f"{where}: num_hidden_layers {declared}, but the weights hold {vision.num_layers} layers")
  used = siglip_table.tower_keys(prefix, vision.num_layers)
  passthrough = siglip_table.tower_passthrough_keys(tensors, prefix, vision.num_layers)
  outside = {k for k in tensors if prefix and not k.startswith(prefix)}  # a SiglipModel's text tower: left out
  engine.check_keys(tensors, used, str(hf_dir), known=set(passthrough) | outside)
  dtype = _uniform_dtype(tensors, used, str(hf_dir))
  vision = dataclasses.replace(vision, param_dtype=dtype, compute_dtype="float32" if dtype == "float32" else "bfloat16",
                               remat="none")
  config = Config(name=f"siglip-{hf_dir.name}", vision=vision, lora=LoRAConfig(enabled=False))
  ours = engine.abstract_params(config, KIND)
  steps = engine.plan([(siglip_table.tower_table(prefix), vision.num_layers)], ours, str(hf_dir), tensors)
  return engine.ImportPlan(config, KIND, steps, tensors, ours,
                           passthrough={k: k[len(prefix):] for k in passthrough})


def export_plan(source: engine.Source) -> tuple[list[engine.Step], dict, str]:
  """(steps, config.json, dtype) of a transformers-5 SiglipVisionModel folder for a "siglip" checkpoint."""
  vision = source.config.vision
  steps = engine.plan([(siglip_table.tower_table(""), vision.num_layers)], source.params, str(source.dir))
  hf = siglip_table.hf_vision_config(vision, vision.param_dtype,
                                     use_head=any(k.startswith("head.") for k in source.kept))
  return steps, hf, vision.param_dtype


def load_hf_tensors(tower: Any, tensors: dict[str, np.ndarray], hf_prefix: str | None = None) -> None:
  """Copies in-memory HF SigLIP tensors (e.g. a torch state_dict as numpy) into a built SiglipVisionTower, through
  the same table as the converter (for tests, benchmarks and notebooks; folders go through dispatch.hf_to_jax)."""
  import jax.numpy as jnp
  from flax import nnx

  prefix = siglip_table.detect_tower_prefix(tensors) if hf_prefix is None else hf_prefix
  if prefix is None:
    raise CheckpointError("no SigLIP vision tower among the tensors (no embeddings.patch_embedding.weight)")
  state = nnx.state(tower, nnx.Param)
  pure = nnx.to_pure_dict(state)
  flat = {"/".join(map(str, p)): np.array(v[...]) for p, v in nnx.to_flat_state(state)}
  infos = {k: TensorInfo(Path("<memory>"), "", tuple(np.shape(v)), 0, 0) for k, v in tensors.items()}
  table = siglip_table.tower_table(prefix)
  for step in engine.plan([(table, tower.config.num_layers)], flat, "tensors", infos):
    value = step.transform.to_ours(np.asarray(tensors[step.key]), step.shape)
    if step.layer is None:
      flat[step.path] = value.astype(flat[step.path].dtype)
    else:
      flat[step.path][step.layer] = value
  for path, value in flat.items():
    node = pure
    *parents, leaf = path.split("/")
    for part in parents:
      node = node[part]
    node[leaf] = jnp.asarray(value)
  nnx.replace_by_pure_dict(state, pure)
  nnx.update(tower, state)
