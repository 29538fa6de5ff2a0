"""Action rows from E.npz (issue 13 items 7-9): scaled to the text rows' statistics by default, the output rows from
E as an option, code-less extra rows refused at config load, and E read after init (never inside MVLAD.__init__, so
eval_shape and the jitted init touch no file); a checkpoint's trained rows are kept."""

import dataclasses

import jax
import numpy as np
import pytest
from flax import nnx

from mvlad_jax.actions.embeddings import save_action_embeddings
from mvlad_jax.config import load_config
from mvlad_jax.errors import ConfigError
from mvlad_jax.models.mvlad import MVLAD
from mvlad_jax.sharding import make_mesh
from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
from mvlad_jax.train.state import action_row_arrays, init_train_state, overlay_action_embeddings

from tests.helpers.train import TINY_OVERRIDES, tiny_config


def _state(config):
  mesh = make_mesh(config.mesh, jax.devices()[:1])
  return init_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable_filter(config),
                          make_optimizer(config.train, 10), mesh, config.mesh.logical_axis_rules, seed=0)


def _leaf(tree, name):
  return np.asarray(tree["backbone"][name])


@pytest.fixture(scope="module")
def embedded(tmp_path_factory):
  """A tiny config whose E.npz rows are far off the text rows' scale (std 5, mean 3, like an unconstrained E)."""
  config = tiny_config("train.trainable=action_rows,projector,camera_embed")
  rows = np.random.default_rng(0).normal(3.0, 5.0, (config.action.num_codes, config.model.d_model)).astype(np.float32)
  path = tmp_path_factory.mktemp("e") / "E.npz"
  save_action_embeddings(path, rows, None, {})
  return dataclasses.replace(config, action=dataclasses.replace(config.action, embedding_path=str(path))), rows


def test_rows_scaled_to_the_text_rows_by_default(embedded):
  config, rows = embedded
  assert config.action.embedding_scale == "text_rows" and not config.action.output_rows_from_embeddings
  graphdef, state, _ = _state(config)
  fresh_head = _leaf(state.params, "extra_head")
  state = overlay_action_embeddings(config, state)
  table, text = _leaf(state.params, "extra_embed"), _leaf(state.frozen, "text_embed")
  np.testing.assert_allclose([table.mean(), table.std()], [text.mean(), text.std()], rtol=1e-3, atol=1e-6)
  # one scale and one shift: E's geometry (pairwise distance ratios) is kept
  assert np.corrcoef(table.ravel(), rows.ravel())[0, 1] > 0.99999
  np.testing.assert_array_equal(_leaf(state.params, "extra_head"), fresh_head)  # output rows untouched by default


def test_output_rows_from_embeddings_option(embedded):
  config, rows = embedded
  config = dataclasses.replace(config, action=dataclasses.replace(config.action, output_rows_from_embeddings=True))
  _, state, _ = _state(config)
  state = overlay_action_embeddings(config, state)
  head, lm_head = _leaf(state.params, "extra_head"), _leaf(state.frozen, "lm_head")
  assert head.shape == (config.model.d_model, config.action.num_codes)
  np.testing.assert_allclose([head.mean(), head.std()], [lm_head.mean(), lm_head.std()], rtol=1e-3, atol=1e-6)
  assert np.corrcoef(head.T.ravel(), rows.ravel())[0, 1] > 0.99999


def test_checkpoint_rows_are_kept(embedded):
  """Rows a checkpoint replaced after init (stage 1 -> stage 2) are not overwritten by E."""
  config, _ = embedded
  _, state, _ = _state(config)
  fresh = action_row_arrays(state)
  trained = jax.tree.map(lambda x: x + 1.0, state.params)  # what init_from leaves: new arrays
  state = state.replace(params=trained)
  after = overlay_action_embeddings(config, state, fresh)
  np.testing.assert_array_equal(_leaf(after.params, "extra_embed"), _leaf(trained, "extra_embed"))


def test_model_construction_reads_no_file(tmp_path):
  """E is loaded after init: building the model (eval_shape here) with a missing E.npz does not touch it."""
  config = tiny_config(f"action.embedding_path={tmp_path / 'missing.npz'}")
  abstract = nnx.eval_shape(lambda: MVLAD(config, rngs=nnx.Rngs(0)))
  assert abstract.backbone.extra_embed.shape == (config.action.num_codes, config.model.d_model)


def test_codeless_extra_rows_refused_at_config_load():
  with pytest.raises(ConfigError, match="model.extra_vocab_size 65 exceeds action.num_codes 64"):
    load_config("configs/tiny.py", TINY_OVERRIDES + ("model.extra_vocab_size=65",))
  with pytest.raises(ConfigError, match="action.embedding_scale"):
    load_config("configs/tiny.py", ("action.embedding_scale=huge",))
