"""LLaDA-V folder <-> one MVLAD checkpoint (kind "mvlad"): llama-style backbone + SigLIP tower + mlp2x_gelu projector.

Import (``plan``): the backbone follows mapping.LLAMA_BACKBONE (under our ``backbone/``), the tower
``model.vision_tower.vision_tower.vision_model.*`` and projector ``model.mm_projector.{0,2}.*`` follow siglip.py's
tables (under ``vision/tower`` and ``vision/projector``). The vision config comes from the tensor shapes plus
config.json's ``vision_config`` when present (our exports write one), else SigLIP-so400m's heads / image size.
``vision.feature_layer`` = the number of tower layers stored: LLaDA-V drops SigLIP's last layer and feeds the output
of the remaining last one, before the post-layernorm, to the projector. The per-camera embedding is ours: read from
``model.mvlad_camera_embed`` when present (our exports), else initialised N(0, 0.02) with seed 0. Tensors of LLaDA-V
our model does not use (``model.image_newline`` for anyres tiling) are carried byte for byte (engine.PASSTHROUGH_FILE)
and written back on export.

Export (``export_plan``): LoRA merged, every tensor in the backbone's dtype, extra (action) rows appended to
embed_tokens / lm_head and counted by hf_config.EXTRA_VOCAB_KEY as the backbone's exporter does; llama-style
config.json with LLaDA-V's mm_* fields, our vision_config, camera order and feature layer (``mvlad_cameras``,
``mvlad_feature_layer``; import reads them back, LLaDA-V's own files lack them). HF -> ours -> HF is bit-identical.

The ego-state encoder (``data.ego_state`` "embed", models/ego_encoder.py; beyond the paper) is ours too: its four
arrays go out as ``model.mvlad_ego_encoder.{w1,b1,w2,b2}`` (as stored, [in, out]) and its shape settings as
``mvlad_ego_encoder`` in config.json (slots, features, hidden, and the instruction length and past steps that say
where its vectors go and what it reads); import restores both (data.ego_state "embed").
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from mvlad_jax.config import ActionConfig, Config, DataConfig, LoRAConfig, VisionConfig
from mvlad_jax.convert import engine, llada, mapping, siglip
from mvlad_jax.convert.hf_config import EXTRA_VOCAB_KEY, llada_config_from_hf, read_hf_config
from mvlad_jax.convert.mapping import Entry, Table
from mvlad_jax.data.sequences import ego_vector_size
from mvlad_jax.errors import CheckpointError, ConfigError

KIND = "mvlad"
CAMERA_EMBED_KEY = "model.mvlad_camera_embed"
CAMERAS_KEY = "mvlad_cameras"
FEATURE_LAYER_KEY = "mvlad_feature_layer"  # our VisionConfig.feature_layer; absent in LLaDA-V's own files
EGO_KEY = "mvlad_ego_encoder"  # config.json: the ego encoder's settings (our exports with data.ego_state "embed")
PASSTHROUGH = ("model.image_newline",)
BACKBONE = dataclasses.replace(mapping.LLAMA_BACKBONE, prefix="backbone")
CAMERAS = Table(name="mvlad_cameras", detect=CAMERA_EMBED_KEY, prefix="vision",
                entries=(Entry("camera_embed", CAMERA_EMBED_KEY, "same"),))
EGO_ENCODER = Table(name="mvlad_ego_encoder", detect="model.mvlad_ego_encoder.w1", prefix="ego_encoder",
                    entries=tuple(Entry(name, f"model.mvlad_ego_encoder.{name}", "same")
                                  for name in ("w1", "b1", "w2", "b2")))
EGO_SETTINGS = {"slots": "ego_slots", "features": "ego_features", "hidden": "ego_hidden",
                "instruction_tokens": "max_instruction_tokens", "past_steps": "past_steps",
                "route_input": "route_input"}  # EGO_KEY -> DataConfig; route_input 0/1, absent in exports before it


def tables(config: Config, cameras: bool = True) -> list[tuple[Table, int]]:
  tower, projector = siglip.llada_v_vision_tables()
  return [(BACKBONE, config.model.num_layers), (tower, config.vision.num_layers), (projector, 0)] + (
      [(CAMERAS, 0)] if cameras else []) + ([(EGO_ENCODER, 0)] if config.data.ego_state == "embed" else [])


def ego_data_config(hf: dict, where: str):
  """The DataConfig an export's ``mvlad_ego_encoder`` settings describe (the default one without them)."""
  settings = hf.get(EGO_KEY)
  if settings is None:
    return DataConfig()
  if isinstance(settings, dict):
    settings = {"route_input": 0, **settings}
  if not isinstance(settings, dict) or set(settings) != set(EGO_SETTINGS) or not all(
      isinstance(v, int) and v >= 0 for v in settings.values()) or settings["route_input"] not in (0, 1):
    raise CheckpointError(f"{where}: {EGO_KEY} must hold the integers {', '.join(EGO_SETTINGS)}, got {settings!r}")
  try:
    values = {EGO_SETTINGS[k]: v for k, v in settings.items()}
    return DataConfig(ego_state="embed", **{**values, "route_input": bool(values["route_input"])})
  except ConfigError as e:
    raise CheckpointError(f"{where}: {EGO_KEY}: {e}") from None


