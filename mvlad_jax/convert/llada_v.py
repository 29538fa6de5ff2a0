"""LLaDA-V folder <-> one MVLAD checkpoint (kind "mvlad"): llama-style backbone + SigLIP tower + mlp2x_gelu projector.

Import (``convert_llada_v``): the backbone follows mapping.LLAMA_BACKBONE (under our ``backbone/``), the tower
``model.vision_tower.vision_tower.vision_model.*`` and projector ``model.mm_projector.{0,2}.*`` follow
siglip_table (under ``vision/tower`` and ``vision/projector``). The vision config comes from the tensor shapes plus
config.json's ``vision_config`` when present (our exports write one), else SigLIP-so400m's heads / image size.
``vision.feature_layer`` = the number of tower layers stored: LLaDA-V drops SigLIP's last layer and feeds the output
of the remaining last one, before the post-layernorm, to the projector. The per-camera embedding is ours: read from
``model.mvlad_camera_embed`` when present (our exports), else initialised N(0, 0.02) with seed 0. Tensors of LLaDA-V
our model does not use (``model.image_newline`` for anyres tiling) are kept byte for byte in
``hf_passthrough.safetensors`` and written back on export.

Export (``export_llada_v``): LoRA merged, every tensor in the backbone's dtype, extra (action) rows appended to
embed_tokens / lm_head and counted by hf_config.EXTRA_VOCAB_KEY as the backbone's exporter does; llama-style
config.json with LLaDA-V's mm_* fields, our vision_config, camera order and feature layer (``mvlad_cameras``,
``mvlad_feature_layer``; import reads them back, LLaDA-V's own files lack them). HF -> ours -> HF is bit-identical.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mvlad_jax import checkpoint
from mvlad_jax.config import ActionConfig, Config, LoRAConfig, VisionConfig, save_config
from mvlad_jax.convert import mapping, siglip, siglip_table
from mvlad_jax.convert.hf_config import EXTRA_VOCAB_KEY, llada_config_from_hf, read_hf_config
from mvlad_jax.convert.hf_to_jax import SAFETENSORS_DTYPES, nest_paths, tensor_table
from mvlad_jax.convert.safetensors_io import DTYPES, read_header, read_tensor, write_safetensors
from mvlad_jax.errors import CheckpointError
from mvlad_jax.fileio import atomic_directory, atomic_write_json

CAMERA_EMBED_KEY = "model.mvlad_camera_embed"
CAMERAS_KEY = "mvlad_cameras"
FEATURE_LAYER_KEY = "mvlad_feature_layer"  # our VisionConfig.feature_layer; absent in LLaDA-V's own files
PASSTHROUGH = ("model.image_newline",)
BACKBONE = dataclasses.replace(mapping.LLAMA_BACKBONE, prefix="backbone")
EXTRA_PATHS = {"backbone/text_embed": "backbone/extra_embed", "backbone/lm_head": "backbone/extra_head"}


def tables(vision: VisionConfig, num_layers: int) -> list[tuple[mapping.Table, int]]:
  tower, projector = siglip_table.llada_v_vision_tables()
  return [(BACKBONE, num_layers), (tower, vision.num_layers), (projector, 0)]


def plan(hf_dir: Path):
  """Checks a LLaDA-V folder; returns (config, steps, tensors, our abstract params, passthrough keys)."""
  hf = read_hf_config(hf_dir)
  where = str(hf_dir / "config.json")
  tensors = tensor_table(hf_dir)
  prefix = siglip_table.LLADA_V_TOWER_PREFIX
  if prefix + siglip_table.PATCH_KEY not in tensors:
    raise CheckpointError(f"{hf_dir}: not a LLaDA-V folder (no {prefix + siglip_table.PATCH_KEY!r})")
  model_config, extra = llada_config_from_hf(hf, "llama", where)
  shapes = {k: v.shape for k, v in tensors.items()}
  vision = siglip_table.vision_config_from_hf(hf.get("vision_config") or {}, shapes, prefix, where=where)
  projector_key = siglip_table.LLADA_V_PROJECTOR_PREFIX + "0.weight"
  if projector_key not in shapes:
    raise CheckpointError(f"{hf_dir}: missing tensor {projector_key!r}")
  cameras = tuple(hf.get(CAMERAS_KEY) or VisionConfig().cameras)
  feature_layer = hf.get(FEATURE_LAYER_KEY, vision.num_layers)
  if not isinstance(feature_layer, int) or not (feature_layer == -1 or 1 <= feature_layer <= vision.num_layers):
    raise CheckpointError(f"{where}: {FEATURE_LAYER_KEY} {feature_layer!r} is not -1 or a layer of the "
                          f"{vision.num_layers}-layer tower")
  vision = dataclasses.replace(
      vision, feature_layer=feature_layer, projector_hidden_size=int(shapes[projector_key][0]), cameras=cameras,
      param_dtype=model_config.param_dtype, compute_dtype=model_config.compute_dtype)
  action = dataclasses.replace(ActionConfig(), num_codes=min(extra, ActionConfig().num_codes))
  config = Config(name=f"llada-v-{hf_dir.name}", model=model_config, lora=LoRAConfig(enabled=False), vision=vision,
                  action=action)
  ours = siglip._abstract_params(config, "mvlad")
  table_list = tables(vision, model_config.num_layers)
  expected = {key for table, n in table_list for _, _, key in table.hf_keys(n)}
  passthrough = [k for k in PASSTHROUGH if k in tensors]
  passthrough += siglip_table.tower_passthrough_keys(tensors, prefix, vision.num_layers)
  known = expected | set(passthrough) | {CAMERA_EMBED_KEY}
  unexpected = sorted(set(tensors) - known, key=siglip._key_order)
  if unexpected:
    raise CheckpointError(f"{hf_dir}: unexpected tensor {unexpected[0]!r} ({len(unexpected)} unexpected; the tower "
                          f"has {vision.num_layers} layers, config.json says {model_config.num_layers} backbone layers)")
  for key in sorted(expected | ({CAMERA_EMBED_KEY} & set(tensors))):
    if key in tensors and SAFETENSORS_DTYPES.get(tensors[key].dtype) != model_config.param_dtype:
      raise CheckpointError(f"{tensors[key].file.name}: tensor {key!r} has dtype {tensors[key].dtype}, config.json "
                            f"says {model_config.param_dtype}")
  hf_rows = {path: extra for path in EXTRA_PATHS} if extra else {}
  steps = siglip.plan_steps(table_list, tensors, ours, str(hf_dir), hf_rows)
  if CAMERA_EMBED_KEY in tensors:
    want = tuple(ours["vision/camera_embed"].shape)
    if tensors[CAMERA_EMBED_KEY].shape != want:
      raise CheckpointError(f"{hf_dir}: tensor {CAMERA_EMBED_KEY!r} has shape {tensors[CAMERA_EMBED_KEY].shape}, "
                            f"expected {want} ({CAMERAS_KEY} x hidden_size)")
    steps.append(siglip.Step("vision/camera_embed", None, CAMERA_EMBED_KEY, mapping.SAME, want))
  return config, steps, tensors, ours, passthrough


def convert_llada_v(hf_dir: str | Path, out: str | Path, progress: bool = True) -> Config:
  """A LLaDA-V folder -> one "mvlad" checkpoint at ``out`` (atomically); returns its config."""
  hf_dir = Path(hf_dir)
  if not hf_dir.is_dir():
    raise CheckpointError(f"Hugging Face folder not found: {hf_dir}")
  config, steps, tensors, ours, passthrough = plan(hf_dir)
  arrays = {path: np.empty(tuple(v.shape), np.dtype(v.dtype)) for path, v in ours.items()}
  split = {p: (e, config.model.vocab_size) for p, e in EXTRA_PATHS.items()} if config.model.extra_vocab_size else {}
  siglip.fill(steps, tensors, arrays, progress, split)
  filled = {s.path for s in steps} | ({e for e, _ in split.values()})
  if "vision/camera_embed" not in filled:
    shape = arrays["vision/camera_embed"].shape
    arrays["vision/camera_embed"][...] = np.random.default_rng(0).normal(0.0, 0.02, shape)
    filled.add("vision/camera_embed")
  unfilled = sorted(set(arrays) - filled)
  if unfilled:
    raise CheckpointError(f"{hf_dir}: the LLaDA-V layout does not provide parameter {unfilled[0]!r}")
  with atomic_directory(out) as tmp:
    save_config(config, tmp / checkpoint.CONFIG_FILE)
    atomic_write_json(tmp / checkpoint.META_FILE, {"kind": "mvlad", "format": checkpoint.FORMAT_VERSION})
    checkpoint.write_state(tmp / checkpoint.STATE_DIR, nest_paths(arrays))
    if passthrough:
      siglip._copy_tensors(tmp / siglip.PASSTHROUGH_FILE, tensors, {k: k for k in passthrough})
  return config


def hf_config_llada_v(config: Config) -> dict:
  """LLaDA-V's llama-style config.json for ``config`` (+ mm_* fields, our vision_config and camera order)."""
  m, v = config.model, config.vision
  rows = m.vocab_size + m.extra_vocab_size
  out = {
      "architectures": ["LLaDAModelLM"], "model_type": "llada", "attention_bias": False, "attention_dropout": 0.0,
      "hidden_act": "silu", "hidden_size": m.d_model, "intermediate_size": m.mlp_hidden_size,
      "num_attention_heads": m.num_heads, "num_hidden_layers": m.num_layers, "num_key_value_heads": m.num_kv_heads,
      "max_position_embeddings": m.max_sequence_length, "rms_norm_eps": m.rms_norm_eps, "rope_theta": m.rope_theta,
      "rope_scaling": None, "tie_word_embeddings": False, "vocab_size": rows, "torch_dtype": m.param_dtype,
      "mask_token_id": m.mask_token_id, "eos_token_id": m.eos_token_id, "bos_token_id": m.bos_token_id,
      "use_cache": False, "mm_projector_type": "mlp2x_gelu", "mm_hidden_size": v.hidden_size,
      "mm_vision_tower": "google/siglip2-so400m-patch14-384", "mm_vision_select_layer": -1,
      "vision_config": siglip_table.hf_vision_config(v, m.param_dtype, use_head=False), CAMERAS_KEY: list(v.cameras),
      FEATURE_LAYER_KEY: v.feature_layer,
  }
  if m.extra_vocab_size:
    out[EXTRA_VOCAB_KEY] = m.extra_vocab_size
  return dict(sorted(out.items()))


