"""The masked-diffusion training objective of MVLAD (LLaDA's SFT loss over action and reasoning targets).

Glossary of the masks (all bool [batch, T] over the token region of mvlad_jax.layout.SequenceLayout; built by
data/sequences.py):
  condition_mask  the real instruction tokens; never masked, never a target.
  attention_mask  what may be attended; False only on the instruction slot's padding.
  action_mask     the N_a action-token positions (target, action vocabulary; a slot holding no action id, i.e. a
                  future step without ground truth, is not a target).
  reasoning_mask  the reasoning positions incl. their EOS padding (target, text vocabulary); all False in stage 1.
  target_mask     action_mask | reasoning_mask: the positions that may be masked.
  masked          the target positions replaced by the mask token in this sample's noisy input x_t.

Objective (MVLAD-AD.tex "Training Process", eq. diff_loss, in LLaDA's SFT form, ../shared/reference/llada.md): per
sample t ~ U(0, 1), p_mask = (1 - eps) t + eps, every target position masked independently with probability p_mask;
  loss = mean_b [ sum_{i masked} CE_i / p_mask_b ] / n_target_b
where n_target_b counts the sample's target positions (``balance="joint"``). Options beyond the paper (measured in
docs/benchmarks.md, "Real trajectories" and "Demo"): ``balance="per_modality"`` normalises the action and the
reasoning sums each over its own targets (n_action_b, n_reasoning_b) and adds them, so that in stage 2 the plan keeps
the weight it had in stage 1 instead of N_a / (N_a + R) of it; ``action_soft_targets`` replaces the one-hot action
label by a row of a fixed distribution over codes (soft_target_matrix: geometry-aware, by centroid distance). Logits are computed only at the (statically many:
the layout's N_a and R) target positions: hidden states are gathered there first, then action positions go through
the action head (action vocabulary) and reasoning positions through the text head (text vocabulary), as the decoder
reads them.
"""

from __future__ import annotations

from typing import Callable, Mapping

import jax
import jax.numpy as jnp
import optax

from mvlad_jax.layout import SequenceLayout

Array = jax.Array
BALANCES = ("joint", "per_modality")


def sample_mask(rng: Array, target_mask: Array, eps: float) -> tuple[Array, Array]:
  """Draws t per sample and masks each target position with probability p_mask = (1 - eps) t + eps.

  Returns masked bool [b, T] (a subset of target_mask) and p_mask float32 [b].
  """
  t_rng, mask_rng = jax.random.split(rng)
  batch = target_mask.shape[0]
  t = jax.random.uniform(t_rng, (batch,), jnp.float32)
  p_mask = (1.0 - eps) * t + eps  # float32 [b]
  draws = jax.random.uniform(mask_rng, target_mask.shape, jnp.float32)
  masked = (draws < p_mask[:, None]) & target_mask
  return masked, p_mask


def noisy_tokens(token_ids: Array, masked: Array, mask_token_id: int) -> Array:
  """x_t: the clean token ids with the masked positions replaced by the mask token. int32 [b, T]."""
  return jnp.where(masked, jnp.int32(mask_token_id), token_ids)


def target_indices(mask: Array, count: int) -> tuple[Array, Array]:
  """The first ``count`` True positions of each row, in order: indices int32 [b, count] and valid bool [b, count].

  ``count`` is static (the layout's slot size), so the gather has a fixed shape; rows with fewer True positions get
  trailing invalid entries.
  """
  order = jnp.argsort(~mask, axis=1, stable=True)[:, :count].astype(jnp.int32)
  valid = jnp.take_along_axis(mask, order, axis=1)
  return order, valid


def _gather(x: Array, indices: Array) -> Array:
  """x [b, T, ...] at indices int32 [b, n] -> [b, n, ...]."""
  return jnp.take_along_axis(x, indices.reshape(indices.shape + (1,) * (x.ndim - 2)), axis=1)


