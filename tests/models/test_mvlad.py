"""The assembled MVLAD: geometry-aware action rows, vision tokens attended, instruction padding not, vision-blind."""

import dataclasses

import numpy as np
import pytest
from flax import nnx

from mvlad_jax.errors import ConfigError, DataError
from mvlad_jax.models.mvlad import MVLAD, num_vision_tokens
from mvlad_jax.models.vision import tokens_per_camera

from tests.helpers.train import make_batch, tiny_config


def _build(config):
  with nnx.use_eager_sharding(False):
    return MVLAD(config, rngs=nnx.Rngs(0))


@pytest.fixture(scope="module")
def config():
  return tiny_config()


@pytest.fixture(scope="module")
def model(config):
  return _build(config)


@pytest.fixture(scope="module")
def hidden_fn(model):
  return nnx.jit(lambda m, batch: m.hidden(batch))


def test_vision_tokens_count_and_are_attended(config, model, hidden_fn):
  batch = make_batch(config, np.random.default_rng(0), batch_size=2)
  assert num_vision_tokens(config) == len(config.vision.cameras) * tokens_per_camera(config.vision)
  hidden = np.asarray(hidden_fn(model, batch))
  assert hidden.shape == batch["token_ids"].shape + (config.model.d_model,) and hidden.dtype == np.float32
  other = dict(batch, images=batch["images"].copy())
  other["images"][1] = 255 - other["images"][1]  # change sample 1's pictures only
  changed = np.asarray(hidden_fn(model, other))
  np.testing.assert_array_equal(hidden[0], changed[0])  # samples do not see each other
  assert np.abs(hidden[1] - changed[1]).max() > 1e-4  # every token region position sees the vision tokens
  assert (np.abs(hidden[1] - changed[1]).max(axis=-1) > 1e-6).all()


def test_instruction_padding_is_not_attended(config, model, hidden_fn):
  batch = make_batch(config, np.random.default_rng(1), batch_size=2)
  padding = ~batch["attention_mask"]
  assert padding.any()
  other = dict(batch, token_ids=np.where(padding, 77, batch["token_ids"]).astype(np.int32))
  a, b = np.asarray(hidden_fn(model, batch)), np.asarray(hidden_fn(model, other))
  real = batch["attention_mask"]
  np.testing.assert_allclose(a[real], b[real], rtol=1e-6, atol=1e-6)


def test_vision_blind_variant(config):
  blind_config = dataclasses.replace(config, vision=dataclasses.replace(config.vision, enabled=False),
                                     data=dataclasses.replace(config.data, use_images=False))
  blind = _build(blind_config)
  assert blind.vision is None and num_vision_tokens(blind_config) == 0
  batch = make_batch(blind_config, np.random.default_rng(2), batch_size=2)
  hidden = nnx.jit(lambda m, b: m.hidden(b))(blind, batch)
  assert hidden.shape == batch["token_ids"].shape + (config.model.d_model,)


def test_missing_images_is_a_data_error(config, model):
  batch = make_batch(config, np.random.default_rng(3), batch_size=1)
  del batch["images"]
  with pytest.raises(DataError, match="images"):
    model.hidden(batch)


@pytest.mark.parametrize("dim", [64, 16])
def test_action_rows_start_from_geometry_aware_embeddings(config, tmp_path, dim):
  import jax

  from mvlad_jax.actions.embeddings import save_action_embeddings
  from mvlad_jax.sharding import make_mesh
  from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
  from mvlad_jax.train.state import init_train_state, overlay_action_embeddings

  rng = np.random.default_rng(4)
  rows = rng.normal(size=(config.action.num_codes, dim)).astype(np.float32)
  projection = None if dim == config.model.d_model else rng.normal(size=(dim, config.model.d_model)).astype(np.float32)
  path = tmp_path / "E.npz"
  save_action_embeddings(path, rows, projection, {"test": True})
  seeded_config = dataclasses.replace(config, action=dataclasses.replace(config.action, embedding_path=str(path),
                                                                         embedding_scale="none"))
  mesh = make_mesh(seeded_config.mesh, jax.devices()[:1])
  graphdef, state, _ = init_train_state(lambda rngs: MVLAD(seeded_config, rngs=rngs), trainable_filter(seeded_config),
                                        make_optimizer(seeded_config.train, 10), mesh,
                                        seeded_config.mesh.logical_axis_rules, seed=0)
  state = overlay_action_embeddings(seeded_config, state)
  seeded = nnx.merge(graphdef, state.params, state.frozen)
  expected = rows if projection is None else rows @ projection
  np.testing.assert_allclose(np.asarray(seeded.backbone.extra_embed[...]), expected, rtol=1e-5, atol=1e-5)
  # The action ids read those rows.
  ids = config.model.vocab_size + np.array([[0, 5, config.action.num_codes - 1]], np.int32)
  np.testing.assert_allclose(np.asarray(seeded.backbone.embed(ids))[0], expected[[0, 5, -1]], rtol=1e-5, atol=1e-5)


def test_too_few_action_rows_is_a_config_error(config):
  bad = dataclasses.replace(config, model=dataclasses.replace(config.model, extra_vocab_size=8))
  with pytest.raises(ConfigError, match="extra_vocab_size"):
    _build(bad)
