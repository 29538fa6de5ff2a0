"""Tiny random Hugging Face LLaDA folders in both layouts, written the way the real ones are laid out.

Key names are spelled out here (from ../shared/data/reasoning-diffusion/LLaDA-8B-Instruct and
../shared/data/LLaDA-V/train/llada_v_prepare/files), independently of mvlad_jax.convert.mapping.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from transformers import LlamaConfig, LlamaForCausalLM

SHAPE = dict(vocab=80, d_model=32, layers=2, heads=4, kv_heads=4, mlp=48)

# llama-style name -> original LLaDA name, per block and top level.
BLOCK_RENAME = {
    "input_layernorm.weight": "attn_norm.weight", "self_attn.q_proj.weight": "q_proj.weight",
    "self_attn.k_proj.weight": "k_proj.weight", "self_attn.v_proj.weight": "v_proj.weight",
    "self_attn.o_proj.weight": "attn_out.weight", "post_attention_layernorm.weight": "ff_norm.weight",
    "mlp.gate_proj.weight": "ff_proj.weight", "mlp.up_proj.weight": "up_proj.weight",
    "mlp.down_proj.weight": "ff_out.weight",
}
TOP_RENAME = {"model.embed_tokens.weight": "model.transformer.wte.weight", "model.norm.weight":
              "model.transformer.ln_f.weight", "lm_head.weight": "model.transformer.ff_out.weight"}


def llada_key(llama_key: str) -> str:
  if llama_key in TOP_RENAME:
    return TOP_RENAME[llama_key]
  _, _, layer, rest = llama_key.split(".", 3)  # model.layers.N.rest
  return f"model.transformer.blocks.{layer}.{BLOCK_RENAME[rest]}"


def torch_reference(seed: int = 0, **shape) -> LlamaForCausalLM:
  s = {**SHAPE, **shape}
  torch.manual_seed(seed)
  model = LlamaForCausalLM(LlamaConfig(
      vocab_size=s["vocab"], hidden_size=s["d_model"], intermediate_size=s["mlp"], num_hidden_layers=s["layers"],
      num_attention_heads=s["heads"], num_key_value_heads=s["kv_heads"], rope_theta=500000.0, rms_norm_eps=1e-5,
      tie_word_embeddings=False, attention_bias=False, max_position_embeddings=256))
  with torch.no_grad():
    for name, p in model.named_parameters():
      p.copy_(1.0 + 0.2 * torch.randn_like(p) if "norm" in name else 0.3 * torch.randn_like(p))
  return model.eval().float()


def llada_config_json(model: LlamaForCausalLM, dtype: str) -> dict:
  """An original-layout config.json like LLaDA-8B-Instruct's, at the reference model's shapes."""
  c = model.config
  return {
      "activation_type": "silu", "alibi": False, "architectures": ["LLaDAModelLM"], "block_type": "llama",
      "d_model": c.hidden_size, "embedding_size": c.vocab_size, "vocab_size": c.vocab_size,
      "eos_token_id": 1, "pad_token_id": 1, "mask_token_id": 3, "include_bias": False, "include_qkv_bias": False,
      "layer_norm_type": "rms", "max_sequence_length": 256, "mlp_hidden_size": c.intermediate_size,
      "model_type": "llada", "n_heads": c.num_attention_heads, "n_kv_heads": c.num_key_value_heads,
      "n_layers": c.num_hidden_layers, "rms_norm_eps": 1e-5, "rope": True, "rope_theta": 500000.0,
      "scale_logits": False, "torch_dtype": dtype, "weight_tying": False,
  }


def llama_config_json(model: LlamaForCausalLM, dtype: str) -> dict:
  """A llama-style config.json like LLaDA-V's."""
  c = model.config
  return {
      "architectures": ["LLaDAModelLM"], "attention_bias": False, "bos_token_id": 0, "eos_token_id": 1,
      "hidden_act": "silu", "hidden_size": c.hidden_size, "intermediate_size": c.intermediate_size,
      "max_position_embeddings": 256, "model_type": "llada", "num_attention_heads": c.num_attention_heads,
      "num_hidden_layers": c.num_hidden_layers, "num_key_value_heads": c.num_key_value_heads,
      "rms_norm_eps": 1e-5, "rope_scaling": None, "rope_theta": 500000.0, "tie_word_embeddings": False,
      "torch_dtype": dtype, "vocab_size": c.vocab_size,
  }


def write_hf_folder(model: LlamaForCausalLM, out: Path, layout: str, dtype: str = "float32",
                    shards: int = 1) -> Path:
  """Writes config.json + safetensors (split over ``shards`` files with an index when > 1)."""
  out.mkdir(parents=True, exist_ok=True)
  torch_dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[dtype]
  tensors = {(llada_key(k) if layout == "llada" else k): v.detach().to(torch_dtype).contiguous()
             for k, v in model.state_dict().items()}
  config = llada_config_json(model, dtype) if layout == "llada" else llama_config_json(model, dtype)
  (out / "config.json").write_text(json.dumps(config, indent=2))
  keys = sorted(tensors)
  if shards == 1:
    save_file(tensors, str(out / "model.safetensors"), metadata={"format": "pt"})
    return out
  weight_map = {}
  for i, part in enumerate(np.array_split(np.array(keys, dtype=object), shards)):
    name = f"model-{i + 1:05d}-of-{shards:05d}.safetensors"
    save_file({k: tensors[k] for k in part}, str(out / name), metadata={"format": "pt"})
    weight_map.update({k: name for k in part})
  total = sum(v.numel() * v.element_size() for v in tensors.values())
  (out / "model.safetensors.index.json").write_text(
      json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map}, indent=2))
  return out


def reference_logits(model: LlamaForCausalLM, ids: np.ndarray, key_mask: np.ndarray | None = None) -> np.ndarray:
  """Bidirectional: an all-zeros 4-D additive mask (padded keys at the float32 minimum)."""
  b, length = ids.shape
  additive = torch.zeros(b, 1, length, length)
  if key_mask is not None:
    pads = torch.from_numpy(~key_mask)[:, None, None, :].expand(b, 1, length, length)
    additive = additive.masked_fill(pads, torch.finfo(torch.float32).min)
  with torch.no_grad():
    return model(input_ids=torch.from_numpy(ids).long(), attention_mask=additive).logits.float().numpy()


def read_tensors(folder: Path) -> dict[str, np.ndarray]:
  """Every tensor of a HF folder as numpy (bf16 via ml_dtypes), for bit-exact comparisons."""
  from safetensors.numpy import load_file

  out = {}
  for path in sorted(folder.glob("*.safetensors")):
    out.update(load_file(str(path)))
  return out
