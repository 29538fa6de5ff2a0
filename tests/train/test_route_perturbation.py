"""data.route_perturbation (train/step.py): the car moved off its route in training, its future bent back to it.
Checked against a numpy transcription of the docstring's geometry, written here from the formulas."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mvlad_jax.actions.codebook import Codebook, decode_trajectory, save_codebook
from mvlad_jax.data.route import ROUTE_AHEAD_M
from mvlad_jax.data.sequences import EGO_SCALES, ego_vector_size
from mvlad_jax.errors import ConfigError
from mvlad_jax.layout import SequenceLayout
from mvlad_jax.train.step import REJOIN_MIN_M, batch_shardings, route_perturbation

from tests.helpers.train import first_step_loss, tiny_config

P = 4  # tiny_config's data.past_steps
F = ego_vector_size(P, True)


def _config(*extra):
  return tiny_config("data.ego_state=embed", "data.ego_slots=3", "vision.enabled=false", "data.use_images=false",
                     "lora.enabled=false", "data.route_input=true", *extra)


def _codebook(n, mode="waypoint"):
  return Codebook(_centroids(n).astype(np.float32), mode)


def _centroids(n):
  """A grid of codes 0.5 m apart, so the nearest code of a point is known to within 0.25 m."""
  xs, ys = np.meshgrid(np.arange(-1.0, 40.0, 0.5), np.arange(-6.0, 6.01, 0.5))
  grid = np.stack([xs.ravel(), ys.ravel()], axis=1)
  return grid[np.linspace(0, len(grid) - 1, n).astype(int)] if n < len(grid) else grid


def _batch(config, b, speed=5.0):
  layout = SequenceLayout.from_config(config)
  T = layout.num_actions
  rng = np.random.default_rng(0)
  future = np.stack([speed * 0.5 * np.arange(1, T + 1), np.zeros(T)], axis=1)[None].repeat(b, 0)
  features = rng.normal(size=(b, F)).astype(np.float32)
  route = np.stack([np.asarray(ROUTE_AHEAD_M), np.zeros(len(ROUTE_AHEAD_M))], axis=1)
  features[:, ego_vector_size(P):] = (route / EGO_SCALES["position"]).reshape(-1)
  valid = np.ones((b, F), np.float32)
  valid[:, -2:] = 0.0  # the last route point past the route's end
  features[:, -2:] = 0.0
  tokens = np.full((b, layout.length), 7, np.int32)
  tokens[:, layout.action_start:layout.reasoning_start] = layout.text_vocab_size + 1
  return {"token_ids": jnp.asarray(tokens), "ego_features": jnp.asarray(features), "ego_valid": jnp.asarray(valid),
          "future_waypoints": jnp.asarray(future, jnp.float32), "future_valid": jnp.ones((b, T), jnp.int32)}


def _numpy_path_back(future, e, psi):
  """The docstring, by hand: shift sideways by the Hermite cubic d(x), then view from the pose (0, e), heading psi."""
  L = max(future[:, 0].max(), REJOIN_MIN_M)
  out = []
  for x, y in future:
    u = min(max(x / L, 0.0), 1.0)
    d = e * (2 * u**3 - 3 * u**2 + 1) + L * np.tan(psi) * (u**3 - 2 * u**2 + u)
    out.append(_view(np.array([x, y + d]), e, psi))
  return np.array(out)


def _view(point, e, psi):
  dx, dy = point[0], point[1] - e
  return np.array([np.cos(psi) * dx + np.sin(psi) * dy, -np.sin(psi) * dx + np.cos(psi) * dy])


def test_the_moved_sample_reads_the_route_from_its_new_pose_and_learns_the_path_back():
  config = _config("data.route_perturbation=1.0", "data.route_perturbation_m=2.0", "data.route_perturbation_deg=5")
  layout = SequenceLayout.from_config(config)
  centroids = _centroids(10_000)
  batch = _batch(config, b=64)
  out = route_perturbation(config, _codebook(10_000), jax.random.key(3), batch)
  features, tokens = np.asarray(out["ego_features"]), np.asarray(out["token_ids"])
  start, scale = ego_vector_size(P), EGO_SCALES["position"]
  np.testing.assert_array_equal(features[:, :start], np.asarray(batch["ego_features"])[:, :start])  # past, speed stay
  np.testing.assert_array_equal(features[:, -2:], 0.0)  # an unknown route point stays unknown
  np.testing.assert_array_equal(np.asarray(out["ego_valid"]), np.asarray(batch["ego_valid"]))
  keep = np.ones(layout.length, bool)
  keep[layout.action_start:layout.reasoning_start] = False
  np.testing.assert_array_equal(tokens[:, keep], np.asarray(batch["token_ids"])[:, keep])
  offsets = []
  for i in range(len(features)):
    route = features[i, start:].reshape(-1, 2)[:-1] * scale
    # The route is the line y = 0 of the logged frame: from the moved pose its first point recovers (e, psi).
    psi = -np.arctan2(route[1, 1] - route[0, 1], route[1, 0] - route[0, 0])
    e = -(route[0, 1] + ROUTE_AHEAD_M[0] * np.sin(psi)) / np.cos(psi)
    logged = np.stack([np.asarray(ROUTE_AHEAD_M[:-1]), np.zeros(len(ROUTE_AHEAD_M) - 1)], axis=1)
    np.testing.assert_allclose(route, [_view(p, e, psi) for p in logged], atol=1e-4)
    assert abs(e) <= 2.0 + 1e-4 and abs(psi) <= np.deg2rad(5) + 1e-6
    back = _numpy_path_back(np.asarray(batch["future_waypoints"])[i], e, psi)
    codes = tokens[i, layout.action_start:layout.reasoning_start] - layout.text_vocab_size
    np.testing.assert_allclose(centroids[codes], back, atol=0.26)  # the nearest code of the 0.5 m grid
    offsets.append(e)
  assert np.std(offsets) > 0.8  # uniform on [-2, 2]: sd 1.15


def test_a_displacement_codebook_encodes_the_path_back_by_its_steps():
  """In displacement mode the re-encoded codes are the path back's steps, closed loop (codebook.encode_trajectory):
  their running sum stays within the grid's resolution of the path at every waypoint."""
  config = _config("data.route_perturbation=1.0")
  layout = SequenceLayout.from_config(config)
  steps = Codebook(np.stack(np.meshgrid(np.arange(-1.0, 9.0, 0.25), np.arange(-3.0, 3.01, 0.25)), -1)
                   .reshape(-1, 2).astype(np.float32), "displacement")
  batch = _batch(config, b=16)
  out = route_perturbation(config, steps, jax.random.key(5), batch)
  codes = np.asarray(out["token_ids"])[:, layout.action_start:layout.reasoning_start] - layout.text_vocab_size
  features, start = np.asarray(out["ego_features"]), ego_vector_size(P)
  for i in range(16):
    route = features[i, start:].reshape(-1, 2)[:-1] * EGO_SCALES["position"]
    psi = -np.arctan2(route[1, 1] - route[0, 1], route[1, 0] - route[0, 0])
    e = -(route[0, 1] + ROUTE_AHEAD_M[0] * np.sin(psi)) / np.cos(psi)
    back = _numpy_path_back(np.asarray(batch["future_waypoints"])[i], e, psi)
    np.testing.assert_allclose(decode_trajectory(steps, codes[i]), back, atol=0.13)