def plan(hf_dir: Path) -> engine.ImportPlan:
  """Checks a LLaDA-V folder; returns what to write."""
  hf = read_hf_config(engine.hf_folder(hf_dir))
  where = str(hf_dir / "config.json")
  tensors = engine.tensor_table(hf_dir)
  prefix = siglip.LLADA_V_TOWER_PREFIX
  if prefix + siglip.PATCH_KEY not in tensors:
    raise CheckpointError(f"{hf_dir}: not a LLaDA-V folder (no {prefix + siglip.PATCH_KEY!r})")
  model_config, extra = llada_config_from_hf(hf, "llama", where)
  shapes = {k: v.shape for k, v in tensors.items()}
  vision = siglip.vision_config_from_hf(hf.get("vision_config") or {}, shapes, prefix, where=where)
  projector_key = siglip.LLADA_V_PROJECTOR_PREFIX + "0.weight"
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
                  action=action, data=ego_data_config(hf, where))
  has_cameras = CAMERA_EMBED_KEY in tensors
  table_list = tables(config, has_cameras)
  expected = {key for table, n in table_list for _, _, key in table.hf_keys(n)}
  passthrough = [k for k in PASSTHROUGH if k in tensors]
  passthrough += siglip.tower_passthrough_keys(tensors, prefix, vision.num_layers)
  engine.check_keys(tensors, expected, str(hf_dir), known=set(passthrough),
                    note=f"; the tower has {vision.num_layers} layers, config.json says {model_config.num_layers} "
                         "backbone layers")
  engine.check_dtypes(tensors, expected, model_config.param_dtype)
  ours = engine.abstract_params(config, KIND)
  steps = engine.plan(table_list, ours, str(hf_dir), tensors, llada.extra_rows(config.model, "backbone/"))
  camera_init = lambda shape, dtype: np.random.default_rng(0).normal(0.0, 0.02, shape).astype(dtype)  # noqa: E731
  return engine.ImportPlan(config, KIND, steps, tensors, ours,
                           generated={} if has_cameras else {"vision/camera_embed": camera_init},
                           passthrough={k: k for k in passthrough})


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
      "vision_config": siglip.hf_vision_config(v, m.param_dtype, use_head=False), CAMERAS_KEY: list(v.cameras),
      FEATURE_LAYER_KEY: v.feature_layer,
  }
  if m.extra_vocab_size:
    out[EXTRA_VOCAB_KEY] = m.extra_vocab_size
  if config.data.ego_state == "embed":
    d = dataclasses.replace(config.data, ego_features=config.data.ego_features or ego_vector_size(
        config.data.past_steps, config.data.route_input))  # models.mvlad.ego_feature_count
    out[EGO_KEY] = {key: int(getattr(d, field)) for key, field in EGO_SETTINGS.items()}
  return dict(sorted(out.items()))


def export_plan(source: engine.Source) -> tuple[list[engine.Step], dict, str]:
  """(steps, config.json, dtype) of a LLaDA-V folder for an "mvlad" checkpoint with vision."""
  config = source.config
  if not config.vision.enabled:
    raise CheckpointError(f"{source.dir}: not an MVLAD checkpoint with vision (kind {KIND!r})")
  steps = engine.plan(tables(config), source.params, str(source.dir),
                      extra=llada.extra_rows(config.model, "backbone/"))
  return steps, hf_config_llada_v(config), config.model.param_dtype
