"""Hugging Face LLaDA folder -> our checkpoint (mvlad_jax.checkpoint format), streaming one tensor at a time.

Reads config.json and safetensors (sharded with model.safetensors.index.json, or a single model.safetensors), in
either layout of mvlad_jax.convert.mapping. Every check happens before anything is written: the index names only
files that exist and keys those files hold; the keys are exactly the layout's; each tensor's shape follows from
config.json and its dtype is config.json's torch_dtype. Tensors are read one at a time (safetensors_io: positioned
reads, no memory map) into the preallocated host array of the parameter they belong to (per-layer tensors fill one
slice of the stacked array), so the host holds one copy of the model plus one tensor; orbax's write adds one more
transient copy (docs/benchmarks.md). The output folder appears only when complete.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from tqdm import tqdm

from mvlad_jax.checkpoint import abstract_model, write_checkpoint_folder
from mvlad_jax.config import Config, LoRAConfig
from mvlad_jax.convert import mapping
from mvlad_jax.convert.hf_config import llada_config_from_hf, read_hf_config
from mvlad_jax.convert.safetensors_io import TensorInfo, read_header, read_tensor
from mvlad_jax.errors import CheckpointError

INDEX_FILE = "model.safetensors.index.json"
SINGLE_FILE = "model.safetensors"
SAFETENSORS_DTYPES = {"BF16": "bfloat16", "F32": "float32", "F16": "float16"}
EXTRA_EMBED, EXTRA_HEAD = "extra_embed", "extra_head"


def weight_files(hf_dir: Path) -> dict[str, Path]:
  """HF key -> the safetensors file that holds it (from the index, or the single file)."""
  index_path = hf_dir / INDEX_FILE
  if index_path.is_file():
    try:
      weight_map = json.loads(index_path.read_text())["weight_map"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
      raise CheckpointError(f"{index_path}: malformed index ({type(e).__name__}: {e})") from None
    if not isinstance(weight_map, dict):
      raise CheckpointError(f"{index_path}: weight_map is not an object")
    files = {}
    for key, name in weight_map.items():
      path = hf_dir / str(name)
      if Path(str(name)).name != str(name) or not path.is_file():
        raise CheckpointError(f"{index_path}: {key!r} is in {name!r}, which is missing from {hf_dir}")
      files[key] = path
    return files
  single = hf_dir / SINGLE_FILE
  if single.is_file():
    return {key: single for key in read_header(single)}
  raise CheckpointError(f"{hf_dir}: no {INDEX_FILE} or {SINGLE_FILE}")


def tensor_table(hf_dir: Path) -> dict[str, TensorInfo]:
  """Every key's file, shape and dtype; the index and the files' headers must agree."""
  files = weight_files(hf_dir)
  headers: dict[Path, dict[str, TensorInfo]] = {}
  table = {}
  for key, path in files.items():
    if path not in headers:
      headers[path] = read_header(path)
    if key not in headers[path]:
      raise CheckpointError(f"{path}: key {key!r} named by {INDEX_FILE} is not in this file")
    table[key] = headers[path][key]
  for path, header in headers.items():
    stray = sorted(set(header) - set(files))
    if stray:
      raise CheckpointError(f"{path}: key {stray[0]!r} is not listed in {INDEX_FILE}")
  return table


def plan(hf_dir: Path) -> tuple[Config, str, dict[str, TensorInfo], dict[str, Any]]:
  """Checks the folder; returns (our config, layout, HF tensor table, our abstract params by path)."""
  hf_config = read_hf_config(hf_dir)
  tensors = tensor_table(hf_dir)
  layout = mapping.detect_layout(set(tensors))
  if layout is None:
    known = ", ".join(tables[0].detect for tables in mapping.LAYOUTS.values() if tables)
    raise CheckpointError(f"{hf_dir}: unknown layout (none of the keys {known} is present)")
  model_config, _ = llada_config_from_hf(hf_config, layout, str(hf_dir / "config.json"))
  config = Config(name=f"converted-{hf_dir.name}", model=model_config, lora=LoRAConfig(enabled=False))
  from flax import nnx

  params = nnx.to_flat_state(nnx.state(abstract_model(config), nnx.Param))
  ours = {"/".join(map(str, path)): variable for path, variable in params}
  expected = set()
  for table in mapping.LAYOUTS[layout]:
    for entry, _, key in table.hf_keys(model_config.num_layers):
      expected.add(key)
  missing = sorted(expected - set(tensors), key=_natural)
  if missing:
    raise CheckpointError(f"{hf_dir}: missing tensor {missing[0]!r} ({len(missing)} missing, layout {layout})")
  unexpected = sorted(set(tensors) - expected, key=_natural)
  if unexpected:
    raise CheckpointError(f"{hf_dir}: unexpected tensor {unexpected[0]!r} ({len(unexpected)} unexpected, "
                          f"layout {layout}; config.json says {model_config.num_layers} layers)")
  want_dtype = model_config.param_dtype
  for key, info in tensors.items():
    if SAFETENSORS_DTYPES.get(info.dtype) != want_dtype:
      raise CheckpointError(f"{info.file.name}: tensor {key!r} has dtype {info.dtype}, config.json says {want_dtype}")
  return config, layout, tensors, ours


def _natural(key: str) -> tuple:
  return tuple(int(p) if p.isdigit() else p for p in key.split("."))


def fill_plan(config: Config, layout: str, tensors: dict[str, TensorInfo], ours: dict[str, Any]
              ) -> Iterator[tuple[str, int | None, str, mapping.Transform, tuple[int, ...]]]:
  """(our path, layer, HF key, transform, our per-layer shape) for every tensor; shapes checked first."""
  extra = config.model.extra_vocab_size
  steps = []
  for table in mapping.LAYOUTS[layout]:
    for entry, layer, key in table.hf_keys(config.model.num_layers):
      path = table.our_path(entry)
      if path not in ours:
        raise CheckpointError(f"mapping table {table.name!r}: {path!r} is not a parameter of the model")
      shape = tuple(ours[path].shape)
      if layer is not None:
        shape = shape[1:]
      if extra and path in ("text_embed", "lm_head"):  # HF stores the extra rows appended to these
        shape = (shape[0] + extra,) + shape[1:] if path == "text_embed" else (shape[0], shape[1] + extra)
      transform = mapping.TRANSFORMS[entry.transform]
      want = tuple(transform.hf_shape(shape))
      if tensors[key].shape != want:
        raise CheckpointError(f"{tensors[key].file.name}: tensor {key!r} has shape {tensors[key].shape}, "
                              f"config.json implies {want}")
      steps.append((path, layer, key, transform, shape))
  return iter(steps)


def convert(hf_dir: str | Path, out: str | Path, progress: bool = True) -> Config:
  """Converts ``hf_dir`` to our checkpoint at ``out`` (atomically); returns its config."""
  hf_dir = Path(hf_dir)
  if not hf_dir.is_dir():
    raise CheckpointError(f"Hugging Face folder not found: {hf_dir}")
  config, layout, tensors, ours = plan(hf_dir)
  steps = list(fill_plan(config, layout, tensors, ours))
  arrays = {path: np.empty(tuple(v.shape), np.dtype(v.dtype)) for path, v in ours.items()}
  extra = config.model.extra_vocab_size
  vocab = config.model.vocab_size
  for path, layer, key, transform, shape in tqdm(steps, desc="hf-to-jax", unit="tensor", disable=not progress):
    value = transform.to_ours(read_tensor(tensors[key]), shape)
    if extra and path == "text_embed":
      arrays[EXTRA_EMBED][...] = value[vocab:]
      value = value[:vocab]
    elif extra and path == "lm_head":
      arrays[EXTRA_HEAD][...] = value[:, vocab:]
      value = value[:, :vocab]
    if layer is None:
      arrays[path][...] = value
    else:
      arrays[path][layer] = value
  filled = {p for p, *_ in steps} | ({EXTRA_EMBED, EXTRA_HEAD} if extra else set())
  unfilled = sorted(set(arrays) - filled)
  if unfilled:
    raise CheckpointError(f"{hf_dir}: layout {layout} does not provide parameter {unfilled[0]!r}")
  write_checkpoint_folder(out, config, nest_paths(arrays), kind="llada")
  return config


def nest_paths(flat: dict[str, np.ndarray]) -> dict[str, Any]:
  """{"a/b/c": x} -> {"a": {"b": {"c": x}}}: our "/"-joined parameter paths as the nested dict checkpoints hold."""
  tree: dict[str, Any] = {}
  for path, value in flat.items():
    node = tree
    *parents, leaf = path.split("/")
    for part in parents:
      node = node.setdefault(part, {})
    node[leaf] = value
  return tree
