"""Typed, frozen configuration for every part of mvlad_jax.

A config file (configs/*.py) is Python that defines ``get_config(arg="") -> Config`` (big_vision style): ``FILE:ARG``
picks a variant (``configs/tiny.py:stage2``). The CLI loads it with ``load_config(path, overrides)`` where overrides are
dotted ``key=value`` strings (``model.num_layers=2``). Unknown keys, values of the wrong type and choices outside a
field's ``Literal`` are errors that name the key, all raised at load (config_checks.py). Sections follow the data
path: data -> vision/model/lora/action -> train -> decode -> eval.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import inspect
import json
import typing
from pathlib import Path
from typing import Any, Literal, Optional

from mvlad_jax import config_checks
from mvlad_jax.errors import ConfigError
from mvlad_jax.fileio import atomic_write_json, read_json

# The choices of the enum-like fields; config_checks.check_config refuses any other value at load time.
Dtype = Literal["float32", "bfloat16", "float16"]
Remat = Literal["none", "full", "dots_saveable", "dots_with_no_batch_dims_saveable"]
Attention = Literal["xla", "cudnn", "splash"]  # xla (einsum) | cudnn (GPU) | splash (Pallas, TPU)
LoRATarget = Literal["q_proj", "k_proj", "v_proj", "attn_out", "ff_proj", "up_proj", "ff_out"]
ActionMode = Literal["waypoint", "displacement"]  # the paper: waypoint; its ablation: displacement
EmbeddingScale, EgoState = Literal["text_rows", "none"], Literal["text", "digits", "embed"]
TrainableGroup = Literal["action_rows", "backbone", "vision", "projector", "camera_embed", "ego_encoder"]
LossBalance = Literal["joint", "per_modality"]
Policy = Literal["action_priority", "global_confidence", "semi_ar"]
Schedule = Literal["fixed", "threshold"]  # fixed (tokens per step from LLaDA's schedule) | threshold (Fast-dLLM)
Readout = Literal["code", "centroid"]


# ----------------------------------------------------------------------------------------------------------------------
# Model sections


@dataclasses.dataclass(frozen=True)
class LLaDAConfig:
  """The LLaDA bidirectional transformer (defaults: LLaDA-8B, ../shared/reference/llada.md)."""

  vocab_size: int = 126464  # text vocabulary (embedding_size in HF config)
  d_model: int = 4096
  num_layers: int = 32
  num_heads: int = 32
  num_kv_heads: int = 32
  mlp_hidden_size: int = 12288
  rope_theta: float = 500000.0
  rms_norm_eps: float = 1e-5
  max_sequence_length: int = 4096
  # Rows appended after the text vocabulary in the embedding and output head (the action tokens).
  extra_vocab_size: int = 0
  mask_token_id: int = 126336
  eos_token_id: int = 126081
  bos_token_id: int = 126080
  param_dtype: Dtype = "bfloat16"  # storage dtype of base weights
  compute_dtype: Dtype = "bfloat16"  # matmul dtype; norms, softmax and logits are always float32
  scan_layers: bool = True
  remat: Remat = "full"
  attention: Attention = "xla"
  # xla attention runs queries in blocks of this many (0 = all at once): the [heads, block, keys] scores of a block
  # stay in cache (about 2x faster at 1,024 tokens on CPU) and only one block's scores is live at a time.
  attention_query_chunk: int = 256

  @property
  def head_dim(self) -> int:
    return self.d_model // self.num_heads


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
  """Low-rank adapters on the backbone's projections (paper: r = 256)."""

  enabled: bool = False
  rank: int = 256
  alpha: float = 256.0
  targets: tuple[LoRATarget, ...] = ("q_proj", "k_proj", "v_proj", "attn_out", "ff_proj", "up_proj", "ff_out")
  dtype: Dtype = "float32"  # LoRA weights are trained in fp32