def loss_from_hidden(
    hidden: Array,
    text_logits_fn: Callable[[Array], Array],
    action_logits_fn: Callable[[Array], Array],
    batch: Mapping[str, Array],
    masked: Array,
    p_mask: Array,
    layout: SequenceLayout,
    *,
    balance: str = "joint",
    action_soft_targets: Array | None = None,
) -> tuple[Array, dict[str, Array]]:
  """The loss given the hidden states of the noisy sequence. hidden float32 [b, T, d] over the token region.

  batch holds token_ids int32 [b, T] (the clean tokens) and action_mask / reasoning_mask bool [b, T]; masked bool
  [b, T] and p_mask float32 [b] come from ``sample_mask``; ``layout`` gives the vocabulary split and the static
  numbers of action (N_a) and reasoning (R, 0 in stage 1) targets. Returns (loss, metrics) with per-modality losses
  summing to the loss, and the masked action-token counts behind the accuracy.
  """
  token_ids = batch["token_ids"]
  text_vocab_size = layout.text_vocab_size
  # An action slot whose clean token is not an action id (a step without a valid future holds the mask token) is
  # not a target.
  action_mask = batch["action_mask"] & (token_ids >= text_vocab_size)
  reasoning_mask = batch["reasoning_mask"]

  def sample_weight(mask):
    """Each sample's weight on one masked token: 1 / (p_mask * n_b), then the batch mean. float32 [b]."""
    n = jnp.sum(mask, axis=1).astype(jnp.float32)
    return 1.0 / (p_mask * jnp.maximum(n, 1.0) * token_ids.shape[0])

  joint = sample_weight(action_mask | reasoning_mask)

  def modality(mask, count, logits_fn, label_offset, soft):
    indices, valid = target_indices(mask, count)  # int32 / bool [b, n]
    logits = logits_fn(_gather(hidden, indices)).astype(jnp.float32)  # float32 [b, n, V]
    labels = _gather(token_ids, indices) - label_offset  # int32 [b, n]
    labels = jnp.clip(labels, 0, logits.shape[-1] - 1)
    if soft is None:
      ce = optax.softmax_cross_entropy_with_integer_labels(logits, labels)  # float32 [b, n]
    else:  # rows of the soft-target matrix [N, V]
      ce = optax.softmax_cross_entropy(logits, jnp.take(soft, jnp.clip(labels, 0, soft.shape[0] - 1), axis=0))
    counted = valid & _gather(masked, indices)  # bool [b, n]
    weight = joint if balance == "joint" else sample_weight(mask)
    loss = jnp.sum(jnp.where(counted, ce, 0.0) * weight[:, None])
    correct = jnp.sum(counted & (jnp.argmax(logits, axis=-1) == labels))
    return loss, correct, jnp.sum(counted)

  modalities = [("action", action_mask, layout.num_actions, action_logits_fn, text_vocab_size, action_soft_targets)]
  if layout.reasoning_tokens > 0:
    modalities.append(("reasoning", reasoning_mask, layout.reasoning_tokens, text_logits_fn, 0, None))
  metrics, loss = {}, None
  for name, *args in modalities:
    part, correct, count = modality(*args)
    metrics.update({f"{name}_loss": part, f"{name}_correct": correct.astype(jnp.float32),
                    f"{name}_masked": count.astype(jnp.float32)})
    loss = part if loss is None else loss + part
  metrics["loss"] = loss
  return loss, metrics


def diffusion_loss(model, batch: Mapping[str, Array], masked: Array, p_mask: Array, layout: SequenceLayout, *,
                   balance: str = "joint", action_soft_targets: Array | None = None
                   ) -> tuple[Array, dict[str, Array]]:
  """Replaces the ``masked`` targets of ``batch`` by the mask token, runs ``model.hidden`` on x_t, returns the loss.

  ``model`` is an MVLAD-like module: hidden(batch) -> float32 [b, T, d]; backbone.text_logits / action_logits.
  The masks are drawn outside (``sample_mask`` over the whole global batch) so that gradient accumulation over
  micro-batches sees exactly the masks of one large batch.
  """
  hidden = model.hidden({**batch, "token_ids": noisy_tokens(batch["token_ids"], masked, layout.mask_token_id)})
  return loss_from_hidden(
      hidden, model.backbone.text_logits, model.backbone.action_logits, batch, masked, p_mask, layout,
      balance=balance, action_soft_targets=action_soft_targets)


def soft_target_matrix(centroids, tau: float, width: int) -> Array:
  """Geometry-aware soft targets: row i is q(j | code i) = exp(-|c_j - c_i| / tau) / Z over the N codes (tau in the
  centroids' unit, metres), zero-padded to ``width`` >= N columns (the action head's rows past N). float32 [N, width].
  """
  c = jnp.asarray(centroids, jnp.float32)
  q = jax.nn.softmax(-_distances(c) / tau, axis=-1)
  return jnp.pad(q, ((0, 0), (0, width - c.shape[0])))


def _distances(c: Array) -> Array:
  """Pairwise Euclidean distances [N, N] of centroids c [N, 2]."""
  return jnp.sqrt(jnp.maximum(jnp.sum((c[:, None] - c[None]) ** 2, axis=-1), 0.0))


def soft_target_sharpness(centroids, tau: float) -> tuple[float, float]:
  """(the median over codes of the share its own soft target puts on it, the median distance from a code to its
  nearest other code): whether tau suits the codebook's spacing (a tau several times the spacing spreads each target
  over tens of codes; docs/benchmarks.md "Closed loop")."""
  c = jnp.asarray(centroids, jnp.float32)
  q = soft_target_matrix(c, tau, c.shape[0])
  nearest = jnp.min(jnp.where(jnp.eye(c.shape[0], dtype=bool), jnp.inf, _distances(c)), axis=-1)
  return float(jnp.median(jnp.diagonal(q))), float(jnp.median(nearest))


def summarize(metrics: Mapping[str, Array]) -> dict[str, Array]:
  """Derived metrics from summed ones: masked action accuracy (and reasoning accuracy in stage 2)."""
  out = {k: v for k, v in metrics.items() if not k.endswith(("_correct", "_masked"))}
  out["action_accuracy"] = metrics["action_correct"] / jnp.maximum(metrics["action_masked"], 1.0)
  if "reasoning_correct" in metrics:
    out["reasoning_accuracy"] = metrics["reasoning_correct"] / jnp.maximum(metrics["reasoning_masked"], 1.0)
  return out
