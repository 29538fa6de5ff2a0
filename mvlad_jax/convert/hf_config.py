"""Hugging Face config.json <-> LLaDAConfig, for both LLaDA layouts.

The original layout (GSAI-ML/LLaDA-8B-Instruct) names fields OLMo-style (d_model, n_layers, mlp_hidden_size,
embedding_size); LLaDA-V's llama-style files use hidden_size, num_hidden_layers, intermediate_size. Features LLaDA-8B
does not use (biases, tied weights, ALiBi, logit scaling, non-RMS norms, other activations) are refused, naming the
field, rather than converted wrongly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mvlad_jax.config import LLaDAConfig
from mvlad_jax.errors import CheckpointError
from mvlad_jax.fileio import read_json

# Our key for extra (action) rows that jax_to_hf appends to wte / ff_out; absent in plain LLaDA files.
EXTRA_VOCAB_KEY = "mvlad_extra_vocab_size"

DTYPES = {"bfloat16": "bfloat16", "float32": "float32", "float16": "float16"}

# Field names per layout: our LLaDAConfig field -> HF key (first present wins).
_FIELDS = {
    "llada": {
        "d_model": ("d_model",), "num_layers": ("n_layers",), "num_heads": ("n_heads",),
        "num_kv_heads": ("n_kv_heads", "n_heads"), "mlp_hidden_size": ("mlp_hidden_size",),
        "vocab_size": ("embedding_size", "vocab_size"), "max_sequence_length": ("max_sequence_length",),
    },
    "llama": {
        "d_model": ("hidden_size",), "num_layers": ("num_hidden_layers",), "num_heads": ("num_attention_heads",),
        "num_kv_heads": ("num_key_value_heads", "num_attention_heads"), "mlp_hidden_size": ("intermediate_size",),
        "vocab_size": ("vocab_size",), "max_sequence_length": ("max_position_embeddings",),
    },
}

# Original-layout fields whose value must be this for LLaDA's math (None: must be absent or null/false).
_REQUIRED_LLADA = {
    "block_type": "llama", "activation_type": "silu", "layer_norm_type": "rms", "include_bias": False,
    "weight_tying": False, "alibi": False, "scale_logits": False, "attention_layer_norm": False, "rope": True,
    "input_emb_norm": False, "include_qkv_bias": False,
}
_REQUIRED_LLAMA = {"hidden_act": "silu", "tie_word_embeddings": False, "attention_bias": False, "mlp_bias": False,
                   "rope_scaling": None}

# Fields a config.json must state because LLaDA-8B's value (what we would assume) differs from the default of the
# code that would otherwise read the file: LLaDA's configuration_llada.py (OLMo's ModelConfig) for the original
# layout, transformers' LlamaConfig for the llama layout. Field -> (LLaDA-8B's value, that code's default).
_MUST_STATE_LLADA = {
    "rope_theta": (500000.0, 10000.0), "layer_norm_type": ("rms", "default (LayerNorm)"),
    "weight_tying": (False, True), "include_bias": (False, True), "block_type": ("llama", "sequential"),
    "activation_type": ("silu", "swiglu"), "rope": (True, False),
}
_MUST_STATE_LLAMA = {"rope_theta": (500000.0, 10000.0), "rms_norm_eps": (1e-5, 1e-6)}


def read_hf_config(hf_dir: Path) -> dict[str, Any]:
  path = Path(hf_dir) / "config.json"
  return read_json(path, "Hugging Face config.json", CheckpointError,
                   missing=f"{path}: not found (a Hugging Face folder needs config.json)")


def llada_config_from_hf(hf: dict[str, Any], layout: str, where: str) -> tuple[LLaDAConfig, int]:
  """Returns (LLaDAConfig, extra_vocab_size); ``vocab_size`` is the text rows (embedding rows minus extra rows)."""
  # A config.json that leaves out a field whose default differs between LLaDA-8B and the official code is refused:
  # filling in LLaDA-8B's value would silently build another model than the official code builds from the same file.
  rope = hf.get("rope_parameters") or {}  # transformers 5 moved rope_theta here
  for key, (ours, official) in (_MUST_STATE_LLADA if layout == "llada" else _MUST_STATE_LLAMA).items():
    if hf.get(key) is None and not (key == "rope_theta" and rope.get("rope_theta") is not None):
      raise CheckpointError(f"{where}: config.json has no {key!r}, whose default differs between LLaDA-8B ({ours!r}) "
                            f"and the official modeling code ({official!r}); add it to config.json")
  required = _REQUIRED_LLADA if layout == "llada" else _REQUIRED_LLAMA
  for key, want in required.items():
    if key in hf and hf[key] != want and not (want in (False, None) and not hf[key]):
      raise CheckpointError(f"{where}: {key}={hf[key]!r} is not supported (LLaDA uses {want!r})")
  values: dict[str, Any] = {}
  for field, keys in _FIELDS[layout].items():
    key = next((k for k in keys if hf.get(k) is not None), None)
    if key is None:
      raise CheckpointError(f"{where}: missing {keys[0]!r}")
    value = hf[key]
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
      raise CheckpointError(f"{where}: {key} must be a positive integer, got {value!r}")
    values[field] = value
  if rope.get("rope_type", "default") != "default":
    raise CheckpointError(f"{where}: rope_parameters.rope_type={rope['rope_type']!r} is not supported (default)")
  for field, key, source in (("rope_theta", "rope_theta", {**rope, **hf}), ("rms_norm_eps", "rms_norm_eps", hf)):
    if source.get(key) is not None:
      if not isinstance(source[key], (int, float)) or isinstance(source[key], bool):
        raise CheckpointError(f"{where}: {key} must be a number, got {source[key]!r}")
      values[field] = float(source[key])
  head_dim = hf.get("head_dim")
  if head_dim is not None and head_dim * values["num_heads"] != values["d_model"]:
    raise CheckpointError(f"{where}: head_dim={head_dim} is not d_model / num_heads = "
                          f"{values['d_model']} / {values['num_heads']}")
  extra = int(hf.get(EXTRA_VOCAB_KEY, 0) or 0)
  values["vocab_size"] -= extra
  if values["vocab_size"] <= 0:
    raise CheckpointError(f"{where}: {EXTRA_VOCAB_KEY}={extra} leaves no text vocabulary")
  # Special ids only when they are real rows (LLaDA-V's config names a llama bos id 128000 outside the vocabulary).
  for field in ("mask_token_id", "eos_token_id", "bos_token_id"):
    value = hf.get(field)
    if isinstance(value, int) and 0 <= value < values["vocab_size"]:
      values[field] = value
  dtype = hf.get("torch_dtype", hf.get("dtype", "float32"))
  if dtype not in DTYPES:
    raise CheckpointError(f"{where}: torch_dtype {dtype!r} is not supported ({', '.join(DTYPES)})")
  values["param_dtype"] = DTYPES[dtype]
  values["compute_dtype"] = "float32" if dtype == "float32" else "bfloat16"
  values["extra_vocab_size"] = extra
  try:
    return LLaDAConfig(**values), extra
  except TypeError as e:
    raise CheckpointError(f"{where}: {e}") from None


# The original LLaDA-8B-Instruct config.json with the shape fields filled in by hf_config_from_llada.
_LLADA_TEMPLATE: dict[str, Any] = {
    "activation_type": "silu", "alibi": False, "alibi_bias_max": 8.0, "architectures": ["LLaDAModelLM"],
    "attention_dropout": 0.0, "attention_layer_norm": False, "attention_layer_norm_with_affine": True,
    "auto_map": {"AutoConfig": "configuration_llada.LLaDAConfig", "AutoModel": "modeling_llada.LLaDAModelLM",
                 "AutoModelForCausalLM": "modeling_llada.LLaDAModelLM"},
    "bias_for_layer_norm": False, "block_group_size": 1, "block_type": "llama", "embedding_dropout": 0.0,
    "flash_attention": False, "include_bias": False, "include_qkv_bias": False, "init_cutoff_factor": None,
    "init_device": "meta", "init_fn": "mitchell", "init_std": 0.02, "input_emb_norm": False, "layer_norm_type": "rms",
    "layer_norm_with_affine": True, "mlp_ratio": 4, "model_type": "llada", "multi_query_attention": None,
    "precision": "amp_bf16", "residual_dropout": 0.0, "rope": True, "rope_full_precision": True,
    "scale_logits": False, "use_cache": False, "weight_tying": False,
}


def hf_config_from_llada(config: LLaDAConfig, dtype: str) -> dict[str, Any]:
  """The original-layout config.json for ``config``; extra rows are counted in embedding_size and named by
  EXTRA_VOCAB_KEY so hf_to_jax splits them off again."""
  rows = config.vocab_size + config.extra_vocab_size
  out = {**_LLADA_TEMPLATE,
         "d_model": config.d_model, "n_layers": config.num_layers, "n_heads": config.num_heads,
         "n_kv_heads": config.num_kv_heads, "mlp_hidden_size": config.mlp_hidden_size, "embedding_size": rows,
         "vocab_size": rows, "max_sequence_length": config.max_sequence_length, "rope_theta": config.rope_theta,
         "rms_norm_eps": config.rms_norm_eps, "mask_token_id": config.mask_token_id,
         "eos_token_id": config.eos_token_id, "pad_token_id": config.eos_token_id, "bos_token_id": config.bos_token_id,
         "torch_dtype": dtype}
  if config.extra_vocab_size:
    out[EXTRA_VOCAB_KEY] = config.extra_vocab_size
  return dict(sorted(out.items()))
