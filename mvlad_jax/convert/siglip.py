"""Conversion of vision folders: Hugging Face SigLIP <-> our "siglip" checkpoint, and LLaDA-V -> one "mvlad" checkpoint.

- A SiglipVisionModel / SiglipModel folder (config.json + safetensors, single or sharded) converts to a checkpoint of
  kind "siglip": ``mvlad_jax.load_checkpoint(path)`` gives a SiglipVisionTower whose call on NHWC float32 pixels in
  [-1, 1] returns HF's ``last_hidden_state`` (feature_layer -1). Only the vision tower is converted (a SiglipModel's
  text tower is left out); the tower's tensors our model does not hold (the attention-pooling ``head.*``) are kept
  byte for byte in ``hf_passthrough.safetensors`` inside the checkpoint and written back by ``export_siglip``, which
  writes a transformers-5 SiglipVisionModel folder (keys without prefix). HF -> ours -> HF is bit-identical.
- A LLaDA-V folder (llama-style backbone ``model.layers.*``, tower ``model.vision_tower.vision_tower.vision_model.*``,
  projector ``model.mm_projector.{0,2}.*``) converts to one MVLAD checkpoint (kind "mvlad") with
  ``vision.feature_layer`` = the number of tower layers stored (LLaDA-V drops SigLIP's last layer and feeds
  ``hidden_states[-1]`` of the rest, before the post-layernorm, to the projector). ``model.image_newline`` (anyres
  tiling, unused by a fixed-size planner) and the camera embedding (new, random) are the only differences.

Every check (keys, shapes, dtypes) happens before anything is written; tensors are read one at a time into the
preallocated host array of their parameter; the output folder appears only when complete.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mvlad_jax import checkpoint
from mvlad_jax.config import Config, LoRAConfig, save_config
from mvlad_jax.convert import mapping, siglip_table
from mvlad_jax.convert.hf_config import read_hf_config
from mvlad_jax.convert.hf_to_jax import SAFETENSORS_DTYPES, nest_paths, tensor_table
from mvlad_jax.convert.safetensors_io import DTYPES, TensorInfo, read_header, read_tensor, write_safetensors
from mvlad_jax.errors import CheckpointError
from mvlad_jax.fileio import atomic_directory, atomic_write_json

KIND = "siglip"
PASSTHROUGH_FILE = "hf_passthrough.safetensors"


def detect(hf_dir: str | Path) -> str | None:
  """"llada_v" or "siglip" when ``hf_dir`` holds such weights, else None (e.g. a plain LLaDA folder)."""
  keys = set(tensor_table(Path(hf_dir)))
  prefix = siglip_table.detect_tower_prefix(keys)
  if prefix is None:
    return None
  return "llada_v" if prefix == siglip_table.LLADA_V_TOWER_PREFIX else "siglip"


@dataclasses.dataclass(frozen=True)
class Step:
  path: str  # our "/"-joined parameter path
  layer: int | None
  key: str  # HF key
  transform: mapping.Transform
  shape: tuple[int, ...]  # our per-layer shape


def plan_steps(tables: list[tuple[mapping.Table, int]], tensors: dict[str, TensorInfo], ours: dict[str, Any],
               where: str, hf_rows: dict[str, int] | None = None) -> list[Step]:
  """Every (our path, layer, HF key) of ``tables`` (each with its layer count), shapes checked against ``ours``.

  ``hf_rows`` maps our path -> extra rows HF holds beyond ours on axis 0 (text_embed) or -1 (lm_head) of our array.
  """
  hf_rows = hf_rows or {}
  steps = []
  for table, num_layers in tables:
    for entry, layer, key in table.hf_keys(num_layers):
      path = table.our_path(entry)
      if path not in ours:
        raise CheckpointError(f"mapping table {table.name!r}: {path!r} is not a parameter of the model")
      if key not in tensors:
        raise CheckpointError(f"{where}: missing tensor {key!r} (table {table.name})")
      shape = tuple(ours[path].shape)[0 if layer is None else 1:]
      extra = hf_rows.get(path, 0)
      if extra:
        shape = (shape[0] + extra, *shape[1:]) if path.endswith("embed") else (*shape[:-1], shape[-1] + extra)
      transform = mapping.TRANSFORMS[entry.transform]
      want = tuple(transform.hf_shape(shape))
      if tensors[key].shape != want:
        raise CheckpointError(f"{tensors[key].file.name}: tensor {key!r} has shape {tensors[key].shape}, the config "
                              f"implies {want}")
      steps.append(Step(path, layer, key, transform, shape))
  return steps


def fill(steps: list[Step], tensors: dict[str, TensorInfo], arrays: dict[str, np.ndarray], progress: bool,
         split_rows: dict[str, tuple[str, int]] | None = None) -> None:
  """Reads every step's tensor into ``arrays``; ``split_rows`` {path: (extra path, our rows)} sends HF rows past
  ``our rows`` (axis 0 for embeddings, last axis for heads) to the extra parameter."""
  split_rows = split_rows or {}
  for step in tqdm(steps, desc="hf-to-jax", unit="tensor", disable=not progress):
    value = step.transform.to_ours(read_tensor(tensors[step.key]), step.shape)
    if step.path in split_rows:
      extra_path, rows = split_rows[step.path]
      if step.path.endswith("embed"):
        arrays[extra_path][...] = value[rows:]
        value = value[:rows]
      else:
        arrays[extra_path][...] = value[..., rows:]
        value = value[..., :rows]
    if step.layer is None:
      arrays[step.path][...] = value
    else:
      arrays[step.path][step.layer] = value


def _abstract_params(config: Config, kind: str) -> dict[str, Any]:
  from flax import nnx

  model = checkpoint.abstract_model(config, kind)
  return {"/".join(map(str, p)): v for p, v in nnx.to_flat_state(nnx.state(model, nnx.Param))}


def _key_order(key: str) -> tuple:
  """Sorts "layers.10" after "layers.9"."""
  return tuple((0, int(p), "") if p.isdigit() else (1, 0, p) for p in key.split("."))


def _uniform_dtype(tensors: dict[str, TensorInfo], keys, where: str) -> str:
  dtypes = {tensors[k].dtype for k in keys}
  unknown = sorted(d for d in dtypes if d not in SAFETENSORS_DTYPES)
  if unknown:
    raise CheckpointError(f"{where}: tensor dtype {unknown[0]} is not supported ({', '.join(SAFETENSORS_DTYPES)})")
  if len(dtypes) != 1:
    raise CheckpointError(f"{where}: vision tensors mix dtypes {sorted(dtypes)}")
  return SAFETENSORS_DTYPES[dtypes.pop()]


def plan_siglip(hf_dir: Path) -> tuple[Config, list[Step], dict[str, TensorInfo], dict[str, Any], list[str]]:
  """Checks a SigLIP folder; returns (config, steps, tensor table, our abstract params, passthrough keys)."""
  hf_config = read_hf_config(hf_dir)
  tensors = tensor_table(hf_dir)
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
  missing = sorted(used - set(tensors), key=_key_order)
  if missing:
    raise CheckpointError(f"{hf_dir}: missing tensor {missing[0]!r} ({len(missing)} missing)")
  passthrough = siglip_table.tower_passthrough_keys(tensors, prefix, vision.num_layers)
  stray = sorted(k for k in tensors if k not in used and k not in passthrough and
                 not (prefix and not k.startswith(prefix)))
  if stray:
    raise CheckpointError(f"{hf_dir}: unexpected tensor {stray[0]!r} ({len(stray)} unexpected)")
  dtype = _uniform_dtype(tensors, used, str(hf_dir))
  vision = dataclasses.replace(vision, param_dtype=dtype, compute_dtype="float32" if dtype == "float32" else "bfloat16",
                               remat="none")
  config = Config(name=f"siglip-{hf_dir.name}", vision=vision, lora=LoRAConfig(enabled=False))
  ours = _abstract_params(config, KIND)
  steps = plan_steps([(siglip_table.tower_table(prefix), vision.num_layers)], tensors, ours, str(hf_dir))
  return config, steps, tensors, ours, passthrough


def convert_siglip(hf_dir: str | Path, out: str | Path, progress: bool = True) -> Config:
  """A SigLIP folder -> a "siglip" checkpoint at ``out`` (atomically); returns its config."""
  hf_dir = Path(hf_dir)
  if not hf_dir.is_dir():
    raise CheckpointError(f"Hugging Face folder not found: {hf_dir}")
  config, steps, tensors, ours, passthrough = plan_siglip(hf_dir)
  arrays = {path: np.empty(tuple(v.shape), np.dtype(v.dtype)) for path, v in ours.items()}
  fill(steps, tensors, arrays, progress)
  with atomic_directory(out) as tmp:
    save_config(config, tmp / checkpoint.CONFIG_FILE)
    atomic_write_json(tmp / checkpoint.META_FILE, {"kind": KIND, "format": checkpoint.FORMAT_VERSION})
    checkpoint.write_state(tmp / checkpoint.STATE_DIR, nest_paths(arrays))
    if passthrough:
      prefix = siglip_table.detect_tower_prefix(tensors)
      _copy_tensors(tmp / PASSTHROUGH_FILE, tensors, {k: k[len(prefix):] for k in passthrough})
  return config


def _copy_tensors(path: Path, tensors: dict[str, TensorInfo], renames: dict[str, str]) -> None:
  """Copies tensors byte for byte (renamed ``renames[key]``) into one safetensors file at ``path``."""
  specs = [(renames[k], tensors[k].shape, DTYPES[tensors[k].dtype]) for k in renames]
  source = {new: old for old, new in renames.items()}
  write_safetensors(path, specs, lambda key: read_tensor(tensors[source[key]]))


def export_siglip(checkpoint_dir: str | Path, out: str | Path, progress: bool = True) -> None:
  """A "siglip" checkpoint -> a SiglipVisionModel folder (config.json + model.safetensors), atomically."""
  import jax
  from flax import nnx

  checkpoint_dir = Path(checkpoint_dir)
  _, kind = checkpoint.read_meta(checkpoint_dir)
  if kind != KIND:
    raise CheckpointError(f"{checkpoint_dir}: holds a {kind!r} model, not a SigLIP tower ({KIND!r})")
  config, model = checkpoint.load_checkpoint(checkpoint_dir)
  vision = config.vision
  params = {"/".join(map(str, p)): v for p, v in nnx.to_flat_state(nnx.state(model, nnx.Param))}
  dtype = np.dtype(vision.param_dtype)
  table = siglip_table.tower_table("")
  sources, specs = {}, []
  for entry, layer, key in table.hf_keys(vision.num_layers):
    shape = tuple(params[entry.ours].shape)[0 if layer is None else 1:]
    transform = mapping.TRANSFORMS[entry.transform]
    sources[key] = (entry.ours, layer, transform, shape)
    specs.append((key, tuple(transform.hf_shape(shape)), dtype))
  passthrough_path = checkpoint_dir / PASSTHROUGH_FILE
  extra = read_header(passthrough_path) if passthrough_path.is_file() else {}
  specs += [(k, info.shape, DTYPES[info.dtype]) for k, info in sorted(extra.items())]
  bar = tqdm(total=len(specs), desc="jax-to-hf", unit="tensor", disable=not progress)

  def produce(key: str) -> np.ndarray:
    bar.update(1)
    if key in extra:
      return read_tensor(extra[key])
    path, layer, transform, shape = sources[key]
    value = np.asarray(jax.device_get(params[path][...]))
    return transform.to_hf(value if layer is None else value[layer], shape).astype(dtype, copy=False)

  try:
    with atomic_directory(out) as tmp:
      write_safetensors(tmp / "model.safetensors", specs, produce)
      hf = siglip_table.hf_vision_config(vision, vision.param_dtype, use_head=any(k.startswith("head.") for k in extra))
      atomic_write_json(tmp / "config.json", hf)
  finally:
    bar.close()


def hf_to_jax(hf_dir: str | Path, out: str | Path, progress: bool = True) -> Config | None:
  """`mvlad convert hf-to-jax` for vision folders: converts a SigLIP or LLaDA-V folder and returns its config, or
  returns None (writing nothing) when ``hf_dir`` holds neither, for the caller to convert as a plain LLaDA folder."""
  hf_dir = Path(hf_dir)
  if not hf_dir.is_dir():
    return None
  found = detect(hf_dir)
  if found == "siglip":
    return convert_siglip(hf_dir, out, progress)
  if found == "llada_v":
    from mvlad_jax.convert import llada_v

    return llada_v.convert_llada_v(hf_dir, out, progress)
  return None


def jax_to_hf(checkpoint_dir: str | Path, out: str | Path, max_shard_bytes: int = 5 * 1024 ** 3,
              progress: bool = True) -> bool:
  """`mvlad convert jax-to-hf` for vision checkpoints: a "siglip" checkpoint -> SiglipVisionModel folder, an "mvlad"
  checkpoint with vision -> LLaDA-V folder; returns False (writing nothing) for other kinds."""
  _, kind = checkpoint.read_meta(Path(checkpoint_dir))
  if kind == KIND:
    export_siglip(checkpoint_dir, out, progress)
    return True
  if kind == "mvlad":
    from mvlad_jax.convert import llada_v

    llada_v.export_llada_v(checkpoint_dir, out, max_shard_bytes, progress)
    return True
  return False


def load_hf_tensors(tower: Any, tensors: dict[str, np.ndarray], hf_prefix: str | None = None) -> None:
  """Copies in-memory HF SigLIP tensors (e.g. a torch state_dict as numpy) into a built SiglipVisionTower, through
  the same table as the converter (for tests, benchmarks and notebooks; folders go through ``convert_siglip``)."""
  import jax.numpy as jnp
  from flax import nnx

  prefix = siglip_table.detect_tower_prefix(tensors) if hf_prefix is None else hf_prefix
  if prefix is None:
    raise CheckpointError("no SigLIP vision tower among the tensors (no embeddings.patch_embedding.weight)")
  state = nnx.state(tower, nnx.Param)
  pure = nnx.to_pure_dict(state)
  flat = {"/".join(map(str, p)): np.array(v[...]) for p, v in nnx.to_flat_state(state)}
  shapes = {k: v.shape for k, v in tensors.items()}
  infos = {k: TensorInfo(Path("<memory>"), "", tuple(s), 0, 0) for k, s in shapes.items()}
  num_layers = tower.config.num_layers
  for step in plan_steps([(siglip_table.tower_table(prefix), num_layers)], infos, flat, "tensors"):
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
