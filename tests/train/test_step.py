"""The jitted train step: a 2x4-mesh step equals the single-device step; accumulation equals one big batch;
the state is donated; only the trainable parameters move."""

import dataclasses

import jax
import numpy as np
import pytest

from mvlad_jax.models.mvlad import MVLAD
from mvlad_jax.sharding import make_mesh
from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
from mvlad_jax.train.state import init_train_state
from mvlad_jax.train.step import global_batch, make_train_step

from tests.helpers.train import make_batch, tiny_config


def _run(config, mesh_shape, steps=2):
  config = dataclasses.replace(config, mesh=dataclasses.replace(config.mesh, shape=mesh_shape))
  mesh = make_mesh(config.mesh, jax.devices()[:int(np.prod(mesh_shape))])
  tx = make_optimizer(config.train, 10)
  trainable = trainable_filter(config)
  graphdef, state, shardings = init_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable, tx, mesh,
                                                config.mesh.logical_axis_rules, seed=0)
  initial_frozen = jax.device_get(state.frozen)
  step = make_train_step(config, graphdef, trainable, tx, mesh, shardings, 10)
  losses = []
  for n in range(steps):
    batch = make_batch(config, np.random.default_rng(n))
    previous = state
    state, metrics = step(state, global_batch(config, mesh, batch))
    assert jax.tree.leaves(previous.params)[0].is_deleted()  # donated
    losses.append({k: float(v) for k, v in metrics.items()})
  return losses, jax.device_get(state), initial_frozen


@pytest.fixture(scope="module")
def config():
  return tiny_config("train.trainable=action_rows,projector,camera_embed", "train.stage=2")


@pytest.fixture(scope="module")
def single(config):
  return _run(config, (1, 1, 1))


def test_sharded_2x4_with_accumulation_equals_single_device(config, single):
  """One 2x4-mesh run with 2 accumulation micro-batches against the plain single-device step: sharding and
  accumulation each preserve the big-batch step (the masks are drawn once per global batch)."""
  sharded = _run(dataclasses.replace(config, train=dataclasses.replace(config.train, grad_accum_steps=2)), (2, 4, 1))
  for a, b in zip(single[0], sharded[0]):
    for key in a:
      np.testing.assert_allclose(a[key], b[key], rtol=2e-5, atol=1e-6, err_msg=key)
  for x, y in zip(jax.tree.leaves(single[1].params), jax.tree.leaves(sharded[1].params)):
    np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)
  for x, y in zip(jax.tree.leaves(single[1].opt_state), jax.tree.leaves(sharded[1].opt_state)):
    np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-7)


def test_only_trainable_parameters_move(single):
  losses, final, initial_frozen = single
  for x, y in zip(jax.tree.leaves(initial_frozen), jax.tree.leaves(final.frozen)):
    np.testing.assert_array_equal(x, y)
  names = {"/".join(str(k) for k in path) for path, _ in jax.tree_util.tree_flatten_with_path(final.params)[0]}
  assert any("lora_a" in n for n in names) and any("extra_embed" in n for n in names)
  assert any("projector" in n for n in names) and any("camera_embed" in n for n in names)
  assert not any("text_embed" in n or "lm_head" in n for n in names)
  assert all(np.isfinite(m["loss"]) for m in losses) and losses[0]["learning_rate"] == 0.0
