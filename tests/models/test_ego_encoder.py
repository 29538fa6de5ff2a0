"""The numeric ego-state encoder (data.ego_state="embed"): shapes, validity mask, the instruction slots it writes,
gradients reaching it, its own trainable group, a checkpoint round trip, the history dropout of training, and the
bad-input rules."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from mvlad_jax.checkpoint import load_checkpoint, save_checkpoint
from mvlad_jax.data.sequences import ego_history_columns, ego_vector, ego_vector_size
from mvlad_jax.errors import ConfigError, DataError
from mvlad_jax.models.ego_encoder import EgoEncoder
from mvlad_jax.models.mvlad import MVLAD, ego_feature_count
from mvlad_jax.train.optimizer import trainable_filter
from mvlad_jax.train.step import ego_history_dropout

from tests.helpers.train import first_step_loss, make_batch, tiny_config

F = ego_vector_size(4)


def _config(*extra):
  return tiny_config("data.ego_state=embed", "data.ego_slots=3", "vision.enabled=false", "data.use_images=false",
                     "lora.enabled=false",
                     "train.trainable=backbone,action_rows,ego_encoder", *extra)


def _batch(config, seed=0, b=2):
  rng = np.random.default_rng(seed)
  batch = make_batch(config, rng, batch_size=b)
  I, k = config.data.max_instruction_tokens, config.data.ego_slots
  batch["attention_mask"][:, I - k:I] = True
  batch["condition_mask"][:, I - k:I] = True
  batch["ego_features"] = rng.normal(size=(b, F)).astype(np.float32)
  batch["ego_valid"] = np.ones((b, F), np.float32)
  return batch


@pytest.fixture(scope="module")
def config():
  return _config()


@pytest.fixture(scope="module")
def model(config):
  with nnx.use_eager_sharding(False):
    return MVLAD(config, rngs=nnx.Rngs(0))


def test_ego_vector_layout_and_validity():
  features, valid = ego_vector(2, np.array([5.0, -1.5, 0.25]), np.array([[-4.0, 0.2], [-2.0, 0.1], [9.9, 9.9],
                                                                          [-0.5, 0.0]]),
                               np.array([1, 1, 0, 1]))
  assert features.shape == valid.shape == (F,)
  np.testing.assert_allclose(features[:6], [0.5, -0.5, 0.5, 0, 0, 1])
  np.testing.assert_allclose(features[6:], [-0.4, 0.02, -0.2, 0.01, 0, 0, -0.05, 0])  # the invalid pose reads 0
  np.testing.assert_array_equal(valid, [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 1, 1])
  _, valid = ego_vector(0, np.array([np.nan, np.nan, np.nan]), np.zeros((4, 2)), np.ones(4))
  np.testing.assert_array_equal(valid[:3], 0)  # no CAN bus / pose history: marked, not "standing still"


def test_ego_vector_with_the_route_appends_its_points_and_their_validity():
  route = np.array([[5.0, 0.5], [10.0, 1.0], [15.0, 2.0], [20.0, 3.0], [30.0, 6.0], [np.nan, np.nan]])
  features, valid = ego_vector(1, np.array([5.0, 0.0, 0.0]), np.zeros((4, 2)), np.ones(4), route,
                               np.array([1, 1, 1, 1, 1, 0]))
  assert features.shape == valid.shape == (ego_vector_size(4, route=True),) == (F + 12,)
  np.testing.assert_allclose(features[F:], [0.5, 0.05, 1.0, 0.1, 1.5, 0.2, 2.0, 0.3, 3.0, 0.6, 0.0, 0.0])
  np.testing.assert_array_equal(valid[F:], [1] * 10 + [0, 0])  # past the route's end: marked unknown
  without, _ = ego_vector(1, np.array([5.0, 0.0, 0.0]), np.zeros((4, 2)), np.ones(4))
  np.testing.assert_array_equal(features[:F], without)  # the rest of the vector is unchanged


def test_encoder_shapes_and_mask():
  encoder = EgoEncoder(F, 16, 3, 8, rngs=nnx.Rngs(0))
  x = np.random.default_rng(0).normal(size=(2, F)).astype(np.float32)
  ones = np.ones_like(x)
  out = np.asarray(encoder(x, ones))
  assert out.shape == (2, 3, 8) and out.dtype == np.float32
  masked = ones.copy()
  masked[:, 5] = 0
  y = x.copy()
  y[:, 5] = 123.0  # an invalid entry's value is never read ...
  np.testing.assert_array_equal(np.asarray(encoder(x, masked)), np.asarray(encoder(y, masked)))
  assert np.abs(np.asarray(encoder(x, masked)) - out).max() > 1e-4  # ... but its being invalid is
  with pytest.raises(DataError, match="ego_features"):
    encoder(x[:, :-1], ones[:, :-1])


def test_model_writes_the_last_slots_and_gradients_reach_the_encoder(config, model):
  batch = _batch(config)
  hidden = nnx.jit(lambda m, b: m.hidden(b))
  base = np.asarray(hidden(model, batch))
  other = dict(batch, ego_features=batch["ego_features"].copy())
  other["ego_features"][1] += 1.0
  changed = np.asarray(hidden(model, other))
  np.testing.assert_array_equal(base[0], changed[0])
  assert np.abs(base[1] - changed[1]).max() > 1e-4  # the backbone sees the ego state
  I, k = config.data.max_instruction_tokens, config.data.ego_slots
  tokens = dict(batch, token_ids=batch["token_ids"].copy())
  tokens["token_ids"][:, I - k:I] = 77  # the slots' token ids are replaced by the encoder's vectors
  np.testing.assert_allclose(np.asarray(hidden(model, tokens)), base, atol=1e-6)
  with pytest.raises(DataError, match="ego_features"):
    model.hidden({key: v for key, v in batch.items() if key != "ego_features"})

  def loss(m):
    return jnp.sum(m.hidden(batch)[:, I:] ** 2)

  grads = nnx.grad(loss, argnums=nnx.DiffState(0, trainable_filter(config)))(model)
  ego_grads = nnx.to_pure_dict(grads)["ego_encoder"]
  assert all(float(jnp.abs(g).max()) > 0 for g in jax.tree.leaves(ego_grads))


def test_its_own_trainable_group(config, model):
  def paths(filt):
    return {"/".join(map(str, p)) for p, _ in nnx.to_flat_state(nnx.state(model, filt))}

  ego = paths(trainable_filter(_config("train.trainable=ego_encoder")))
  assert ego == {"ego_encoder/w1", "ego_encoder/b1", "ego_encoder/w2", "ego_encoder/b2"}
  assert not ego & paths(trainable_filter(_config("train.trainable=backbone")))  # backbone excludes it
  assert ego <= paths(trainable_filter(config))


def test_checkpoint_round_trip(config, model, tmp_path):
  save_checkpoint(tmp_path / "ckpt", config, model, kind="mvlad")
  _, loaded = load_checkpoint(tmp_path / "ckpt")
  for name in ("w1", "b1", "w2", "b2"):
    np.testing.assert_array_equal(np.asarray(getattr(loaded.ego_encoder, name)[...]),
                                  np.asarray(getattr(model.ego_encoder, name)[...]))
  batch = _batch(config, seed=3)
  np.testing.assert_allclose(np.asarray(loaded.hidden(batch)), np.asarray(model.hidden(batch)), atol=1e-6)


def test_history_dropout_masks_the_past_motion_of_whole_samples():
  config = _config("data.ego_history_dropout=0.5")
  b = 4000
  batch = {"ego_features": jnp.asarray(np.random.default_rng(0).normal(size=(b, F)), jnp.float32),
           "ego_valid": jnp.ones((b, F), jnp.float32)}
  out = ego_history_dropout(config, jax.random.key(0), batch)
  valid, features = np.asarray(out["ego_valid"]), np.asarray(out["ego_features"])
  past = ego_history_columns(4)
  assert past.tolist() == [False, True, True, False, False, False] + [True] * 8  # acceleration, yaw rate, past
  assert ego_history_columns(4, route=True).tolist() == past.tolist() + [False] * 12  # the route stays
  np.testing.assert_array_equal(features[:, ~past], np.asarray(batch["ego_features"])[:, ~past])
  np.testing.assert_array_equal(valid[:, ~past], 1)  # speed and command stay
  dropped = valid[:, past].min(axis=1) == 0
  assert np.all(valid[dropped][:, past] == 0) and np.all(features[dropped][:, past] == 0)  # the whole past, as unknown
  np.testing.assert_array_equal(features[~dropped], np.asarray(batch["ego_features"])[~dropped])
  assert abs(dropped.mean() - 0.5) < 0.03
  assert ego_history_dropout(_config(), jax.random.key(0), batch) is batch  # off by default
  with pytest.raises(ConfigError, match="ego_vector's layout"):
    ego_history_dropout(config, jax.random.key(0), {k: v[:, :-2] for k, v in batch.items()})


def test_the_train_step_applies_the_history_dropout():
  """With probability 1 the step trains on the batch with its past masked: the same loss as p = 0 on that batch."""
  batch = _batch(_config(), b=8)
  masked = dict(batch, ego_features=np.where(ego_history_columns(4), 0.0, batch["ego_features"]).astype(np.float32),
                ego_valid=np.where(ego_history_columns(4), 0.0, batch["ego_valid"]).astype(np.float32))
  losses = [first_step_loss(config, data) for config, data in (
      (_config("data.ego_history_dropout=1.0"), batch), (_config(), masked), (_config(), batch))]
  assert losses[0] == pytest.approx(losses[1], rel=1e-6) and abs(losses[0] - losses[2]) > 1e-6


def test_bad_config():
  with pytest.raises(ConfigError, match="data.ego_history_dropout"):
    tiny_config("data.ego_history_dropout=1.5")
  with pytest.raises(ConfigError, match=r"data\.ego_state.*text, digits, embed"):
    tiny_config("data.ego_state=numbers")
  with pytest.raises(ConfigError, match="data.ego_slots"):
    tiny_config("data.ego_state=embed", "data.ego_slots=0")
  assert ego_feature_count(tiny_config("data.ego_state=embed", "data.ego_features=22")) == 22
  assert ego_feature_count(tiny_config("data.ego_state=embed", "data.route_input=true")) == F + 12
  with pytest.raises(ConfigError, match="data.route_input needs data.ego_state 'embed'"):
    tiny_config("data.route_input=true")
