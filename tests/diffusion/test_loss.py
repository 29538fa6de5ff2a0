"""The masked-diffusion loss against a direct numpy computation; the masking process itself."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from mvlad_jax.config import load_config
from mvlad_jax.diffusion.loss import (diffusion_loss, noisy_tokens, sample_mask, soft_target_matrix,
                                     soft_target_sharpness, summarize,
                                     target_indices)
from mvlad_jax.layout import SequenceLayout
from mvlad_jax.models.mvlad import MVLAD

V_TEXT, V_ACTION = 512, 64


def _config(stage: int):
  return load_config("configs/tiny.py", [f"train.stage={stage}", "vision.enabled=false", "data.use_images=false",
                                         "model.num_layers=1"])


def _batch(rng, config, batch_size=3):
  I, Na = config.data.max_instruction_tokens, config.action.num_waypoints
  R = config.data.max_reasoning_tokens if config.train.stage == 2 else 0
  T = I + Na + R
  ids = rng.integers(7, V_TEXT, (batch_size, T)).astype(np.int32)
  ids[:, I:I + Na] = V_TEXT + rng.integers(0, V_ACTION, (batch_size, Na))
  attention = np.ones((batch_size, T), bool)
  condition = np.zeros((batch_size, T), bool)
  for b in range(batch_size):
    n = 20 + 7 * b
    condition[b, :n] = True
    attention[b, n:I] = False
  action = np.zeros((batch_size, T), bool)
  action[:, I:I + Na] = True
  reasoning = np.zeros((batch_size, T), bool)
  reasoning[:, I + Na:] = True
  ids[1, I + 2] = 3  # a future step without ground truth: the mask token in its action slot, not a target
  return dict(token_ids=ids, attention_mask=attention, condition_mask=condition, action_mask=action,
              reasoning_mask=reasoning), (I, Na, R)


def _log_softmax(x):
  x = x - x.max(-1, keepdims=True)
  return x - np.log(np.exp(x).sum(-1, keepdims=True))


def _reference_log_probs(model, batch, masked):
  """numpy log-probabilities of both heads at every position of x_t (masked positions -> mask token 3)."""
  noisy = dict(batch, token_ids=np.where(masked, 3, batch["token_ids"]))
  hidden = np.asarray(model.hidden(noisy), np.float64)
  return (_log_softmax(hidden @ np.asarray(model.backbone.lm_head[...], np.float64)),
          _log_softmax(hidden @ np.asarray(model.backbone.extra_head[...], np.float64)))


@pytest.mark.parametrize("stage", [1, 2])
def test_loss_equals_numpy(stage):
  config = _config(stage)
  rng = np.random.default_rng(stage)
  batch, (I, _, _) = _batch(rng, config)
  with nnx.use_eager_sharding(False):
    model = MVLAD(config, rngs=nnx.Rngs(0))
  target = batch["action_mask"] | batch["reasoning_mask"]
  masked = (rng.random(target.shape) < 0.5) & target
  masked[:, I] = True  # at least one masked action per sample
  p_mask = np.array([0.3, 0.71, 0.05], np.float32)
  loss, metrics = nnx.jit(lambda mdl, b, m, p: diffusion_loss(
      mdl, b, m, p, SequenceLayout.from_config(config)))(model, batch, masked, p_mask)

  # Reference: the hidden states of x_t, the two heads everywhere in numpy, CE at the masked targets.
  text_logp, action_logp = _reference_log_probs(model, batch, masked)
  ids = batch["token_ids"]
  is_action_target = batch["action_mask"] & (ids >= V_TEXT)
  is_target = is_action_target | batch["reasoning_mask"]
  per_sample, action_part, correct, counted = np.zeros(3), 0.0, 0, 0
  for b in range(3):
    n_target = is_target[b].sum()
    for i in range(ids.shape[1]):
      if not (masked[b, i] and is_target[b, i]):
        continue
      if is_action_target[b, i]:
        ce = -action_logp[b, i, ids[b, i] - V_TEXT]
        action_part += ce / p_mask[b] / n_target / 3
        correct += int(np.argmax(action_logp[b, i]) == ids[b, i] - V_TEXT)
        counted += 1
      else:
        ce = -text_logp[b, i, ids[b, i]]
      per_sample[b] += ce / p_mask[b] / n_target
  np.testing.assert_allclose(float(loss), per_sample.mean(), rtol=2e-5)
  np.testing.assert_allclose(float(metrics["action_loss"]), action_part, rtol=2e-5)
  summary = summarize(metrics)
  np.testing.assert_allclose(float(summary["action_accuracy"]), correct / counted, rtol=1e-6)
  if stage == 2:
    np.testing.assert_allclose(float(metrics["reasoning_loss"]), per_sample.mean() - action_part, rtol=5e-5)
  else:
    assert "reasoning_loss" not in metrics


def test_condition_never_masked_and_rate_follows_t():
  eps = 1e-3
  target = np.zeros((256, 400), bool)
  target[:, 100:] = True  # the first 100 positions are condition/padding
  masked, p_mask = jax.jit(lambda k: sample_mask(k, jnp.asarray(target), eps))(jax.random.key(0))
  masked, p_mask = np.asarray(masked), np.asarray(p_mask)
  assert not masked[:, :100].any()
  assert (p_mask >= eps).all() and (p_mask <= 1.0).all()
  # Per sample, the masked share of the 300 targets is Binomial(300, p_mask) / 300.
  share = masked[:, 100:].mean(1)
  sigma = np.sqrt(p_mask * (1 - p_mask) / 300) + 1e-3
  assert np.all(np.abs(share - p_mask) < 5 * sigma)
  # t ~ U(0, 1): p_mask covers its range uniformly (Kolmogorov-Smirnov distance).
  t = np.sort((p_mask - eps) / (1 - eps))
  assert np.max(np.abs(t - (np.arange(1, 257) / 256))) < 0.1
  ids = np.full(target.shape, 9, np.int32)
  noisy = np.asarray(noisy_tokens(jnp.asarray(ids), jnp.asarray(masked), 3))
  assert ((noisy == 3) == masked).all()


def test_target_indices_in_order():
  mask = np.array([[0, 1, 0, 1, 1], [1, 0, 0, 0, 0]], bool)
  indices, valid = target_indices(jnp.asarray(mask), 3)
  assert np.asarray(indices)[0].tolist() == [1, 3, 4]
  assert np.asarray(indices)[1, 0] == 0 and np.asarray(valid).tolist() == [[True] * 3, [True, False, False]]


def test_soft_targets_and_per_modality_balance_equal_numpy():
  """balance="per_modality" + geometry-aware soft targets against a numpy transcription of the formulas:
  q(j | i) = exp(-|c_j - c_i| / tau) / sum_j' exp(-|c_j' - c_i| / tau); CE = -sum_j q_j log p_j; each modality's
  sum over its masked targets weighted 1 / (p_mask_b n_modality_b), batch mean, the two added."""
  config = _config(2)
  rng = np.random.default_rng(7)
  batch, (I, _, _) = _batch(rng, config)
  with nnx.use_eager_sharding(False):
    model = MVLAD(config, rngs=nnx.Rngs(0))
  centroids = rng.uniform([-2, -10], [40, 10], (V_ACTION, 2))
  tau = 1.5
  soft = soft_target_matrix(centroids, tau, V_ACTION)
  distance = np.sqrt(((centroids[:, None] - centroids[None]) ** 2).sum(-1))
  q = np.exp(-distance / tau)
  q /= q.sum(1, keepdims=True)
  np.testing.assert_allclose(np.asarray(soft), q, rtol=1e-5, atol=1e-7)
  target = batch["action_mask"] | batch["reasoning_mask"]
  masked = (rng.random(target.shape) < 0.5) & target
  masked[:, I] = True
  p_mask = np.array([0.3, 0.71, 0.05], np.float32)
  loss, metrics = nnx.jit(lambda mdl, b, m, p, s: diffusion_loss(
      mdl, b, m, p, SequenceLayout.from_config(config), balance="per_modality", action_soft_targets=s))(
          model, batch, masked, p_mask, soft)

  text_logp, action_logp = _reference_log_probs(model, batch, masked)
  ids = batch["token_ids"]
  is_action = batch["action_mask"] & (ids >= V_TEXT)
  is_reasoning = batch["reasoning_mask"]
  action_part = reasoning_part = 0.0
  for b in range(3):
    for i in np.flatnonzero(masked[b] & is_action[b]):
      action_part += -(q[ids[b, i] - V_TEXT] * action_logp[b, i]).sum() / p_mask[b] / is_action[b].sum() / 3
    for i in np.flatnonzero(masked[b] & is_reasoning[b]):
      reasoning_part += -text_logp[b, i, ids[b, i]] / p_mask[b] / is_reasoning[b].sum() / 3
  np.testing.assert_allclose(float(metrics["action_loss"]), action_part, rtol=5e-5)
  np.testing.assert_allclose(float(metrics["reasoning_loss"]), reasoning_part, rtol=5e-5)
  np.testing.assert_allclose(float(loss), action_part + reasoning_part, rtol=5e-5)


def test_soft_target_sharpness_by_hand():
  """Three codes on a line at 0, 1 and 3 m, tau 1 m: row i's own share is 1 / sum_j exp(-|c_i - c_j|)."""
  centroids = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
  own = [1 / (1 + np.exp(-1) + np.exp(-3)), 1 / (np.exp(-1) + 1 + np.exp(-2)), 1 / (np.exp(-3) + np.exp(-2) + 1)]
  share, spacing = soft_target_sharpness(centroids, 1.0)
  np.testing.assert_allclose(share, np.median(own), rtol=1e-6)
  assert spacing == pytest.approx(1.0)
  assert soft_target_sharpness(centroids, 0.25)[0] > 0.95 > share


def test_soft_target_note_says_the_true_codes_share(tmp_path):
  from mvlad_jax.actions.codebook import Codebook, save_codebook
  from mvlad_jax.train.step import soft_target_note
  from tests.helpers.train import tiny_config

  save_codebook(Codebook(np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]], np.float32), "waypoint"), tmp_path / "c.npz")
  note = soft_target_note(tiny_config(f"action.codebook_path={tmp_path / 'c.npz'}", "train.action_soft_tau=1.0"))
  assert note == ("mvlad train: soft action targets, tau 1 m against a nearest-code spacing of 1.00 m (median): the "
                  "true code keeps 71% of its target")
  assert soft_target_note(tiny_config("train.action_soft_tau=0")) is None
