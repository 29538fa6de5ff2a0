"""LoRA: identity at init, numpy reference of the adapted projection, merge, and the trainable filter."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from mvlad_jax.config import LLaDAConfig, LoRAConfig
from mvlad_jax.errors import ConfigError
from mvlad_jax.models.llada import LLaDA
from mvlad_jax.models.lora import LoRAParam, Projection, merge_lora
from mvlad_jax.train.optimizer import groups_filter as trainable_filter

TINY = LLaDAConfig(vocab_size=64, d_model=32, num_layers=2, num_heads=4, num_kv_heads=4, mlp_hidden_size=48,
                   extra_vocab_size=4, param_dtype="float32", compute_dtype="float32", remat="none")
LORA = LoRAConfig(enabled=True, rank=4, alpha=8.0)
IDS = jnp.array([[1, 5, 9, 64, 66, 2]], jnp.int32)


def paths(state) -> set[str]:
  return {"/".join(map(str, p)) for p, _ in nnx.to_flat_state(state)}


def randomise_lora_b(model, seed=0):
  rng = np.random.default_rng(seed)
  for _, v in nnx.to_flat_state(nnx.state(model, LoRAParam)):
    if v.shape[1] == LORA.rank:  # lora_b [layers, rank, ...]
      v[...] = jnp.asarray(0.3 * rng.standard_normal(v.shape), v.dtype)


def test_adapter_at_init_is_exactly_the_base_model():
  base = LLaDA(TINY, LoRAConfig(enabled=False), rngs=nnx.Rngs(0))
  adapted = LLaDA(TINY, LORA, rngs=nnx.Rngs(0))
  nnx.update(adapted, nnx.state(base))  # same base weights; B = 0
  assert all(np.all(np.asarray(v[...]) == 0) for p, v in nnx.to_flat_state(nnx.state(adapted, LoRAParam))
             if p[-1] == "lora_b")
  np.testing.assert_array_equal(np.asarray(adapted(IDS)), np.asarray(base(IDS)))


def test_projection_matches_numpy_formula():
  proj = Projection((6,), (2, 3), ("embed",), ("heads", "kv"), param_dtype=jnp.float32, compute_dtype=jnp.float32,
                    lora_rank=2, lora_alpha=6.0, rngs=nnx.Rngs(1))
  proj.lora_b[...] = jnp.asarray(np.random.default_rng(0).standard_normal((2, 2, 3)), jnp.float32)
  x = np.random.default_rng(1).standard_normal((5, 6)).astype(np.float32)
  w, a, b = (np.asarray(v[...]) for v in (proj.kernel, proj.lora_a, proj.lora_b))
  want = x @ w.reshape(6, 6) + (6.0 / 2) * (x @ a) @ b.reshape(2, 6)
  np.testing.assert_allclose(np.asarray(proj(jnp.asarray(x))).reshape(5, 6), want, atol=1e-5)
  assert np.abs(a).max() <= 1 / np.sqrt(6)


def test_projection_gradients_match_numpy_formula():
  """The adapter's hand-written backward (lora.low_rank_delta) against the numpy derivatives of the formula, for a
  two-dim input (attn_out's [heads, head_dim]) and batch dims in front."""
  proj = Projection((2, 3), (4,), ("heads", "kv"), ("embed",), param_dtype=jnp.float32, compute_dtype=jnp.float32,
                    lora_rank=2, lora_alpha=6.0, rngs=nnx.Rngs(3))
  rng = np.random.default_rng(2)
  proj.lora_b[...] = jnp.asarray(rng.standard_normal((2, 4)), jnp.float32)
  x = rng.standard_normal((3, 5, 2, 3)).astype(np.float32)
  cot = rng.standard_normal((3, 5, 4)).astype(np.float32)
  graphdef, params = nnx.split(proj)

  def loss(params, x):
    return jnp.sum(nnx.merge(graphdef, params)(x) * cot)

  grads, grad_x = jax.grad(loss, argnums=(0, 1))(params, jnp.asarray(x))
  w, a, b = (np.asarray(v[...], np.float64) for v in (proj.kernel, proj.lora_a, proj.lora_b))
  x2, g2, s = x.reshape(15, 6).astype(np.float64), cot.reshape(15, 4).astype(np.float64), 3.0
  a2 = a.reshape(6, 2)
  np.testing.assert_allclose(np.asarray(grads["lora_b"][...]), s * (x2 @ a2).T @ g2, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(grads["lora_a"][...]).reshape(6, 2), s * x2.T @ (g2 @ b.T), rtol=1e-5,
                             atol=1e-5)
  np.testing.assert_allclose(np.asarray(grads["kernel"][...]).reshape(6, 4), x2.T @ g2, rtol=1e-5, atol=1e-5)
  want_x = g2 @ w.reshape(6, 4).T + s * (g2 @ b.T) @ a2.T
  np.testing.assert_allclose(np.asarray(grad_x).reshape(15, 6), want_x, rtol=1e-5, atol=1e-5)


def test_merged_equals_unmerged_and_leaves_plain_weights():
  model = LLaDA(TINY, dataclasses.replace(LORA, targets=("q_proj", "attn_out", "ff_out")), rngs=nnx.Rngs(2))
  randomise_lora_b(model)
  before = np.asarray(model(IDS))
  assert model.layers.k_proj.lora_a is None and model.layers.q_proj.lora_a is not None
  merge_lora(model)
  assert not jax.tree.leaves(nnx.state(model, LoRAParam))
  np.testing.assert_allclose(np.asarray(model(IDS)), before, atol=1e-5)


def test_trainable_filter_selects_lora_and_action_rows_only():
  model = LLaDA(TINY, LORA, rngs=nnx.Rngs(3))
  selected = paths(nnx.state(model, trainable_filter(("action_rows",), LORA)))
  lora = {p for p in paths(nnx.state(model)) if p.endswith(("lora_a", "lora_b"))}
  assert selected == lora | {"extra_embed", "extra_head"}
  assert len(lora) == 2 * 7
  everything = paths(nnx.state(model, nnx.Param))
  assert paths(nnx.state(model, trainable_filter(("backbone",), LORA))) == everything
  assert paths(nnx.state(model, trainable_filter((), LoRAConfig(enabled=False)))) == set()
  with pytest.raises(ConfigError, match="wheels"):
    trainable_filter(("wheels",), LORA)


def test_optimizer_updates_only_trainable_parameters():
  model = LLaDA(TINY, LORA, rngs=nnx.Rngs(4))
  wrt = trainable_filter(("action_rows",), LORA)
  optimizer = nnx.Optimizer(model, optax.sgd(0.1), wrt=wrt)
  frozen_before = jax.tree.map(np.asarray, nnx.to_pure_dict(nnx.state(model, nnx.Not(wrt))))
  lora_before = np.asarray(model.layers.ff_proj.lora_b[...])

  @nnx.jit
  def step(model, optimizer):
    grads = nnx.grad(lambda m: jnp.mean(m(IDS) ** 2), argnums=nnx.DiffState(0, wrt))(model)
    optimizer.update(model, grads)

  step(model, optimizer)
  frozen_after = jax.tree.map(np.asarray, nnx.to_pure_dict(nnx.state(model, nnx.Not(wrt))))
  jax.tree.map(np.testing.assert_array_equal, frozen_after, frozen_before)
  assert not np.array_equal(np.asarray(model.layers.ff_proj.lora_b[...]), lora_before)
