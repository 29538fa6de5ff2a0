"""Mixed precision as a rule: under the 8B dtype settings (bf16 weights, bf16 compute) every trainable parameter has
a float32 master copy and float32 AdamW moments, so one step at learning rate 1e-5 moves every trainable group by the
AdamW update (checked against the first-step formula); frozen weights stay bf16 and untouched."""

import jax
import numpy as np
import optax
import pytest
from flax import nnx

from mvlad_jax.models.mvlad import MVLAD
from mvlad_jax.sharding import make_mesh
from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
from mvlad_jax.train.state import init_train_state
from mvlad_jax.train.step import global_batch, make_train_step

from tests.helpers.train import make_batch, tiny_config

EIGHT_B_DTYPES = ("model.param_dtype=bfloat16", "model.compute_dtype=bfloat16", "vision.param_dtype=bfloat16",
                  "vision.compute_dtype=bfloat16", "lora.dtype=float32",
                  "train.trainable=action_rows,projector,camera_embed")
LR = 1e-5


def _group(path: str) -> str:
  for name in ("lora_", "extra_", "projector", "camera_embed"):
    if name in path:
      return {"lora_": "lora", "extra_": "action_rows"}.get(name, name)
  return "other"


def _flat(tree) -> dict[str, np.ndarray]:
  return {"/".join(str(getattr(k, "key", k)) for k in path): leaf
          for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


@pytest.fixture(scope="module")
def one_step():
  config = tiny_config(*EIGHT_B_DTYPES, f"train.learning_rate={LR}", "train.warmup_steps=0",
                       "train.weight_decay=0.0", "train.stage=2")
  mesh = make_mesh(config.mesh, jax.devices()[:1])
  tx = make_optimizer(config.train, 10)
  trainable = trainable_filter(config)
  graphdef, state, shardings = init_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable, tx, mesh,
                                                config.mesh.logical_axis_rules, seed=0)
  before = jax.device_get(state)
  step = make_train_step(config, graphdef, trainable, tx, mesh, shardings, 10)
  after, _ = step(state, global_batch(config, mesh, make_batch(config, np.random.default_rng(0))))
  return config, before, jax.device_get(after)


def test_trainable_masters_and_moments_are_fp32_frozen_stay_bf16(one_step):
  _, before, after = one_step
  groups = {_group(p) for p in _flat(before.params)}
  assert groups == {"lora", "action_rows", "projector", "camera_embed"}
  for path, leaf in _flat(after.params).items():
    assert leaf.dtype == np.float32, path
  adam = [s for s in jax.tree.leaves(after.opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
          if isinstance(s, optax.ScaleByAdamState)][0]
  for leaf in jax.tree.leaves((adam.mu, adam.nu)):
    assert leaf.dtype == np.float32
  frozen_dtypes = {str(leaf.dtype) for leaf in jax.tree.leaves(after.frozen) if jax.numpy.issubdtype(leaf.dtype, jax.numpy.floating)}
  assert frozen_dtypes == {"bfloat16"}


def test_one_step_at_1e5_moves_every_trainable_group_and_no_frozen_one(one_step):
  config, before, after = one_step
  adam = [s for s in jax.tree.leaves(after.opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
          if isinstance(s, optax.ScaleByAdamState)][0]
  b1, b2, eps = config.train.adam_b1, config.train.adam_b2, 1e-8
  old, new, mu, nu = _flat(before.params), _flat(after.params), _flat(adam.mu), _flat(adam.nu)
  moved = {}
  for path in old:
    # AdamW's first step (numpy): m_hat = g, v_hat = g^2 from the stored moments; update -lr m_hat / (sqrt(v_hat) + eps).
    m_hat = np.asarray(mu[path], np.float64) / (1 - b1)
    v_hat = np.asarray(nu[path], np.float64) / (1 - b2)
    expected = np.asarray(old[path], np.float64) - LR * m_hat / (np.sqrt(v_hat) + eps)
    has_grad = m_hat != 0
    delta = np.asarray(new[path], np.float64) - np.asarray(old[path], np.float64)
    np.testing.assert_allclose(np.asarray(new[path], np.float64)[has_grad], expected[has_grad], rtol=0, atol=2e-7,
                               err_msg=path)
    group = _group(path)
    changed, graded = moved.get(group, (0, 0))
    moved[group] = (changed + int((delta[has_grad] != 0).sum()), graded + int(has_grad.sum()))
  for group, (changed, graded) in moved.items():
    assert graded > 0 and changed == graded, (group, changed, graded)  # every element with a gradient moved
  for path, leaf in _flat(before.frozen).items():
    np.testing.assert_array_equal(leaf, _flat(after.frozen)[path], err_msg=path)


def test_a_trained_model_gets_its_declared_dtypes_back(one_step):
  """Evaluation and export see the model's own param dtypes (the masters are cast back)."""
  from mvlad_jax.train.state import pure, to_declared

  config, _, after = one_step
  declared = pure(nnx.split(nnx.eval_shape(lambda: MVLAD(config, rngs=nnx.Rngs(0))), trainable_filter(config), ...)[1])
  cast = to_declared(after.params, declared)
  for path, leaf in _flat(cast).items():
    assert leaf.dtype == _flat(declared)[path].dtype, path
  assert {str(x.dtype) for x in jax.tree.leaves(cast)} == {"float32", "bfloat16"}  # LoRA/action rows fp32, rest bf16
