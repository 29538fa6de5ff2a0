"""LLaDA backbone against transformers' PyTorch Llama run bidirectionally (all-zeros 4-D additive mask).

The reference weights are copied into our model by a transposition (tests/helpers/llama.py, not the conversion
table), so these tests check the model's math independently of mvlad_jax.convert.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from mvlad_jax import sharding
from mvlad_jax.config import LLaDAConfig, LoRAConfig, MeshConfig
from mvlad_jax.models.attention import attention, fused_attention
from mvlad_jax.models.llada import LLaDA, count_params
from mvlad_jax.models.lora import LoRAParam
from tests.helpers.hf import reference_logits
from tests.helpers.llama import copy_into, random_ids, torch_llama

TINY = LLaDAConfig(vocab_size=96, d_model=32, num_layers=2, num_heads=4, num_kv_heads=4, mlp_hidden_size=48,
                   rope_theta=500000.0, rms_norm_eps=1e-5, param_dtype="float32", compute_dtype="float32",
                   remat="none")
NO_LORA = LoRAConfig(enabled=False)


@pytest.mark.parametrize("num_kv_heads, query_chunk", [(4, 256), (2, 256), (2, 4)])
def test_fp32_logits_match_transformers_llama(num_kv_heads, query_chunk):
  config = dataclasses.replace(TINY, num_kv_heads=num_kv_heads, attention_query_chunk=query_chunk)
  ref = torch_llama(config)
  model = LLaDA(config, NO_LORA, rngs=nnx.Rngs(0))
  copy_into(model, ref)
  ids = random_ids((2, 11), config.vocab_size)
  ours = np.asarray(model(jnp.asarray(ids)))
  want = reference_logits(ref, ids)
  assert ours.dtype == np.float32 and ours.shape == want.shape
  assert np.abs(want).max() > 1.0  # not a trivially small signal
  np.testing.assert_allclose(ours, want, atol=1e-4, rtol=0)


def test_padding_is_neither_attended_nor_changes_real_tokens():
  ref = torch_llama(TINY)
  model = LLaDA(TINY, NO_LORA, rngs=nnx.Rngs(0))
  copy_into(model, ref)
  ids = random_ids((2, 12), TINY.vocab_size, seed=1)
  mask = np.ones((2, 12), bool)
  mask[0, 7:] = False  # row 0: 7 real tokens then 5 pads
  ours = np.asarray(model(jnp.asarray(ids), jnp.asarray(mask)))
  assert np.isfinite(ours).all()  # pad rows are garbage, but finite
  masked_ref = reference_logits(ref, ids, mask)
  np.testing.assert_allclose(ours[mask], masked_ref[mask], atol=1e-4, rtol=0)
  np.testing.assert_allclose(ours[0, :7], reference_logits(ref, ids[:1, :7])[0], atol=1e-4, rtol=0)
  np.testing.assert_allclose(ours[1], reference_logits(ref, ids[1:])[0], atol=1e-4, rtol=0)
  other = ids.copy()
  other[0, 7:] = (other[0, 7:] + 5) % TINY.vocab_size  # pads' content must not matter
  np.testing.assert_array_equal(np.asarray(model(jnp.asarray(other), jnp.asarray(mask)))[0, :7], ours[0, :7])


def test_bf16_weights_and_matmuls_stay_close_to_fp32_reference():
  ref = torch_llama(TINY)
  fp32 = LLaDA(TINY, NO_LORA, rngs=nnx.Rngs(0))
  copy_into(fp32, ref)
  config = dataclasses.replace(TINY, param_dtype="bfloat16", compute_dtype="bfloat16")
  model = LLaDA(config, NO_LORA, rngs=nnx.Rngs(0))
  nnx.update(model, jax.tree.map(lambda x: x.astype(jnp.bfloat16), nnx.state(fp32)))
  assert model.layers.q_proj.kernel[...].dtype == jnp.bfloat16
  ids = random_ids((2, 10), TINY.vocab_size, seed=2)
  ours = np.asarray(model(jnp.asarray(ids)))
  want = reference_logits(ref, ids)
  assert ours.dtype == np.float32
  scale = np.abs(want).max()
  assert np.abs(ours - want).max() < 0.05 * scale
  assert np.corrcoef(ours.ravel(), want.ravel())[0, 1] > 0.999


def test_extra_rows_are_read_by_ids_past_the_vocabulary():
  config = dataclasses.replace(TINY, extra_vocab_size=5)
  model = LLaDA(config, NO_LORA, rngs=nnx.Rngs(1))
  ids = jnp.array([[3, 96, 100, 7]], jnp.int32)
  embeds = np.asarray(model.embed(ids))
  np.testing.assert_array_equal(embeds[0, 0], np.asarray(model.text_embed[...])[3])
  np.testing.assert_array_equal(embeds[0, 1], np.asarray(model.extra_embed[...])[0])
  np.testing.assert_array_equal(embeds[0, 2], np.asarray(model.extra_embed[...])[4])
  logits = np.asarray(model(ids))
  assert logits.shape == (1, 4, 101)
  hidden = np.asarray(model.encode(model.embed(ids)))
  np.testing.assert_allclose(logits[..., 96:], hidden @ np.asarray(model.extra_head[...]), atol=1e-5)
  np.testing.assert_allclose(logits[..., :96], hidden @ np.asarray(model.lm_head[...]), atol=1e-5)


def test_prefix_cache_reproduces_full_sequence_suffix():
  model = LLaDA(TINY, NO_LORA, rngs=nnx.Rngs(2))
  ids = jnp.asarray(random_ids((2, 10), TINY.vocab_size, seed=3))
  mask = jnp.asarray(np.arange(10)[None] != np.array([[2], [99]]))  # row 0 has a masked prefix position
  embeds = model.embed(ids)
  full, cache = model.encode(embeds, mask, return_kv=True)
  assert cache.keys.shape == (TINY.num_layers, 2, 10, TINY.num_kv_heads, TINY.head_dim)
  prefix = type(cache)(cache.keys[:, :, :6], cache.values[:, :, :6], cache.mask[:, :6])
  suffix = model.encode(embeds[:, 6:], mask[:, 6:], prefix_kv=prefix)
  np.testing.assert_allclose(np.asarray(suffix), np.asarray(full[:, 6:]), atol=1e-5, rtol=0)


def test_fused_attention_path_agrees_with_einsum_attention():
  rng = np.random.default_rng(5)
  q, k, v = (jnp.asarray(rng.standard_normal((2, 7, h, 8)), jnp.float32) for h in (4, 2, 2))
  mask = jnp.asarray(np.arange(7)[None] < np.array([[4], [7]]))
  want = np.asarray(attention(q, k, v, mask, "xla"))
  np.testing.assert_allclose(np.asarray(fused_attention(q, k, v, mask, "xla")), want, atol=1e-5)
  # Numpy transcription: softmax over real keys only.
  qn, kn, vn = (np.asarray(x, np.float64) for x in (q, k, v))
  kn, vn = np.repeat(kn, 2, axis=2), np.repeat(vn, 2, axis=2)
  scores = np.einsum("bqhd,bkhd->bhqk", qn, kn) / np.sqrt(8)
  scores = np.where(np.asarray(mask)[:, None, None, :], scores, -np.inf)
  probs = np.exp(scores - scores.max(-1, keepdims=True))
  probs /= probs.sum(-1, keepdims=True)
  np.testing.assert_allclose(want, np.einsum("bhqk,bkhd->bqhd", probs, vn), atol=1e-5)
  # No mask (the SigLIP tower's case) is every key attended, in both paths.
  every = jnp.ones((2, 7), bool)
  np.testing.assert_allclose(np.asarray(attention(q, k, v)), np.asarray(attention(q, k, v, every)), atol=1e-6)
  np.testing.assert_allclose(np.asarray(fused_attention(q, k, v, None, "xla")), np.asarray(attention(q, k, v)),
                             atol=1e-5)


@pytest.mark.parametrize("remat,scan", [("full", True), ("dots_saveable", False)])
def test_remat_and_unrolled_layers_compute_the_same_function(remat, scan):
  base = LLaDA(TINY, NO_LORA, rngs=nnx.Rngs(3))
  other = LLaDA(dataclasses.replace(TINY, remat=remat, scan_layers=scan), NO_LORA, rngs=nnx.Rngs(3))
  ids = jnp.asarray(random_ids((1, 8), TINY.vocab_size))

  @nnx.jit
  def logits_and_grad(model):
    return model(ids), nnx.grad(lambda m: m(ids).sum())(model)

  (out_base, g_base), (out_other, g_other) = logits_and_grad(base), logits_and_grad(other)
  np.testing.assert_allclose(np.asarray(out_other), np.asarray(out_base), atol=1e-5)
  np.testing.assert_allclose(np.asarray(g_other.layers.ff_out.kernel[...]), np.asarray(g_base.layers.ff_out.kernel[...]),
                             atol=1e-4)


def test_llada_8b_has_exactly_the_published_parameter_count():
  model = nnx.eval_shape(lambda: LLaDA(LLaDAConfig(extra_vocab_size=0), NO_LORA, rngs=nnx.Rngs(0)))
  assert count_params(model) == 8_015_581_184
  assert model.layers.q_proj.kernel.shape == (32, 4096, 32, 128)
  lora = nnx.eval_shape(lambda: LLaDA(LLaDAConfig(extra_vocab_size=256), LoRAConfig(enabled=True, rank=256),
                                      rngs=nnx.Rngs(0)))
  # r * (in + out) per adapted matrix: 4 attention (4096 + 4096), 2 up (4096 + 12288), 1 down (12288 + 4096).
  per_layer = 256 * (4 * 8192 + 3 * 16384)
  assert count_params(lora, LoRAParam) == 32 * per_layer
  assert count_params(lora) - count_params(lora, LoRAParam) == 8_015_581_184 + 2 * 256 * 4096


def test_sharded_build_follows_logical_axes_and_matches_unsharded():
  mesh_config = MeshConfig(shape=(2, 2, 2))
  mesh = sharding.make_mesh(mesh_config)
  config = dataclasses.replace(TINY, num_layers=2)
  plain = LLaDA(config, NO_LORA, rngs=nnx.Rngs(4))
  with sharding.activate(mesh, mesh_config.logical_axis_rules):
    model = LLaDA(config, NO_LORA, rngs=nnx.Rngs(4))
    spec = model.layers.q_proj.kernel[...].sharding.spec
    ids = jnp.asarray(random_ids((2, 8), config.vocab_size))
    out = jax.jit(lambda m, x: m(x))(model, ids)
  assert tuple(spec) + (None,) * (4 - len(spec)) == (None, "fsdp", "tensor", None)
  assert tuple(model.lm_head[...].sharding.spec) == ("fsdp", "tensor")
  np.testing.assert_allclose(np.asarray(out), np.asarray(plain(ids)), atol=1e-5)


def test_query_blocks_compute_the_same_attention_and_gradients():
  """Blocks of 4 queries (the last one padded) against all 11 at once, with a key mask and grouped key/value heads."""
  rng = np.random.default_rng(7)
  q, k, v = (jnp.asarray(rng.standard_normal((2, 11, h, 8)), jnp.float32) for h in (4, 2, 2))
  mask = jnp.asarray(np.arange(11)[None] < np.array([[6], [11]]))
  whole = attention(q, k, v, mask, query_chunk=0)
  np.testing.assert_allclose(np.asarray(attention(q, k, v, mask, query_chunk=4)), np.asarray(whole), atol=1e-6)
  loss = lambda chunk: lambda q, k, v: jnp.sum(jnp.sin(attention(q, k, v, mask, query_chunk=chunk)))
  for got, want in zip(jax.grad(loss(4), argnums=(0, 1, 2))(q, k, v), jax.grad(loss(0), argnums=(0, 1, 2))(q, k, v)):
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5)