@dataclasses.dataclass(frozen=True)
class VisionConfig:
  """SigLIP vision tower + mlp2x_gelu projector (defaults: siglip2-so400m-patch14-384 as LLaDA-V uses it)."""

  enabled: bool = True
  image_size: int = 384
  patch_size: int = 14
  num_channels: int = 3
  hidden_size: int = 1152
  intermediate_size: int = 4304
  num_layers: int = 27
  num_heads: int = 16
  layer_norm_eps: float = 1e-6
  # Which features feed the projector: -1 = last layer after post-layernorm; k >= 1 = output of layer k before the
  # post-layernorm (LLaDA-V uses layer 26 of 27).
  feature_layer: int = 26
  pool: int = 2  # average-pool window over the patch grid (1 = none); 27x27 -> 14x14 (ceil) at 384 px
  cameras: tuple[str, ...] = (
      "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
  projector_hidden_size: int = 4096  # mlp2x_gelu: Linear(hidden -> proj_hidden), GELU, Linear(-> d_model)
  param_dtype: Dtype = "bfloat16"
  compute_dtype: Dtype = "bfloat16"
  remat: Remat = "full"


@dataclasses.dataclass(frozen=True)
class ActionConfig:
  """Discrete action tokens: a K-Means codebook of ego-frame waypoints (paper N = 256)."""

  num_codes: int = 256
  num_waypoints: int = 6  # N_a, 0.5 s apart (3 s horizon)
  mode: ActionMode = "waypoint"
  codebook_path: str = ""  # CODEBOOK.npz from `mvlad codebook build`
  # The synthetic world's codebook is fitted on the train futures and their left-right mirror images and made exactly
  # symmetric about the heading (actions.codebook.symmetrize; beyond the paper); `codebook build --mirror` likewise.
  codebook_mirror: bool = False
  embedding_path: str = ""  # E.npz from `mvlad codebook embed`; "" = random init of the action rows
  # How E's rows are scaled when they replace the fresh action rows (after init and init_checkpoint, before step 1):
  # text_rows = shifted and scaled so their entries have the mean and std of the (frozen) text embedding rows, which
  # the backbone was trained to read; none = as trained (E's scale is arbitrary: its losses are scale-free or
  # set by the decoder, so raw rows can be orders of magnitude off the text rows).
  embedding_scale: EmbeddingScale = "text_rows"
  # Also start the output rows (the action head's columns) from E, scaled to the text head's statistics; False = the
  # head's random init.
  output_rows_from_embeddings: bool = False
  embed_dim: int = 0  # geometry-aware embedding pre-training (actions/embed_train.py) from here on; 0 = d_model
  embed_steps: int = 2000
  embed_batch_size: int = 512
  embed_lr: float = 3e-3
  soft_topk_start: int = 16
  soft_topk_end: int = 1
  soft_tau: float = 0.5  # metres
  contrastive_tau: float = 0.1
  loss_weights: tuple[float, float, float] = (1.0, 1.0, 0.1)  # recon, geom, contra


# ----------------------------------------------------------------------------------------------------------------------
# Data


@dataclasses.dataclass(frozen=True)
class DataConfig:
  """Prepared nuScenes (+ Nu-X, nuScenes-QA) data and the fixed sequence shapes."""

  prepared_dir: str = ""  # output of `mvlad data prepare`
  nuscenes_root: str = ""
  version: str = "v1.0-trainval"
  train_split: str = "train"
  eval_split: str = "val"
  tokenizer_dir: str = ""  # a local Hugging Face tokenizer folder (LLaDA's, or one trained by the tests/demo)
  nux_dir: str = ""  # folder with Nu_X_{train,val}.json
  qa_dir: str = ""  # folder with NuScenes_{train,val}_questions.json
  past_steps: int = 4  # 2 s of history
  future_steps: int = 6  # 3 s of future
  max_instruction_tokens: int = 96
  max_reasoning_tokens: int = 64
  use_images: bool = True
  image_size: int = 384  # images resized to image_size x image_size
  num_workers: int = 0
  prefetch: int = 2
  shuffle_seed: int = 0
  max_boxes: int = 64  # GT agent boxes kept per time step (nearest first) for the collision metric
  # Training uses only keyframes with all future steps valid (the rest are counted); evaluation may keep them all.
  require_full_future: bool = True
  use_qa: bool = True  # stage 2 mixes nuScenes-QA samples (task 1) in when the prepared split has them
  # The stage-2 mix: nuScenes-QA questions per drive keyframe (the first ones of each, in file order); 0 = every one
  # (real nuScenes-QA has ~13 a keyframe: stage 2 would be ~93% QA and starve the planning and Nu-X targets).
  max_qa_per_keyframe: int = 1
  synth_if_missing: bool = False  # a synthetic world when prepared_dir is missing (tiny configs, demo, tests)
  synth_scenes: int = 40
  synth_seed: int = 0
  synth_cache_dir: str = ""  # "" = $MVLAD_CACHE or ~/.cache/mvlad_jax
  # How the ego state (command, speed, acceleration, yaw rate, past waypoints) reaches the model: "text" (decimal
  # text cut by the tokenizer: the paper's), "digits" (one token per digit, sign and point; the in-process tokenizer
  # splits digits) or "embed" (beyond the paper: a float vector with a validity mask through models/ego_encoder.py).
  ego_state: EgoState = "text"
  ego_slots: int = 4  # embed: instruction positions the encoder writes
  ego_features: int = 0  # embed: length of the ego vector; 0 = sequences.ego_vector's (6 + 2 * past_steps)
  ego_hidden: int = 128  # embed: the encoder MLP's width
  route_input: bool = False  # embed, beyond the paper: the ego vector holds the route ahead (data/route.py)
  ego_history_dropout: float = 0.0  # embed, training, beyond the paper: P(past motion masked); train/step.py
  route_perturbation: float = 0.0  # route_input, training, beyond the paper: P(moved off the route); train/step.py
  route_perturbation_m: float = 2.0  # its largest sideways offset (m)
  route_perturbation_deg: float = 5.0  # and heading error (degrees)
  oversample_hard: int = 0  # training, beyond the paper: extra copies of the keyframes CV plans worst (pipeline.py)


# ----------------------------------------------------------------------------------------------------------------------
# Training, sharding, decoding


@dataclasses.dataclass(frozen=True)
class MeshConfig:
  """Device mesh and the logical-to-mesh axis rules (the model only ever names logical axes)."""

  # Sizes of the (data, fsdp, tensor) axes; -1 = all remaining devices.
  shape: tuple[int, ...] = (-1, 1, 1)
  axis_names: tuple[str, ...] = ("data", "fsdp", "tensor")
  logical_axis_rules: tuple[tuple[str, Optional[str]], ...] = (
      ("batch", "data"),
      ("activation_length", None),
      ("vocab", "tensor"),
      ("embed", "fsdp"),
      ("mlp", "tensor"),
      ("heads", "tensor"),
      ("kv", None),
      ("layers", None),
      ("lora", None),  # the rank of a LoRA factor that also has an "embed" dim (that dim takes "fsdp")
      ("lora_rank", "fsdp"),  # the rank of one without (B of q/k/v/ff_proj/up_proj, A of attn_out/ff_out)
      ("vision_embed", "fsdp"),
      ("vision_mlp", "tensor"),
      ("vision_heads", "tensor"),
      ("cameras", None),
      ("ego_features", None),  # the ego encoder (models/ego_encoder.py): small, replicated
      ("ego_hidden", None),
  )


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  stage: int = 1  # 1: action-centric warm-up (no reasoning); 2: joint VLA
  steps: int = 1000
  epochs: int = 0  # > 0 overrides steps with epochs * (drive keyframes // global batch); QA shares those steps
  global_batch_size: int = 32
  grad_accum_steps: int = 1
  learning_rate: float = 2e-4
  warmup_steps: int = 50
  end_learning_rate_ratio: float = 0.1
  weight_decay: float = 0.0
  grad_clip_norm: float = 1.0
  adam_b1: float = 0.9
  adam_b2: float = 0.999
  mask_eps: float = 1e-3  # p_mask = (1 - eps) t + eps
  # What trains besides LoRA: any of action_rows, projector, vision, backbone, camera_embed.
  trainable: tuple[TrainableGroup, ...] = ("action_rows", "projector", "camera_embed")
  init_checkpoint: str = ""  # converted backbone/vision checkpoint to start from ("" = random init)
  checkpoint_every: int = 500
  keep_checkpoints: int = 3
  log_every: int = 10
  seed: int = 0
  tensorboard: bool = True
  # Training signal on the action slot (beyond the paper; docs/benchmarks.md "Real trajectories" measures them).
  # action_soft_tau > 0: geometry-aware soft targets, q_j proportional to exp(-|c_j - c_true| / tau) over the codes
  # (tau in metres, distances between codebook centroids) instead of the one-hot code; 0 = one-hot (the paper).
  action_soft_tau: float = 0.0
  # "joint" (LLaDA: one normalisation over all N_a + R targets of a sample) or "per_modality" (the action and the
  # reasoning losses are each normalised over their own targets and summed: the plan keeps its weight in stage 2).
  loss_balance: LossBalance = "joint"
  # > 0 (beyond the paper; for a random-init tower): a fresh stage-1 run first trains the vision tower this many steps
  # as a regressor of the future from the cameras and the ego state (mvlad_jax/train/vision_warmup.py).
  vision_warmup_steps: int = 0
  ema_decay: float = 0.0  # > 0: evaluate/export a moving average of the weights (beyond the paper; optimizer.py)


@dataclasses.dataclass(frozen=True)
class DecodeConfig:
  policy: Policy = "action_priority"
  steps: int = 16  # denoising steps over all target positions
  # Steps reserved for the actions under action_priority: 0 = one per action token (the default, every stage: the
  # most confident action is fixed first, each seeing those already fixed); -1 = a share of `steps` proportional to
  # the actions' share of the targets (with stage 2's 6 + 128 targets and 32 steps: 1 step, all six at once).
  action_steps: int = 0
  block_length: int = 32  # semi_ar only
  schedule: Schedule = "fixed"
  threshold: float = 0.9
  temperature: float = 0.0  # 0 = greedy; > 0 = Gumbel-max with this temperature
  plan_only: bool = False  # stop when the actions are complete
  prefix_cache: bool = False  # reuse the condition's keys/values across steps (approximate)
  prefix_cache_refresh: bool = True  # recompute the cached keys/values when a stage (block) begins (Fast-dLLM)
  batch_size: int = 8
  # How a committed action position becomes a waypoint: "code" (its code's centroid: the paper) or "centroid" (beyond
  # the paper: the probability-weighted mean of the centroids under the code distribution it was committed with).
  action_readout: Readout = "code"


# ----------------------------------------------------------------------------------------------------------------------
# The whole


@dataclasses.dataclass(frozen=True)
class Config:
  name: str = "mvlad"
  model: LLaDAConfig = LLaDAConfig()
  lora: LoRAConfig = LoRAConfig()
  vision: VisionConfig = VisionConfig()
  action: ActionConfig = ActionConfig()
  data: DataConfig = DataConfig()
  mesh: MeshConfig = MeshConfig()
  train: TrainConfig = TrainConfig()
  decode: DecodeConfig = DecodeConfig()


# ----------------------------------------------------------------------------------------------------------------------
# Loading, overriding, serialising


def load_config(path: str | Path, overrides: typing.Sequence[str] = ()) -> Config:
  """Loads ``FILE.py[:ARG]`` (or a recorded config.json, or a run's folder), applies dotted ``key=value`` overrides
  and checks every value once (config_checks.check_config)."""
  path, arg = split_variant(path)
  if path.is_dir() and (path / "config.json").is_file():  # a run's or a checkpoint's folder: its recorded config
    path = path / "config.json"
  if not path.is_file():
    raise ConfigError(f"config file not found: {path}")
  config = read_config_json(path) if path.suffix == ".json" else config_from_file(path, arg)
  config = apply_overrides(config, overrides)
  config_checks.check_local_paths(config)
  config_checks.check_values(config)
  config_checks.check_config(config, str(path) + (f":{arg}" if arg else ""))
  return config


def split_variant(path: str | Path) -> tuple[Path, str]:
  """``configs/tiny.py:stage2`` -> (configs/tiny.py, "stage2"); a path without ``.py:ARG`` -> (path, "")."""
  head, sep, arg = str(path).rpartition(":")
  return (Path(head), arg.strip()) if sep and head.endswith(".py") else (Path(path), "")


def config_from_file(path: str | Path, arg: str = "") -> Config:
  """``get_config(arg)`` of a Python config file (``get_config()`` when ``arg`` is empty), not yet checked: config
  files build on one another with it (configs/demo.py on configs/tiny.py)."""
  path = Path(path)
  spec = importlib.util.spec_from_file_location(f"_mvlad_config_{path.stem}", path)
  module = importlib.util.module_from_spec(spec)
  try:
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
      raise ConfigError(f"{path}: defines no get_config()")
    if arg and not inspect.signature(module.get_config).parameters:
      raise ConfigError(f"{path}: defines no variants (its get_config() takes no argument), got ':{arg}'")
    config = module.get_config(arg) if arg else module.get_config()
  except ConfigError:
    raise
  except Exception as e:  # a config file is user code: report where it failed
    raise ConfigError(f"{path}: {type(e).__name__}: {e}") from e
  if not isinstance(config, Config):
    raise ConfigError(f"{path}: get_config() returned {type(config).__name__}, not mvlad_jax.config.Config")
  return config


def apply_overrides(config: Config, overrides: typing.Sequence[str]) -> Config:
  for item in overrides:
    if "=" not in item:
      raise ConfigError(f"override {item!r} is not key=value")
    key, raw = item.split("=", 1)
    config = replace_path(config, key.strip(), raw)
  return config


def replace_path(obj: Any, dotted: str, raw: Any, _prefix: str = "") -> Any:
  """Returns ``obj`` with the field at ``dotted`` set to ``raw`` (a string is parsed by the field's type)."""
  head, _, rest = dotted.partition(".")
  full = _prefix + head
  fields = {f.name for f in dataclasses.fields(obj)}
  if head not in fields:
    raise ConfigError(f"unknown config key {_prefix + dotted!r} (known in {type(obj).__name__}: {', '.join(sorted(fields))})")
  current = getattr(obj, head)
  if rest:
    if not dataclasses.is_dataclass(current):
      raise ConfigError(f"config key {full!r} is a value, not a section; cannot set {_prefix + dotted!r}")
    value = replace_path(current, rest, raw, full + ".")
  else:
    if dataclasses.is_dataclass(current):
      raise ConfigError(f"config key {full!r} is a section; set one of its fields")
    value = config_checks.coerce(raw, typing.get_type_hints(type(obj))[head], full)
  return dataclasses.replace(obj, **{head: value})


def to_dict(config: Any) -> dict:
  """A JSON-serialisable dict of a config (tuples become lists)."""
  return json.loads(json.dumps(dataclasses.asdict(config)))


def from_dict(cls: type, data: dict, where: str = "config") -> Any:
  """Builds a config dataclass from ``to_dict`` output; unknown keys and wrong types are errors."""
  if not isinstance(data, dict):
    raise ConfigError(f"{where}: expected an object, got {type(data).__name__}")
  hints = typing.get_type_hints(cls)
  kwargs = {}
  for key, value in data.items():
    if config_checks.is_retired(cls.__name__, key, value, f"{where}.{key}"):
      continue
    if key not in hints:
      raise ConfigError(f"{where}: unknown config key {key!r} in {cls.__name__}")
    hint = hints[key]
    kwargs[key] = (from_dict(hint, value, f"{where}.{key}") if dataclasses.is_dataclass(hint)
                   else config_checks.from_json_value(value, hint, f"{where}.{key}"))
  return config_checks.with_new_axis_rules(cls(**kwargs), MeshConfig()) if cls is MeshConfig else cls(**kwargs)


def save_config(config: Config, path: str | Path) -> None:
  atomic_write_json(path, to_dict(config))


def read_config_json(path: str | Path) -> Config:
  return from_dict(Config, read_json(path, "config", ConfigError), str(path))