def test_a_sideways_offset_rejoins_the_route_by_the_rejoin_distance():
  """No heading error, up to 2 m to the side at 5 m/s: the future's last waypoint (15 m ahead, past REJOIN_MIN_M) is
  back on the route, -e to the side of the moved car (hand-derived, not the transcription); the nearer ones lie
  between, moving monotonically toward it."""
  config = _config("data.route_perturbation=1.0", "data.route_perturbation_deg=0")
  layout = SequenceLayout.from_config(config)
  centroids = _centroids(10_000)
  out = route_perturbation(config, _codebook(10_000), jax.random.key(7), _batch(config, b=32))
  start = ego_vector_size(P)
  for features, tokens in zip(np.asarray(out["ego_features"]), np.asarray(out["token_ids"])):
    e = -features[start + 1] * EGO_SCALES["position"]  # the route's first point is (5, -e) from the moved pose
    back = centroids[tokens[layout.action_start:layout.reasoning_start] - layout.text_vocab_size]
    np.testing.assert_allclose(back[-1], [15.0, -e], atol=0.26)
    if abs(e) > 1.0:  # beyond the grid's resolution: strictly toward the route, from the first waypoint on
      assert np.all(np.diff(back[:, 1]) * np.sign(e) <= 0) and abs(back[0, 1]) < abs(e)


