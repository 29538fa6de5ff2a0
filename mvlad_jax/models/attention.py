"""Bidirectional multi-head attention, shared by the LLaDA backbone and the SigLIP tower (grouped key/value heads,
an optional key padding mask), the jax.nn.dot_product_attention path for cuDNN on GPU, and Pallas splash attention
on TPU (``kind="splash"``: the [heads, queries, keys] scores are never materialised)."""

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
  if kind == "splash":
    from mvlad_jax.sharding import batch_axis

    return splash_attention(q, k, v, key_mask, batch_axis(q.shape[0]))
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
  mask = None if key_mask is None else jnp.broadcast_to(key_mask[:, None, None, :], (b, 1, lq, k.shape[1]))
  return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation=implementation)


SPLASH_MULTIPLE = 128  # sequences are padded to a multiple of this (the kernel's smallest block); padded keys masked


def splash_attention(q, k, v, key_mask=None, mesh_axis=None, interpret: bool = False) -> jax.Array:
  """Pallas splash attention (jax.experimental.pallas.ops.tpu.splash_attention; TPU only, or anywhere slowly with
  ``interpret``), the same contract as ``attention``.

  The kernel takes one example's [heads, length, head_dim], unscaled (q is scaled here, in float32, then cast), a
  static mask (here: every query may see every key) and segment ids: the key padding mask becomes the keys' ids
  (1 = a key, 0 = masked or padding) and every query has id 1, so a query attends to exactly the unmasked keys.
  Both lengths are padded to a multiple of SPLASH_MULTIPLE (the largest of 512 / 256 / 128 dividing it is the block);
  grouped key/value heads are repeated to the query heads. ``mesh_axis`` = (mesh, axis) runs the kernel on each
  device's share of the batch (shard_map; XLA does not partition a Pallas call itself).
  """
  from jax.experimental.pallas.ops.tpu import splash_attention as splash

  b, lq, h, d = q.shape
  lk, kv_h = k.shape[1], k.shape[2]
  pq, pk = (-(-n // SPLASH_MULTIPLE) * SPLASH_MULTIPLE for n in (lq, lk))
  block_q, block_k = (next(s for s in (512, 256, 128) if n % s == 0) for n in (pq, pk))
  if kv_h != h:
    k, v = jnp.repeat(k, h // kv_h, axis=2), jnp.repeat(v, h // kv_h, axis=2)

  def heads_major(x, length):  # [b, l, h, d] -> [b, h, length, d], zero-padded
    return jnp.pad(x, ((0, 0), (0, length - x.shape[1]), (0, 0), (0, 0))).transpose(0, 2, 1, 3)

  q = heads_major((q.astype(jnp.float32) * d ** -0.5).astype(q.dtype), pq)
  k, v = heads_major(k, pk), heads_major(v.astype(q.dtype), pk)
  valid = jnp.ones((b, lk), bool) if key_mask is None else key_mask
  kv_ids = jnp.pad(valid, ((0, 0), (0, pk - lk))).astype(jnp.int32)
  q_ids = jnp.ones((b, pq), jnp.int32)
  sizes = splash.BlockSizes(block_q=block_q, block_kv=block_k, block_kv_compute=block_k, block_q_dkv=block_q,
                            block_kv_dkv=block_k, block_kv_dkv_compute=block_k, block_q_dq=block_q, block_kv_dq=block_k)
  mask = splash.MultiHeadMask([splash.FullMask((pq, pk)) for _ in range(h)])
  kernel = splash.make_splash_mha(mask, block_sizes=sizes, head_shards=1, q_seq_shards=1, interpret=interpret)

  def per_example(q, k, v, q_ids, kv_ids):
    return jax.vmap(lambda q, k, v, qi, ki: kernel(q, k, v, segment_ids=splash.SegmentIds(qi, ki)))(
        q, k, v, q_ids, kv_ids)

  if mesh_axis is not None:
    mesh, axis = mesh_axis
    spec = jax.sharding.PartitionSpec(axis)
    per_example = jax.shard_map(per_example, mesh=mesh, in_specs=(spec,) * 5, out_specs=spec, check_vma=False)
  out = per_example(q, k, v, q_ids, kv_ids)  # [b, h, pq, d]
  return out.transpose(0, 2, 1, 3)[:, :lq].astype(v.dtype)
