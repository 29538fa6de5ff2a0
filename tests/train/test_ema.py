"""train.ema_decay: a moving average of the trainable weights, kept in the optimiser state and read by evaluation,
export and the next stage, while training itself follows the same path as without it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from mvlad_jax.config import load_config
from mvlad_jax.errors import ConfigError
from mvlad_jax.train.optimizer import ParamsEmaState, inference_params, params_ema

from tests.helpers.train import SyntheticBatches, tiny_config


def test_the_average_is_the_formula():
  """ema_n = d_n ema_{n-1} + (1 - d_n) p_n, d_n = min(decay, (1 + n) / (10 + n)), ema_0 = the initial weights."""
  rng = np.random.default_rng(0)
  params = {"a": jnp.asarray(rng.normal(size=(3, 2)), jnp.float32), "b": jnp.asarray(rng.normal(size=4), jnp.float32)}
  tx = params_ema(0.8)
  state = tx.init(params)
  expected = {k: np.asarray(v, np.float64) for k, v in params.items()}
  for n in range(12):
    updates = {k: jnp.asarray(rng.normal(size=v.shape), jnp.float32) for k, v in params.items()}
    passed, state = tx.update(updates, state, params)
    for k in params:
      np.testing.assert_array_equal(np.asarray(passed[k]), np.asarray(updates[k]))  # the updates go through as they are
    params = jax.tree.map(lambda p, u: p + u, params, updates)
    d = min(0.8, (1 + n) / (10 + n))
    expected = {k: d * expected[k] + (1 - d) * np.asarray(params[k], np.float64) for k in params}
  assert int(state.count) == 12
  for k in params:
    np.testing.assert_allclose(np.asarray(state.ema[k]), expected[k], rtol=1e-5, atol=1e-6)


def test_the_decay_must_be_below_one():
  with pytest.raises(ConfigError, match="train.ema_decay"):
    load_config("configs/tiny.py", ("train.ema_decay=1.0",))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  """The same 4 steps with and without the average: (config with it, its workdir, workdir without it)."""
  from mvlad_jax.train.loop import train

  overrides = ("vision.enabled=false", "data.use_images=false", "train.steps=4", "train.checkpoint_every=4",
               "train.warmup_steps=0", "train.learning_rate=1e-2")
  out = {}
  for decay in (0.0, 0.5):
    config = tiny_config(*overrides, f"train.ema_decay={decay}")
    workdir = tmp_path_factory.mktemp(f"ema{decay}")
    train(config, workdir, SyntheticBatches(config), progress=False)
    out[decay] = (config, workdir)
  return out


def _restore(config, workdir):
  from mvlad_jax.models.mvlad import MVLAD
  from mvlad_jax.sharding import make_mesh
  from mvlad_jax.train.checkpoint import restore_step
  from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
  from mvlad_jax.train.state import abstract_train_state
  mesh = make_mesh(config.mesh)
  tx = make_optimizer(config.train, config.train.steps)
  _, abstract, _ = abstract_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable_filter(config), tx, mesh,
                                        config.mesh.logical_axis_rules)
  return mesh, tx, abstract, restore_step(workdir, None, abstract)[1]


def test_training_is_unchanged_and_evaluation_reads_the_average(runs):
  from mvlad_jax.evaluate.model_loading import load_training_step
  from mvlad_jax.train.optimizer import trainable_filter
  config, workdir = runs[0.5]
  mesh, _, _, state = _restore(config, workdir)
  _, _, _, plain = _restore(*runs[0.0])
  # The weights trained are those of the run without the average, to the bit: it only watches.
  for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(plain.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert inference_params(plain) is plain.params
  average = inference_params(state)
  emas = [s for s in jax.tree.leaves(state.opt_state, is_leaf=lambda x: isinstance(x, ParamsEmaState))
          if isinstance(s, ParamsEmaState)]
  assert len(emas) == 1 and int(emas[0].count) == 4
  moved = [not np.allclose(np.asarray(a), np.asarray(b)) for a, b in
           zip(jax.tree.leaves(average), jax.tree.leaves(state.params))]
  assert any(moved)  # the average lags the last weights
  model, step = load_training_step(workdir, None, config, mesh)
  assert step == 4
  loaded = nnx.state(model, trainable_filter(config))
  for a, b in zip(jax.tree.leaves(average), jax.tree.leaves(loaded)):
    np.testing.assert_array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32))


def test_the_next_stage_starts_from_the_average(runs):
  from mvlad_jax.models.mvlad import MVLAD
  from mvlad_jax.train.optimizer import trainable_filter
  from mvlad_jax.train.state import init_from, init_train_state
  config, workdir = runs[0.5]
  mesh, tx, abstract, state = _restore(config, workdir)
  _, fresh, _ = init_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable_filter(config), tx, mesh,
                                 config.mesh.logical_axis_rules, seed=1)
  started = init_from(str(workdir), fresh, abstract, tx, mesh)
  for a, b in zip(jax.tree.leaves(inference_params(state)), jax.tree.leaves(started.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  # The new stage's average starts at its starting weights.
  for a, b in zip(jax.tree.leaves(inference_params(started)), jax.tree.leaves(started.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_resuming_with_the_average_switched_on_names_the_change(runs, tmp_path):
  """The average changes the train state's shape, so the checkpoint cannot be restored: the error says why."""
  import shutil

  from mvlad_jax.errors import CheckpointError
  from mvlad_jax.train.loop import train
  config, workdir = runs[0.0]
  copy = tmp_path / "run"
  shutil.copytree(workdir, copy, ignore=shutil.ignore_patterns(".lock"))
  before = sorted(p.name for p in (copy / "checkpoints").iterdir())
  changed = tiny_config("vision.enabled=false", "data.use_images=false", "train.steps=6", "train.checkpoint_every=4",
                        "train.warmup_steps=0", "train.learning_rate=1e-2", "train.ema_decay=0.5")
  with pytest.raises(CheckpointError, match=r"train.ema_decay \(0.0 -> 0.5\).*new workdir"):
    train(changed, copy, SyntheticBatches(changed), progress=False)
  assert sorted(p.name for p in (copy / "checkpoints").iterdir()) == before  # nothing moved aside or written
