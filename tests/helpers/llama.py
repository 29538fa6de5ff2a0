"""An independent PyTorch reference of the LLaDA backbone: a random transformers Llama with LLaDA's shapes, run
bidirectionally, and a transposition (written here, not mvlad_jax.convert's table) that copies its weights into our
model. Used by tests/models/test_llada.py and benchmarks/bench_llada_forward.py."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import torch
from transformers import LlamaConfig, LlamaForCausalLM

from mvlad_jax.config import LLaDAConfig
from mvlad_jax.models.llada import LLaDA


def torch_llama(config: LLaDAConfig, seed: int = 0, std: float = 0.3) -> LlamaForCausalLM:
  """A random Llama with LLaDA's shapes; weights large enough that attention is far from uniform."""
  torch.manual_seed(seed)
  model = LlamaForCausalLM(LlamaConfig(
      vocab_size=config.vocab_size, hidden_size=config.d_model, intermediate_size=config.mlp_hidden_size,
      num_hidden_layers=config.num_layers, num_attention_heads=config.num_heads,
      num_key_value_heads=config.num_kv_heads, rope_theta=config.rope_theta, rms_norm_eps=config.rms_norm_eps,
      tie_word_embeddings=False, attention_bias=False, max_position_embeddings=config.max_sequence_length))
  with torch.no_grad():
    for name, p in model.named_parameters():
      p.copy_(1.0 + 0.2 * torch.randn_like(p) if "norm" in name else std * torch.randn_like(p))
  return model.eval().float()


def copy_into(model: LLaDA, ref: LlamaForCausalLM) -> None:
  c = model.config
  sd = {k: v.detach().numpy() for k, v in ref.state_dict().items()}
  hd = c.head_dim

  def stack(fmt, fn):
    return jnp.asarray(np.stack([fn(sd[fmt.format(i)]) for i in range(c.num_layers)]))

  lay = model.layers
  lay.attn_norm.scale[...] = stack("model.layers.{}.input_layernorm.weight", lambda w: w)
  lay.ff_norm.scale[...] = stack("model.layers.{}.post_attention_layernorm.weight", lambda w: w)
  lay.q_proj.kernel[...] = stack("model.layers.{}.self_attn.q_proj.weight", lambda w: w.T.reshape(c.d_model, -1, hd))
  lay.k_proj.kernel[...] = stack("model.layers.{}.self_attn.k_proj.weight", lambda w: w.T.reshape(c.d_model, -1, hd))
  lay.v_proj.kernel[...] = stack("model.layers.{}.self_attn.v_proj.weight", lambda w: w.T.reshape(c.d_model, -1, hd))
  lay.attn_out.kernel[...] = stack("model.layers.{}.self_attn.o_proj.weight", lambda w: w.T.reshape(-1, hd, c.d_model))
  lay.ff_proj.kernel[...] = stack("model.layers.{}.mlp.gate_proj.weight", lambda w: w.T)
  lay.up_proj.kernel[...] = stack("model.layers.{}.mlp.up_proj.weight", lambda w: w.T)
  lay.ff_out.kernel[...] = stack("model.layers.{}.mlp.down_proj.weight", lambda w: w.T)
  model.text_embed[...] = jnp.asarray(sd["model.embed_tokens.weight"])
  model.final_norm.scale[...] = jnp.asarray(sd["model.norm.weight"])
  model.lm_head[...] = jnp.asarray(sd["lm_head.weight"].T)


def random_ids(shape, vocab, seed=0):
  return np.random.default_rng(seed).integers(0, vocab, size=shape).astype(np.int32)
