"""The LLaDA bidirectional transformer (LLaDA-8B math, ../shared/reference/llada.md) in Flax NNX.

Pre-norm blocks: fp32 RMSNorm, NeoX half-split RoPE applied in fp32, bidirectional attention with a key padding mask
(pads are never attended; their own rows are finite values nobody reads), SwiGLU ``silu(ff_proj(h)) * up_proj(h)``
then ``ff_out``, a final RMSNorm and an untied output head, no logit scaling. Weights are stored in
``param_dtype`` and multiplied in ``compute_dtype``; norms, the softmax and the logits are float32.

The ``num_layers`` blocks are one module whose variables carry a leading "layers" axis (built by ``nnx.vmap``) and are
run by ``nnx.scan`` (remat policy from config), so the 32-layer model compiles as one layer.

Parameter paths (the conversion table in mvlad_jax/convert/mapping.py names them):
  text_embed [vocab, embed] (frozen base rows), extra_embed [extra_vocab, embed] (trainable action rows),
  layers/{attn_norm,ff_norm}/scale [layers, embed], layers/{q,k,v}_proj/kernel [layers, embed, heads, head_dim],
  layers/attn_out/kernel [layers, heads, head_dim, embed], layers/{ff_proj,up_proj}/kernel [layers, embed, mlp],
  layers/ff_out/kernel [layers, mlp, embed], final_norm/scale [embed], lm_head [embed, vocab], extra_head
  [embed, extra_vocab]. LoRA factors sit beside a kernel as lora_a / lora_b.

The base embedding parameter is ``text_embed`` (HF LLaDA: ``model.transformer.wte``, LLaDA-V: ``model.embed_tokens``;
../shared/reference/llada.md), not ``embed``, which is the method.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from mvlad_jax.config import LLaDAConfig, LoRAConfig
from mvlad_jax.errors import ConfigError
from mvlad_jax.models.attention import attention
from mvlad_jax.models.compute import LAYERS, REMAT_POLICIES
from mvlad_jax.models.lora import Projection
from mvlad_jax.sharding import sharding_context


class KVCache(NamedTuple):
  """Per-layer keys/values of an encoded prefix (RoPE already applied) and the prefix's attention mask."""

  keys: jax.Array  # compute dtype [layers, batch, prefix, kv_heads, head_dim]
  values: jax.Array  # compute dtype [layers, batch, prefix, kv_heads, head_dim]
  mask: jax.Array  # bool [batch, prefix]


class RMSNorm(nnx.Module):
  """x * rsqrt(mean(x^2) + eps) in float32, then * scale; returns ``out_dtype``."""

  def __init__(self, dim: int, eps: float, *, param_dtype, out_dtype):
    self.eps = eps
    self.out_dtype = out_dtype
    self.scale = nnx.Param(nnx.with_partitioning(nnx.initializers.ones, ("embed",))(None, (dim,), param_dtype))

  def __call__(self, x: jax.Array) -> jax.Array:
    x32 = x.astype(jnp.float32)
    normed = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + self.eps)
    # LLaDA casts back to the activation dtype before the weight multiply.
    return normed.astype(x.dtype).astype(self.out_dtype) * self.scale[...].astype(self.out_dtype)


class RopeTables(NamedTuple):
  """cos and sin of the rotary angles, float32 [b, l, 1, head_dim]: computed once per forward, used by every layer."""

  cos: jax.Array
  sin: jax.Array


def rope_tables(positions: jax.Array, head_dim: int, theta: float) -> RopeTables:
  """NeoX half-split rotary tables for int32 positions [b, l]."""
  inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))  # [head_dim / 2]
  angles = positions.astype(jnp.float32)[..., None] * inv_freq  # [b, l, head_dim / 2]
  angles = jnp.concatenate([angles, angles], axis=-1)[:, :, None, :]  # [b, l, 1, head_dim]
  return RopeTables(jnp.cos(angles), jnp.sin(angles))


def rope(x: jax.Array, tables: RopeTables) -> jax.Array:
  """NeoX half-split rotary embedding in float32. x [b, l, heads, head_dim]."""
  x32 = x.astype(jnp.float32)
  half = x.shape[-1] // 2
  rotated = jnp.concatenate([-x32[..., half:], x32[..., :half]], axis=-1)
  return (x32 * tables.cos + rotated * tables.sin).astype(x.dtype)