def export_llada_v(checkpoint_dir: str | Path, out: str | Path, max_shard_bytes: int = 5 * 1024 ** 3,
                   progress: bool = True) -> None:
  """An "mvlad" checkpoint with vision -> a LLaDA-V folder (safetensors, index when sharded, config.json)."""
  import jax
  from flax import nnx

  from mvlad_jax.convert.jax_to_hf import shard

  checkpoint_dir = Path(checkpoint_dir)
  _, kind = checkpoint.read_meta(checkpoint_dir)
  config, model = checkpoint.load_checkpoint(checkpoint_dir)
  if kind != "mvlad" or getattr(model, "vision", None) is None:
    raise CheckpointError(f"{checkpoint_dir}: not an MVLAD checkpoint with vision (kind {kind!r})")
  model.backbone.merge_lora()
  params = {"/".join(map(str, p)): v for p, v in nnx.to_flat_state(nnx.state(model, nnx.Param))}
  dtype = np.dtype(config.model.param_dtype)
  extra = config.model.extra_vocab_size
  sources, specs = {}, []
  for table, num_layers in tables(config.vision, config.model.num_layers):
    for entry, layer, key in table.hf_keys(num_layers):
      path = table.our_path(entry)
      shape = tuple(params[path].shape)[0 if layer is None else 1:]
      if extra and path in EXTRA_PATHS:
        shape = (shape[0] + extra, shape[1]) if path.endswith("embed") else (shape[0], shape[1] + extra)
      transform = mapping.TRANSFORMS[entry.transform]
      sources[key] = (path, layer, transform, shape)
      specs.append((key, tuple(transform.hf_shape(shape)), dtype))
  sources[CAMERA_EMBED_KEY] = ("vision/camera_embed", None, mapping.SAME, tuple(params["vision/camera_embed"].shape))
  specs.append((CAMERA_EMBED_KEY, sources[CAMERA_EMBED_KEY][3], dtype))
  passthrough_path = checkpoint_dir / siglip.PASSTHROUGH_FILE
  kept = read_header(passthrough_path) if passthrough_path.is_file() else {}
  specs += [(k, info.shape, DTYPES[info.dtype]) for k, info in sorted(kept.items())]

  def produce(key: str) -> np.ndarray:
    bar.update(1)
    if key in kept:
      return read_tensor(kept[key])
    path, layer, transform, shape = sources[key]
    value = np.asarray(jax.device_get(params[path][...]))
    value = value if layer is None else value[layer]
    if extra and path in EXTRA_PATHS:
      rows = np.asarray(jax.device_get(params[EXTRA_PATHS[path]][...])).astype(value.dtype)
      value = np.concatenate([value, rows], axis=0 if path.endswith("embed") else 1)
    return transform.to_hf(value, shape).astype(dtype, copy=False)

  groups = shard(specs, max_shard_bytes)
  names = ([f"model-{i + 1:05d}-of-{len(groups):05d}.safetensors" for i in range(len(groups))]
           if len(groups) > 1 else ["model.safetensors"])
  bar = tqdm(total=len(specs), desc="jax-to-hf", unit="tensor", disable=not progress)
  try:
    with atomic_directory(out) as tmp:
      for name, group in zip(names, groups):
        write_safetensors(tmp / name, group, produce)
      atomic_write_json(tmp / "config.json", hf_config_llada_v(config))
      if len(groups) > 1:
        total = sum(math.prod(s[1]) * np.dtype(s[2]).itemsize for s in specs)
        weight_map = {spec[0]: name for name, group in zip(names, groups) for spec in group}
        atomic_write_json(tmp / "model.safetensors.index.json",
                          {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))})
  finally:
    bar.close()
