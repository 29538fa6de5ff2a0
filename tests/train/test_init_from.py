"""train.init_checkpoint: weights from another run's workdir or from a converted backbone checkpoint."""

import jax
import numpy as np
import pytest
from flax import nnx

from mvlad_jax.errors import ConfigError
from mvlad_jax.models.mvlad import MVLAD
from mvlad_jax.sharding import make_mesh
from mvlad_jax.train.checkpoint import RunCheckpoints
from mvlad_jax.train.state import init_from
from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
from mvlad_jax.train.state import abstract_train_state, init_train_state

from tests.helpers.train import tiny_config


@pytest.fixture(scope="module")
def setup():
  config = tiny_config("vision.enabled=false", "data.use_images=false", "train.trainable=action_rows")
  mesh = make_mesh(config.mesh)
  tx = make_optimizer(config.train, 10)
  factory = lambda rngs: MVLAD(config, rngs=rngs)  # noqa: E731
  trainable = trainable_filter(config)
  _, fresh, _ = init_train_state(factory, trainable, tx, mesh, config.mesh.logical_axis_rules, seed=0)
  _, abstract, _ = abstract_train_state(factory, trainable, tx, mesh, config.mesh.logical_axis_rules)
  return config, mesh, tx, fresh, abstract


def test_from_a_stage_one_workdir(setup, tmp_path):
  config, mesh, tx, fresh, abstract = setup
  trained = fresh.replace(step=fresh.step + 7, params=jax.tree.map(lambda x: x + 1.0, fresh.params),
                          frozen=jax.tree.map(lambda x: x * 2.0, fresh.frozen),
                          opt_state=jax.tree.map(lambda x: x + 3, fresh.opt_state))
  checkpoints = RunCheckpoints(tmp_path, keep=1)
  checkpoints.save(7, trained, {"position": 7}, config)
  checkpoints.close()
  started = init_from(str(tmp_path), fresh, abstract, tx, mesh)
  for a, b in zip(jax.tree.leaves(trained.params) + jax.tree.leaves(trained.frozen),
                  jax.tree.leaves(started.params) + jax.tree.leaves(started.frozen)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert int(started.step) == 0
  for a, b in zip(jax.tree.leaves(fresh.opt_state), jax.tree.leaves(started.opt_state)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # optimiser state afresh


def test_from_a_converted_backbone(setup, tmp_path):
  from mvlad_jax.checkpoint import save_checkpoint
  from mvlad_jax.models.llada import LLaDA
  config, mesh, tx, fresh, abstract = setup
  with nnx.use_eager_sharding(False):
    backbone = LLaDA(config.model, config.lora, rngs=nnx.Rngs(5))
  save_checkpoint(tmp_path / "llada", config, backbone, kind="llada")
  started = init_from(str(tmp_path / "llada"), fresh, abstract, tx, mesh)
  np.testing.assert_array_equal(np.asarray(started.frozen["backbone"]["text_embed"]),
                                np.asarray(backbone.text_embed[...]))
  np.testing.assert_array_equal(np.asarray(started.params["backbone"]["extra_embed"]),
                                np.asarray(backbone.extra_embed[...]))
  assert not np.array_equal(np.asarray(fresh.frozen["backbone"]["text_embed"]), np.asarray(backbone.text_embed[...]))


def test_unknown_source_is_a_config_error(setup, tmp_path):
  config, mesh, tx, fresh, abstract = setup
  with pytest.raises(ConfigError, match="neither a training workdir"):
    init_from(str(tmp_path), fresh, abstract, tx, mesh)