class Block(nnx.Module):
  """One pre-norm LLaDA block (attention + SwiGLU MLP)."""

  def __init__(self, config: LLaDAConfig, lora: LoRAConfig, *, rngs: nnx.Rngs):
    param_dtype = jnp.dtype(config.param_dtype)
    compute_dtype = jnp.dtype(config.compute_dtype)
    self.config = config
    d, h, kv, hd, m = (config.d_model, config.num_heads, config.num_kv_heads, config.head_dim,
                       config.mlp_hidden_size)

    def proj(name, in_shape, out_shape, in_names, out_names):
      rank = lora.rank if lora.enabled and name in lora.targets else 0
      return Projection(in_shape, out_shape, in_names, out_names, param_dtype=param_dtype,
                        compute_dtype=compute_dtype, lora_rank=rank, lora_alpha=lora.alpha,
                        lora_dtype=jnp.dtype(lora.dtype), rngs=rngs)

    self.attn_norm = RMSNorm(d, config.rms_norm_eps, param_dtype=param_dtype, out_dtype=compute_dtype)
    self.q_proj = proj("q_proj", (d,), (h, hd), ("embed",), ("heads", "kv"))
    self.k_proj = proj("k_proj", (d,), (kv, hd), ("embed",), ("heads", "kv"))
    self.v_proj = proj("v_proj", (d,), (kv, hd), ("embed",), ("heads", "kv"))
    self.attn_out = proj("attn_out", (h, hd), (d,), ("heads", "kv"), ("embed",))
    self.ff_norm = RMSNorm(d, config.rms_norm_eps, param_dtype=param_dtype, out_dtype=compute_dtype)
    self.ff_proj = proj("ff_proj", (d,), (m,), ("embed",), ("mlp",))
    self.up_proj = proj("up_proj", (d,), (m,), ("embed",), ("mlp",))
    self.ff_out = proj("ff_out", (m,), (d,), ("mlp",), ("embed",))

  def __call__(self, x, key_mask, tables: RopeTables, prefix_k=None, prefix_v=None):
    """x [b, l, d]; key_mask bool [b, prefix + l]; tables of x's positions; prefix_k/v [b, prefix, kv_h, hd].

    Returns the block output [b, l, d] and this call's keys/values [b, l, kv_h, hd].
    """
    h = self.attn_norm(x)
    q = rope(self.q_proj(h), tables)
    k = rope(self.k_proj(h), tables)
    v = self.v_proj(h)
    all_k, all_v = k, v
    if prefix_k is not None:
      all_k = jnp.concatenate([prefix_k.astype(k.dtype), k], axis=1)
      all_v = jnp.concatenate([prefix_v.astype(v.dtype), v], axis=1)
    attended = attention(q, all_k, all_v, key_mask, self.config.attention, self.config.attention_query_chunk)
    x = x + self.attn_out(attended)
    h = self.ff_norm(x)
    x = x + self.ff_out(jax.nn.silu(self.ff_proj(h)) * self.up_proj(h))
    return x, (k, v)


