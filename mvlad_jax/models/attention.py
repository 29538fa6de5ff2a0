"""Bidirectional multi-head attention, shared by the LLaDA backbone and the SigLIP tower (grouped key/value heads,
an optional key padding mask), and the jax.nn.dot_product_attention path for cuDNN on GPU."""

from __future__ import annotations

import jax
import jax.numpy as jnp


QUERY_CHUNK = 256


def attention(q: jax.Array, k: jax.Array, v: jax.Array, key_mask: jax.Array | None = None,
              kind: str = "xla", query_chunk: int = QUERY_CHUNK) -> jax.Array:
  """Bidirectional attention. q [b, lq, h, d], k/v [b, lk, kv_h, d], key_mask bool [b, lk] (None: every key)
  -> [b, lq, h, d] in v's dtype; scores, softmax and the weighted sum in float32.

  With more than ``query_chunk`` queries (> 0) the queries run in blocks of that many under lax.map: each query row's
  math is unchanged, but one block's scores fit in cache and only one block's are live at a time.
  """
  if kind == "cudnn":
    return fused_attention(q, k, v, key_mask, implementation="cudnn")
  # Written for XLA:CPU as much as for accelerators (benchmarks/bench_attention.py, docs/benchmarks.md "Decoding"):
  # heads-major operands so both products are plain batched matmuls, the key mask as an additive bias (a select
  # over the scores' layout cost a transposed copy of them), and the softmax normalised after the value product
  # (one pass less over the [b, h, q, k] scores). The same math as softmax(scores) @ v. Keys, values and the bias
  # are laid out once, outside the query blocks.
  k, v = k.transpose(0, 2, 1, 3), v.transpose(0, 2, 1, 3)  # [b, kv_h, lk, d]
  bias = None if key_mask is None else jnp.where(key_mask, 0.0, jnp.finfo(jnp.float32).min)[:, None, None, :]
  lq = q.shape[1]
  if 0 < query_chunk < lq:
    blocks = -(-lq // query_chunk)
    padded = jnp.pad(q, ((0, 0), (0, blocks * query_chunk - lq), (0, 0), (0, 0)))  # padded rows are dropped below
    chunks = jnp.moveaxis(padded.reshape(q.shape[0], blocks, query_chunk, *q.shape[2:]), 1, 0)
    out = jax.lax.map(lambda chunk: _attention(chunk, k, v, bias), chunks)  # [blocks, b, chunk, h, d]
    return jnp.moveaxis(out, 0, 1).reshape(q.shape[0], blocks * query_chunk, *q.shape[2:])[:, :lq]
  return _attention(q, k, v, bias)


def _attention(q: jax.Array, k: jax.Array, v: jax.Array, bias: jax.Array | None) -> jax.Array:
  """q [b, lq, h, d]; k/v heads-major [b, kv_h, lk, d]; bias float32 [b, 1, 1, lk] or None -> [b, lq, h, d]."""
  b, lq, h, d = q.shape
  kv_h = k.shape[1]
  group = h // kv_h
  q = q.reshape(b, lq, kv_h, group, d).transpose(0, 2, 3, 1, 4).reshape(b, kv_h, group * lq, d)
  scores = jnp.einsum("bhqd,bhkd->bhqk", q, k, preferred_element_type=jnp.float32) * (d ** -0.5)
  if bias is not None:
    scores = scores + bias
  weights = jnp.exp(scores - jax.lax.stop_gradient(scores.max(axis=-1, keepdims=True)))
  out = jnp.einsum("bhqk,bhkd->bhqd", weights.astype(v.dtype), v, preferred_element_type=jnp.float32)
  out = (out / weights.sum(axis=-1, keepdims=True)).astype(v.dtype)  # [b, kv_h, group * lq, d]
  return out.reshape(b, kv_h, group, lq, d).transpose(0, 3, 1, 2, 4).reshape(b, lq, h, d)


def fused_attention(q, k, v, key_mask, implementation: str) -> jax.Array:
  """jax.nn.dot_product_attention with the key padding mask ("cudnn" on GPU; "xla" runs anywhere)."""
  b, lq, _, _ = q.shape
  if key_mask is None:
    return jax.nn.dot_product_attention(q, k, v, implementation=implementation)
  mask = jnp.broadcast_to(key_mask[:, None, None, :], (b, 1, lq, k.shape[1]))
  return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=implementation)
