"""A step-by-step Python/numpy reference of the decoding policies, written from the spec (LLaDA generate(),
Fast-dLLM's threshold rule, the paper's action-priority rule) one sample and one position at a time.

It shares only the random numbers with the code under test: the Gumbel noise of step s is
jax.random.gumbel(k, [b, T - condition_length, V]) for (k_text, k_action) = jax.random.split(jax.random.fold_in(rng,
s)), over the suffix that holds the targets.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import numpy as np


@dataclasses.dataclass
class ReferenceResult:
  tokens: np.ndarray  # int64 [b, T]
  unmask_step: np.ndarray  # int64 [b, T], -1 where never unmasked
  steps_to_trajectory: np.ndarray  # [b]
  total_steps: np.ndarray  # [b]


def llada_transfer_counts(num_masked: int, steps: int) -> list[int]:
  """LLaDA's get_num_transfer_tokens for one block, with steps capped at the number of tokens (no empty steps)."""
  steps = max(1, min(steps, num_masked))
  base, remainder = divmod(num_masked, steps)
  return [base + 1 if i < remainder else base for i in range(steps)]


def _stages(action: np.ndarray, target: np.ndarray, config) -> dict[int, int]:
  """{position: stage} of one sample's target positions."""
  positions = [p for p in range(len(target)) if target[p]]
  if config.policy == "action_priority":
    return {p: 0 if action[p] else 1 for p in positions}
  if config.policy == "global_confidence":
    return {p: 0 for p in positions}
  return {p: i // config.block_length for i, p in enumerate(positions)}


def _stage_budgets(stages: dict[int, int], action: np.ndarray, config) -> dict[int, int]:
  """{stage: steps} under the fixed schedule."""
  num_targets = len(stages)
  if config.policy == "action_priority":
    num_actions = sum(1 for p in stages if action[p])
    if config.action_steps > 0:
      first = config.action_steps
    elif config.action_steps == 0:
      first = max(num_actions, 1)
    elif num_targets == num_actions:
      first = config.steps
    else:
      first = math.floor(config.steps * num_actions / num_targets + 0.5)
      first = min(max(first, 1), max(config.steps - 1, 1))
    return {0: first, 1: max(config.steps - first, 1)}
  if config.policy == "global_confidence":
    return {0: config.steps}
  num_blocks = -(-num_targets // config.block_length)
  return {g: max(config.steps // max(num_blocks, 1), 1) for g in set(stages.values())}


def _pick(logits: np.ndarray, noise: np.ndarray, temperature: float) -> tuple[int, float]:
  """(choice, probability of the choice) for one position's logits (float64 softmax; -inf entries excluded)."""
  logits = logits.astype(np.float64)
  scores = logits if temperature == 0.0 else logits + temperature * noise.astype(np.float64)
  choice = int(np.argmax(scores))
  finite = np.isfinite(logits)
  top = logits[finite].max()
  probability = math.exp(logits[choice] - top) / float(np.sum(np.exp(logits[finite] - top)))
  return choice, probability


def reference_decode(forward: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], token_ids: np.ndarray,
                     action_mask: np.ndarray, reasoning_mask: np.ndarray, rng: jax.Array, config, *,
                     vocab_size: int, mask_token_id: int, condition_length: int) -> ReferenceResult:
  """Decodes with Python loops over steps, samples and positions; ``forward`` maps numpy tokens to numpy logits."""
  tokens = np.array(token_ids, dtype=np.int64)
  action_mask = np.asarray(action_mask, bool)
  target_mask = action_mask | np.asarray(reasoning_mask, bool)
  batch, length = tokens.shape
  tokens[target_mask] = mask_token_id
  unmask_step = np.full((batch, length), -1, np.int64)
  stages = [_stages(action_mask[i], target_mask[i], config) for i in range(batch)]
  budgets = [_stage_budgets(stages[i], action_mask[i], config) for i in range(batch)]
  current_stage = [None] * batch
  schedule: list[list[int]] = [[] for _ in range(batch)]  # remaining per-step counts of the current stage
  steps_to_trajectory = np.zeros(batch, np.int64)
  total_steps = np.zeros(batch, np.int64)

  def is_done(i: int) -> bool:
    region = action_mask[i] if config.plan_only else target_mask[i]
    return not any(tokens[i, p] == mask_token_id for p in range(length) if region[p])

  done = [is_done(i) for i in range(batch)]
  step = 0
  while not all(done) and step < length + 1:
    text_logits, action_logits = forward(tokens.astype(np.int32))
    key_text, key_action = jax.random.split(jax.random.fold_in(rng, step))
    text_noise = action_noise = None
    if config.temperature > 0.0:
      suffix = length - condition_length
      text_noise = np.asarray(jax.random.gumbel(key_text, (batch, suffix, text_logits.shape[-1]), np.float32))
      action_noise = np.asarray(jax.random.gumbel(key_action, (batch, suffix, action_logits.shape[-1]), np.float32))
    for i in range(batch):
      if done[i]:
        continue
      masked = [p for p in range(length) if target_mask[i, p] and tokens[i, p] == mask_token_id]
      stage = min(stages[i][p] for p in masked)
      candidates = [p for p in masked if stages[i][p] == stage]
      if stage != current_stage[i]:
        current_stage[i] = stage
        size = sum(1 for g in stages[i].values() if g == stage)
        schedule[i] = llada_transfer_counts(size, budgets[i][stage])
      proposals, confidences = {}, {}
      for p in candidates:
        if action_mask[i, p]:
          noise = None if action_noise is None else action_noise[i, p - condition_length]
          code, confidences[p] = _pick(action_logits[i, p], noise, config.temperature)
          proposals[p] = vocab_size + code
        else:
          row = np.array(text_logits[i, p], np.float64)
          row[mask_token_id] = -np.inf
          noise = None if text_noise is None else text_noise[i, p - condition_length]
          proposals[p], confidences[p] = _pick(row, noise, config.temperature)
      by_confidence = sorted(candidates, key=lambda p: (-confidences[p], p))
      if config.schedule == "fixed":
        count = schedule[i].pop(0) if len(schedule[i]) > 1 else len(candidates)
        chosen = by_confidence[:count]
      else:
        chosen = [by_confidence[0]] + [p for p in by_confidence[1:] if confidences[p] >= config.threshold]
      for p in chosen:
        tokens[i, p] = proposals[p]
        unmask_step[i, p] = step
      if steps_to_trajectory[i] == 0 and all(tokens[i, p] != mask_token_id for p in range(length) if action_mask[i, p]):
        steps_to_trajectory[i] = step + 1
      if is_done(i):
        done[i] = True
        total_steps[i] = step + 1
    step += 1
  return ReferenceResult(tokens=tokens, unmask_step=unmask_step, steps_to_trajectory=steps_to_trajectory,
                         total_steps=total_steps)