class LLaDA(nnx.Module):
  """LLaDA with ``extra_vocab_size`` trainable rows appended to its embedding and output head."""

  def __init__(self, config: LLaDAConfig, lora: LoRAConfig, *, rngs: nnx.Rngs):
    if config.d_model % config.num_heads or config.num_heads % config.num_kv_heads or config.head_dim % 2:
      raise ConfigError(f"model: d_model {config.d_model}, num_heads {config.num_heads}, num_kv_heads "
                        f"{config.num_kv_heads} must divide evenly with an even head_dim")
    self.config = config
    param_dtype = jnp.dtype(config.param_dtype)
    self.compute_dtype = jnp.dtype(config.compute_dtype)
    with sharding_context():
      embed_init = nnx.with_partitioning(nnx.initializers.normal(0.02), ("vocab", "embed"))
      head_init = nnx.with_partitioning(nnx.initializers.normal(0.02), ("embed", "vocab"))
      self.text_embed = nnx.Param(embed_init(rngs.params(), (config.vocab_size, config.d_model), param_dtype))
      if config.extra_vocab_size:
        # Action rows train in fp32 (they are few); they are read in the compute dtype.
        self.extra_embed = nnx.Param(
            embed_init(rngs.params(), (config.extra_vocab_size, config.d_model), jnp.float32))
        self.extra_head = nnx.Param(
            head_init(rngs.params(), (config.d_model, config.extra_vocab_size), jnp.float32))
      else:
        self.extra_embed = self.extra_head = None

      @nnx.split_rngs(splits=config.num_layers)
      @nnx.vmap(in_axes=(0,), out_axes=0, axis_size=config.num_layers, transform_metadata=LAYERS)
      def make_layers(layer_rngs: nnx.Rngs) -> Block:
        return Block(config, lora, rngs=layer_rngs)

      self.layers = make_layers(rngs)
      self.final_norm = RMSNorm(config.d_model, config.rms_norm_eps, param_dtype=param_dtype,
                                out_dtype=jnp.float32)
      self.lm_head = nnx.Param(head_init(rngs.params(), (config.d_model, config.vocab_size), param_dtype))

  def embed(self, token_ids: jax.Array) -> jax.Array:
    """int32 [b, l] -> [b, l, d] in the compute dtype; ids >= vocab_size read the extra rows."""
    vocab = self.config.vocab_size
    x = jnp.take(self.text_embed[...], jnp.clip(token_ids, 0, vocab - 1), axis=0).astype(self.compute_dtype)
    if self.extra_embed is None:
      return x
    is_extra = token_ids >= vocab
    extra_ids = jnp.clip(token_ids - vocab, 0, self.config.extra_vocab_size - 1)
    extra = jnp.take(self.extra_embed[...], extra_ids, axis=0).astype(self.compute_dtype)
    return jnp.where(is_extra[..., None], extra, x)

  def encode(self, inputs_embeds: jax.Array, attention_mask: jax.Array | None = None, *,
             prefix_kv: KVCache | None = None, return_kv: bool = False):
    """Runs the blocks and the final norm.

    Args:
      inputs_embeds: [b, l, d] (cast to the compute dtype).
      attention_mask: bool [b, l], True = real token (None = all real). Masked positions are never attended.
      prefix_kv: a KVCache of an earlier ``encode(..., return_kv=True)`` of a prefix; the inputs are then the
        suffix (rotary positions prefix .. prefix + l - 1, else 0 .. l - 1), attending to prefix + suffix (Fast-dLLM
        prefix cache).
      return_kv: also return this call's KVCache (the inputs' keys/values only, not the prefix's).
    Returns:
      float32 hidden [b, l, d] after the final norm, and a KVCache when ``return_kv``.
    """
    b, length, _ = inputs_embeds.shape
    x = inputs_embeds.astype(self.compute_dtype)
    mask = jnp.ones((b, length), bool) if attention_mask is None else attention_mask.astype(bool)
    offset = 0 if prefix_kv is None else prefix_kv.keys.shape[2]
    positions = jnp.broadcast_to(offset + jnp.arange(length, dtype=jnp.int32), (b, length))
    key_mask = mask if prefix_kv is None else jnp.concatenate([prefix_kv.mask.astype(bool), mask], axis=1)
    prefix = None if prefix_kv is None else (prefix_kv.keys, prefix_kv.values)
    tables = rope_tables(positions, self.config.head_dim, self.config.rope_theta)

    def layer(block: Block, carry, layer_prefix):
      pk, pv = (None, None) if layer_prefix is None else layer_prefix
      return block(carry, key_mask, tables, pk, pv)

    if self.config.remat != "none":
      layer = nnx.remat(layer, policy=REMAT_POLICIES[self.config.remat])
    run = nnx.scan(layer, in_axes=(0, nnx.Carry, 0), out_axes=(nnx.Carry, 0), transform_metadata=LAYERS,
                   unroll=1 if self.config.scan_layers else self.config.num_layers)
    x, (keys, values) = run(self.layers, x, prefix)
    hidden = self.final_norm(x)
    if return_kv:
      return hidden, KVCache(keys, values, mask)
    return hidden

  def text_logits(self, hidden: jax.Array) -> jax.Array:
    """[..., d] -> float32 [..., vocab_size]."""
    return jnp.einsum("...d,dv->...v", hidden.astype(self.compute_dtype), self.lm_head[...].astype(self.compute_dtype),
                      preferred_element_type=jnp.float32)

  def action_logits(self, hidden: jax.Array) -> jax.Array:
    """[..., d] -> float32 [..., extra_vocab_size]."""
    if self.extra_head is None:
      return jnp.zeros(hidden.shape[:-1] + (0,), jnp.float32)
    return jnp.einsum("...d,dv->...v", hidden.astype(self.compute_dtype),
                      self.extra_head[...].astype(self.compute_dtype), preferred_element_type=jnp.float32)

  def __call__(self, token_ids: jax.Array, attention_mask: jax.Array | None = None) -> jax.Array:
    """int32 [b, l] (+ bool [b, l], True = real) -> float32 logits [b, l, vocab_size + extra_vocab_size]."""
    hidden = self.encode(self.embed(token_ids), attention_mask)
    logits = self.text_logits(hidden)
    if self.extra_head is not None:
      logits = jnp.concatenate([logits, self.action_logits(hidden)], axis=-1)
    return logits


def count_params(model: nnx.Module, variable_type=nnx.Param) -> int:
  """Number of scalars in ``model``'s variables of ``variable_type`` (works on an nnx.eval_shape model)."""
  state = nnx.state(model, variable_type)
  return sum(int(x.size) for x in jax.tree.leaves(state))