def test_probability_and_off_by_default():
  config = _config("data.route_perturbation=0.25")
  batch = _batch(config, b=2000)
  out = route_perturbation(config, _codebook(400), jax.random.key(0), batch)
  moved = np.any(np.asarray(out["ego_features"]) != np.asarray(batch["ego_features"]), axis=1)
  assert abs(moved.mean() - 0.25) < 0.04
  assert route_perturbation(_config(), None, jax.random.key(0), batch) is batch
  assert "future_waypoints" in batch_shardings(config, jax.make_mesh((1, 1, 1), ("data", "fsdp", "tensor"),
                                                                      devices=jax.devices()[:1]))
  with pytest.raises(ConfigError, match="ego_vector's layout"):
    route_perturbation(config, _codebook(400), jax.random.key(0),
                       dict(batch, ego_features=batch["ego_features"][:, :-2]))


def test_bad_config():
  with pytest.raises(ConfigError, match="data.route_perturbation needs data.route_input"):
    tiny_config("data.ego_state=embed", "data.route_perturbation=0.5")
  with pytest.raises(ConfigError, match="data.route_perturbation"):
    _config("data.route_perturbation=1.5")


def test_the_train_step_trains_on_the_moved_samples(tmp_path):
  """With probability 1 the step's loss is that of p = 0 on the batch route_perturbation returns for the step's rng;
  a zero-size move changes nothing (the logged future's codes are its nearest codes)."""
  base = _config()
  save_codebook(_codebook(base.action.num_codes), tmp_path / "codebook.npz")
  common = (f"action.codebook_path={tmp_path / 'codebook.npz'}", "train.trainable=backbone,action_rows,ego_encoder")
  batch = {k: np.array(v) for k, v in _batch(base, b=8).items()}
  # The logged codes are the nearest codes of the logged future, as in a prepared split.
  codebook = _centroids(base.action.num_codes)
  nearest = np.linalg.norm(batch["future_waypoints"][:, :, None] - codebook[None, None], axis=-1).argmin(-1)
  layout = SequenceLayout.from_config(base)
  batch["token_ids"][:, layout.action_start:layout.reasoning_start] = layout.text_vocab_size + nearest
  batch.update(attention_mask=np.ones(batch["token_ids"].shape, bool), reasoning_mask=np.zeros(batch["token_ids"].shape,
               bool), action_mask=np.asarray(batch["token_ids"] >= base.model.vocab_size))
  moved_config = _config("data.route_perturbation=1.0", *common)
  step_rng = jax.random.fold_in(jax.random.fold_in(jax.random.key(moved_config.train.seed), 0), 2)
  moved = {k: np.asarray(v) for k, v in route_perturbation(
      moved_config, _codebook(base.action.num_codes), step_rng, {k: jnp.asarray(v) for k, v in batch.items()}).items()}
  losses = [first_step_loss(config, data) for config, data in (
      (moved_config, batch), (_config(*common), moved), (_config(*common), batch),
      (_config("data.route_perturbation=1.0", "data.route_perturbation_m=0", "data.route_perturbation_deg=0", *common),
       batch))]
  assert losses[0] == pytest.approx(losses[1], rel=1e-6) and abs(losses[0] - losses[2]) > 1e-6
  assert losses[3] == pytest.approx(losses[2], rel=1e-6)
