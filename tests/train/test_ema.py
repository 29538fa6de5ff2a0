"""train.ema_decay: the parameter EMA (train/optimizer.param_ema) against a numpy transcription of its formula, and
end to end: training is unchanged, the checkpoint holds the average and evaluation loads it."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from mvlad_jax.config import TrainConfig
from mvlad_jax.errors import ConfigError
from mvlad_jax.train.optimizer import ParamEmaState, evaluation_params, make_optimizer, param_ema

from tests.helpers.train import SyntheticBatches, tiny_config


def test_ema_matches_numpy_transcription_and_leaves_the_updates_alone():
  rng = np.random.default_rng(0)
  params = {"w": rng.normal(size=(3, 4)).astype(np.float32), "b": rng.normal(size=4).astype(np.float32)}
  config = TrainConfig(learning_rate=0.1, warmup_steps=0, ema_decay=0.8)
  with_ema, without = make_optimizer(config, 20), make_optimizer(TrainConfig(learning_rate=0.1, warmup_steps=0), 20)
  state, plain_state = with_ema.init(params), without.init(params)
  step, plain_step = jax.jit(with_ema.update), jax.jit(without.update)
  current, plain = dict(params), dict(params)
  average = {k: v.astype(np.float64) for k, v in params.items()}  # numpy: starts at the initial weights
  for n in range(1, 16):
    grads = {k: rng.normal(size=v.shape).astype(np.float32) for k, v in params.items()}
    updates, state = step(grads, state, current)
    plain_updates, plain_state = plain_step(grads, plain_state, plain)
    for k in params:  # the EMA changes nothing about training
      np.testing.assert_array_equal(np.asarray(updates[k]), np.asarray(plain_updates[k]))
    current = optax.apply_updates(current, updates)
    plain = optax.apply_updates(plain, plain_updates)
    d = min(0.8, (1 + n) / (10 + n))
    average = {k: d * average[k] + (1 - d) * np.asarray(current[k], np.float64) for k in params}
  ema = evaluation_params(state, current)
  for k in params:
    np.testing.assert_allclose(np.asarray(ema[k]), average[k], rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(ema[k]), np.asarray(current[k]), atol=1e-3)
  assert evaluation_params(plain_state, plain) is plain  # no EMA kept: the raw weights
  with pytest.raises(ConfigError, match="train.ema_decay"):
    param_ema(1.0)


@pytest.mark.slow
def test_training_run_checkpoints_the_ema_and_evaluation_loads_it(tmp_path):
  from mvlad_jax.evaluate.model_loading import load_model
  from mvlad_jax.models.mvlad import MVLAD
  from mvlad_jax.sharding import activate, make_mesh
  from mvlad_jax.train.checkpoint import RunCheckpoints
  from mvlad_jax.train.loop import train
  from mvlad_jax.train.optimizer import trainable_filter
  from mvlad_jax.train.state import abstract_train_state

  config = tiny_config("vision.enabled=false", "data.use_images=false", "train.steps=6", "train.checkpoint_every=6",
                       "train.warmup_steps=1", "train.learning_rate=1e-2", "train.ema_decay=0.5")
  train(config, tmp_path / "ema", SyntheticBatches(config), progress=False)
  losses = [json.loads(line)["loss"] for line in (tmp_path / "ema" / "metrics.jsonl").read_text().splitlines()]
  assert len(losses) == 6 and all(np.isfinite(losses))
  mesh = make_mesh(config.mesh)
  _, abstract, _ = abstract_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable_filter(config),
                                        make_optimizer(config.train, 6), mesh, config.mesh.logical_axis_rules)
  checkpoints = RunCheckpoints(tmp_path / "ema", keep=1, async_save=False)
  state, _, _ = checkpoints.restore(6, abstract)
  checkpoints.close()
  saved = [s for s in jax.tree.leaves(state.opt_state, is_leaf=lambda x: isinstance(x, ParamEmaState))
           if isinstance(s, ParamEmaState)]
  assert len(saved) == 1 and int(saved[0].count) == 6
  with activate(mesh, config.mesh.logical_axis_rules):
    model = load_model(tmp_path / "ema", config, mesh)
  loaded = nnx.state(model, trainable_filter(config))
  pairs = list(zip(jax.tree.leaves(loaded), jax.tree.leaves(saved[0].ema), jax.tree.leaves(state.params)))
  assert pairs
  for got, ema, raw in pairs:
    np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(ema, np.float32), rtol=1e-2, atol=1e-3)
  assert any(not np.allclose(np.asarray(ema), np.asarray(raw), atol=1e-4) for _, ema, raw in pairs)
  assert all(jnp.all(jnp.isfinite(jnp.asarray(x))) for x in jax.tree.leaves(saved[0].ema))
