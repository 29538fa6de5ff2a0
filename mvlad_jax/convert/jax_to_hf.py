"""Our checkpoint -> a Hugging Face folder in the original LLaDA layout (loadable by LLaDA's own modeling code).

LoRA is merged first. Tensors are produced one at a time from the mapping table and streamed into safetensors
shards by a small writer of the safetensors format (8-byte header length, JSON header, raw little-endian data), so no
shard is ever assembled in memory. Extra (action) rows are appended to wte / ff_out, cast to the base dtype, and
config.json records their number (hf_config.EXTRA_VOCAB_KEY) so hf_to_jax splits them off again.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import jax
import numpy as np
from flax import nnx
from tqdm import tqdm

from mvlad_jax.checkpoint import load_checkpoint
from mvlad_jax.convert import mapping
from mvlad_jax.convert.hf_config import hf_config_from_llada
from mvlad_jax.convert.safetensors_io import write_safetensors
from mvlad_jax.errors import CheckpointError
from mvlad_jax.fileio import atomic_directory, atomic_write_json

DEFAULT_SHARD_BYTES = 5 * 1024 ** 3
LAYOUT = "llada"


def export_tensors(model: nnx.Module, config) -> tuple[list[tuple[str, tuple[int, ...], np.dtype]],
                                                        Callable[[str], np.ndarray]]:
  """(specs of every HF tensor, a function producing one by key) for a merged LLaDA model."""
  params = {"/".join(map(str, p)): v for p, v in nnx.to_flat_state(nnx.state(model, nnx.Param))}
  extra = config.extra_vocab_size
  dtype = np.dtype(config.param_dtype)
  sources: dict[str, tuple[str, int | None, mapping.Transform, tuple[int, ...]]] = {}
  specs = []
  for table in mapping.LAYOUTS[LAYOUT]:
    for entry, layer, key in table.hf_keys(config.num_layers):
      path = table.our_path(entry)
      if path not in params:
        raise CheckpointError(f"checkpoint has no parameter {path!r} (needed for {key!r})")
      shape = tuple(params[path].shape)[1 if layer is not None else 0:]
      if extra and path == "text_embed":
        shape = (shape[0] + extra, shape[1])
      elif extra and path == "lm_head":
        shape = (shape[0], shape[1] + extra)
      transform = mapping.TRANSFORMS[entry.transform]
      sources[key] = (path, layer, transform, shape)
      specs.append((key, tuple(transform.hf_shape(shape)), dtype))

  def produce(key: str) -> np.ndarray:
    path, layer, transform, shape = sources[key]
    value = params[path][...] if layer is None else params[path][...][layer]
    value = np.asarray(jax.device_get(value))
    if extra and path == "text_embed":
      value = np.concatenate([value, np.asarray(params["extra_embed"][...]).astype(value.dtype)], axis=0)
    elif extra and path == "lm_head":
      value = np.concatenate([value, np.asarray(params["extra_head"][...]).astype(value.dtype)], axis=1)
    return transform.to_hf(value, shape).astype(dtype, copy=False)

  return specs, produce


def shard(specs: list, max_bytes: int) -> list[list]:
  """Groups tensor specs, in order, into shards of at most ``max_bytes`` (a bigger tensor gets its own)."""
  shards: list[list] = [[]]
  size = 0
  for spec in specs:
    nbytes = math.prod(spec[1]) * np.dtype(spec[2]).itemsize
    if shards[-1] and size + nbytes > max_bytes:
      shards.append([])
      size = 0
    shards[-1].append(spec)
    size += nbytes
  return shards


def convert(checkpoint: str | Path, out: str | Path, max_shard_bytes: int = DEFAULT_SHARD_BYTES,
            progress: bool = True) -> None:
  """Writes ``out`` (atomically): config.json + safetensors (+ index when sharded) in the original LLaDA layout."""
  config, model = load_checkpoint(checkpoint)
  if not hasattr(model, "merge_lora") or not hasattr(model, "text_embed"):
    raise CheckpointError(f"{checkpoint}: holds no LLaDA backbone at its root (jax-to-hf exports kind 'llada')")
  model.merge_lora()
  specs, produce = export_tensors(model, config.model)
  groups = shard(specs, max_shard_bytes)
  names = ([f"model-{i + 1:05d}-of-{len(groups):05d}.safetensors" for i in range(len(groups))]
           if len(groups) > 1 else ["model.safetensors"])
  bar = tqdm(total=len(specs), desc="jax-to-hf", unit="tensor", disable=not progress)

  def produce_counted(key: str) -> np.ndarray:
    bar.update(1)
    return produce(key)

  with atomic_directory(out) as tmp:
    for name, group in zip(names, groups):
      write_safetensors(tmp / name, group, produce_counted)
    atomic_write_json(tmp / "config.json", hf_config_from_llada(config.model, config.model.param_dtype))
    if len(groups) > 1:
      total = sum(math.prod(s[1]) * np.dtype(s[2]).itemsize for s in specs)
      weight_map = {spec[0]: name for name, group in zip(names, groups) for spec in group}
      atomic_write_json(tmp / "model.safetensors.index.json",
                        {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))})
  bar.close()

