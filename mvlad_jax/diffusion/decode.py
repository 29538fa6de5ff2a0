"""Masked-diffusion decoding of the plan (action tokens) and its explanation (reasoning tokens).

One jitted function; the denoising loop is a ``jax.lax.while_loop`` over a ``DecodeState``. Paper, "Inference
Process". Glossary:
  target positions  action_mask | reasoning_mask: set to the mask token at the start, filled in by the decoder.
  candidates        the masked target positions of the current *stage*; only they may be unmasked this step.
  stage             action_priority: 0 = actions, 1 = reasoning (no reasoning token is a candidate before every
                    action is unmasked); global_confidence: one stage over all targets; semi_ar: LLaDA's blocks of
                    ``block_length`` target positions in position order (actions first by the sequence layout).
  confidence        the probability of the chosen token under the modality's own distribution (softmax over the
                    text head without the mask token, or over the action head): the max probability when greedy,
                    LLaDA's ``low_confidence`` remasking score when sampling.
  stage schedule    StageSchedule (make_schedule): per batch, each target's stage and each stage's step budget.
  schedule          fixed: stage g with M_g targets and S_g steps unmasks M_g // S_g tokens per step, the first
                    M_g % S_g steps one more (LLaDA's get_num_transfer_tokens; S_g is capped at M_g so no step is
                    empty); threshold: the best candidate plus every candidate with confidence >= threshold
                    (Fast-dLLM).
  sampling          temperature 0: argmax; > 0: Gumbel-max argmax(logits + temperature * g), g ~ Gumbel(0, 1) drawn
                    with ``jax.random.fold_in(rng, step)`` (LLaDA's exp(l) / (-log u)^temperature in log space).
Action positions take the argmax over the action head only (token id = vocab_size + code), text positions over the
text head with the mask token excluded, so every output is a valid trajectory and text by construction. Positions
follow mvlad_jax.layout.SequenceLayout: the condition is [0, I) (I = instruction_tokens), the actions lead the suffix
[I, T); the reasoning length comes from the masks, not the layout.

Steps are global (the batch steps together) but done is per sample: a finished sample is frozen and its counters
stop. ``plan_only`` stops when every sample's actions are complete (time-to-trajectory).

The optional prefix cache (Fast-dLLM, approximate): the first step runs the full sequence and keeps the condition's
keys/values; later steps run only the suffix [I, T) against those stale keys/values (the condition
attends to the suffix, so they drift as targets are unmasked). With ``prefix_cache_refresh`` the first step of every
stage (action_priority: the first reasoning step; semi_ar: each block) runs the full sequence again and renews them,
as Fast-dLLM does per block. The forward of an MVLAD model (with or without vision) is mvlad_jax.diffusion.forward.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Union

import jax
import jax.numpy as jnp
from flax import struct

from mvlad_jax.config import DecodeConfig
from mvlad_jax.config_checks import check_config
from mvlad_jax.errors import ConfigError
from mvlad_jax.layout import SequenceLayout

POLICIES = ("action_priority", "global_confidence", "semi_ar")
SCHEDULES = ("fixed", "threshold")
READOUTS = ("code", "centroid")  # decode.action_readout (actions.codebook.read_trajectory)

# forward(tokens int32 [b, T]) -> (text_logits float32 [b, T, V_text], action_logits float32 [b, T, V_action]); the
# logits may also cover only the suffix [I, T) (length T - I), which saves the head on the condition.
ForwardFn = Callable[[jax.Array], tuple[jax.Array, jax.Array]]


@dataclasses.dataclass(frozen=True)
class CachedForward:
  """A forward split for the prefix cache.

  full(tokens [b, T]) -> (text_logits [b, T or T - I, V_text], action_logits [b, T or T - I, V_action], cache)
  suffix(cache, suffix_tokens [b, T - I]) -> (text_logits, action_logits) over the suffix.
  """

  full: Callable[[jax.Array], tuple[jax.Array, jax.Array, Any]]
  suffix: Callable[[Any, jax.Array], tuple[jax.Array, jax.Array]]


@struct.dataclass
class DecodeState:
  """Loop state; everything evolves per step (batch constants live in ``StageSchedule``)."""

  tokens: jax.Array  # int32 [b, T - I] the suffix (actions, reasoning); the condition never changes
  step: jax.Array  # int32 [] forward passes run so far
  rng: jax.Array  # key
  done: jax.Array  # bool [b]
  stage: jax.Array  # int32 [b] stage of the last step (-1 before the first)
  stage_step: jax.Array  # int32 [b] steps already spent in that stage
  unmask_step: jax.Array  # int32 [b, T - I] step at which a position was unmasked; -1 if never
  steps_to_trajectory: jax.Array  # int32 [b] forward passes until every action was unmasked (0 = not yet)
  total_steps: jax.Array  # int32 [b] forward passes until done (0 = not yet)
  action_probs: jax.Array  # float32 [b, N_a, V_action] code distribution each action position was committed with
  cache: Any = None  # prefix keys/values (prefix_cache only)

  @classmethod
  def make(cls, tokens: jax.Array, target_mask: jax.Array, action_mask: jax.Array, rng: jax.Array,
           mask_token_id: int, plan_only: bool, num_actions: int = 0, num_codes: int = 0) -> "DecodeState":
    batch = tokens.shape[0]
    tokens = jnp.where(target_mask, mask_token_id, tokens).astype(jnp.int32)
    done_mask = action_mask if plan_only else target_mask
    return cls(
        tokens=tokens, step=jnp.zeros((), jnp.int32), rng=rng, done=~jnp.any(done_mask, axis=1),
        stage=jnp.full((batch,), -1, jnp.int32), stage_step=jnp.zeros((batch,), jnp.int32),
        unmask_step=jnp.full(tokens.shape, -1, jnp.int32), steps_to_trajectory=jnp.zeros((batch,), jnp.int32),
        total_steps=jnp.zeros((batch,), jnp.int32),
        action_probs=jnp.zeros((batch, num_actions, num_codes), jnp.float32))


@struct.dataclass
class StageSchedule:
  """Per-batch constants of a decode: which positions are targets, their stages and each stage's step budget.
  Positions are those of the suffix [I, T) (I = layout.instruction_tokens)."""

  target_mask: jax.Array  # bool [b, T - I]
  action_mask: jax.Array  # bool [b, T - I]
  stage_of_position: jax.Array  # int32 [b, T - I] (meaningful on targets)
  first_stage_steps: jax.Array  # int32 [b] S_0
  later_stage_steps: jax.Array  # int32 [b] S_g for g >= 1


@struct.dataclass
class DecodeOutput:
  token_ids: jax.Array  # int32 [b, T]
  action_codes: jax.Array  # int32 [b, N_a] codebook ids
  reasoning_ids: jax.Array  # int32 [b, R] (still masked in plan_only mode)
  steps_to_trajectory: jax.Array  # int32 [b] forward passes until the trajectory was complete
  total_steps: jax.Array  # int32 [b] forward passes until the sample was done
  unmask_step: jax.Array  # int32 [b, T] step at which each position was unmasked (-1: not a target / not yet)
  # float32 [b, N_a, V_action]: softmax of the action head at the step each action position was committed (the
  # input of decode.action_readout="centroid"; zeros where never committed).
  action_probs: jax.Array


def validate_config(config: DecodeConfig) -> None:
  """Raises ConfigError naming the first bad decode.* field: load_config's ranges and choices (config_checks), for a
  DecodeConfig built in code."""
  check_config(config, "DecodeConfig", "decode.")


def make_schedule(action_mask: jax.Array, reasoning_mask: jax.Array, config: DecodeConfig) -> StageSchedule:
  """The stages of every target position and each stage's step budget (fixed schedule)."""
  action_mask = action_mask.astype(bool)
  target_mask = action_mask | reasoning_mask.astype(bool)
  num_actions = jnp.sum(action_mask, axis=1).astype(jnp.int32)  # [b]
  num_targets = jnp.sum(target_mask, axis=1).astype(jnp.int32)  # [b]
  steps = jnp.int32(config.steps)
  if config.policy == "action_priority":
    stage = jnp.where(action_mask, 0, 1).astype(jnp.int32)
    has_reasoning = num_targets > num_actions
    if config.action_steps > 0:
      first = jnp.full_like(num_actions, config.action_steps)
    elif config.action_steps == 0:  # the default: one step per action token, most confident first (the paper)
      first = jnp.maximum(num_actions, 1)
    else:  # -1: proportional share of the steps, rounded half up, leaving the reasoning at least one
      first = (steps * num_actions + num_targets // 2) // jnp.maximum(num_targets, 1)
      first = jnp.where(has_reasoning, jnp.clip(first, 1, jnp.maximum(steps - 1, 1)), steps)
    later = jnp.maximum(steps - first, 1)
  elif config.policy == "global_confidence":
    stage = jnp.zeros(target_mask.shape, jnp.int32)
    first = later = jnp.full_like(num_actions, config.steps)
  else:  # semi_ar: blocks of block_length target positions in position order
    rank = jnp.cumsum(target_mask, axis=1, dtype=jnp.int32) - 1  # [b, T]
    stage = jnp.maximum(rank, 0) // config.block_length
    num_blocks = (num_targets + config.block_length - 1) // config.block_length
    first = later = jnp.maximum(steps // jnp.maximum(num_blocks, 1), 1)
  return StageSchedule(target_mask=target_mask, action_mask=action_mask, stage_of_position=stage,
                       first_stage_steps=first.astype(jnp.int32), later_stage_steps=later.astype(jnp.int32))


def action_step_budget(config: DecodeConfig, num_actions: int, num_reasoning: int) -> int:
  """Forward passes the fixed schedule gives the action tokens of one sample with ``num_actions`` action and
  ``num_reasoning`` reasoning targets: make_schedule's budget of the stage(s) holding the actions, capped as decode_step
  caps it (no step is empty). Under global_confidence the actions share every step with the reasoning."""
  action_mask = jnp.zeros((1, num_actions + num_reasoning), bool).at[0, :num_actions].set(True)
  schedule = make_schedule(action_mask, ~action_mask, config)
  stages = [int(g) for g in jnp.unique(schedule.stage_of_position[0][action_mask[0]])]
  total = 0
  for g in stages:
    size = int(jnp.sum(schedule.target_mask[0] & (schedule.stage_of_position[0] == g)))
    budget = int(schedule.first_stage_steps[0] if g == 0 else schedule.later_stage_steps[0])
    total += min(max(budget, 1), max(size, 1))
  return total


def _first_argmax(x: jax.Array, top: jax.Array) -> jax.Array:
  """jnp.argmax(x, -1) (first index of the max) as two plain reductions: XLA:CPU's variadic argmax reduce is ~7x
  slower than a max plus a min over float indices (exact below 2^24 ids)."""
  ids = jax.lax.broadcasted_iota(jnp.float32, x.shape, x.ndim - 1)
  return jnp.min(jnp.where(x == top, ids, float(x.shape[-1])), axis=-1).astype(jnp.int32)


def _choose(logits: jax.Array, key: jax.Array, temperature: float) -> tuple[jax.Array, jax.Array]:
  """(chosen ids int32 [...], confidence float32 [...]) from logits float32 [..., V] (-inf rows excluded)."""
  top = jnp.max(logits, axis=-1, keepdims=True)
  normaliser = jnp.sum(jnp.exp(logits - top), axis=-1)  # softmax denominator over the allowed ids
  if temperature == 0.0:  # the choice is the max: its probability is 1 / normaliser
    return _first_argmax(logits, top), 1.0 / normaliser
  scores = logits + temperature * jax.random.gumbel(key, logits.shape, jnp.float32)
  choice = _first_argmax(scores, jnp.max(scores, axis=-1, keepdims=True))
  chosen_logit = jnp.take_along_axis(logits - top, choice[..., None], axis=-1)[..., 0]
  return choice, jnp.exp(chosen_logit) / normaliser


def current_stage(tokens: jax.Array, stages: StageSchedule, layout: SequenceLayout) -> jax.Array:
  """int32 [b]: the lowest stage that still has masked targets (int32 max when none)."""
  masked = stages.target_mask & (tokens == layout.mask_token_id)
  return jnp.min(jnp.where(masked, stages.stage_of_position, jnp.iinfo(jnp.int32).max), axis=1)


def decode_step(state: DecodeState, text_logits: jax.Array, action_logits: jax.Array, stages: StageSchedule,
                config: DecodeConfig, layout: SequenceLayout) -> DecodeState:
  """Unmasks this step's tokens given the suffix logits [b, T - I, V] of the current tokens (one forward pass)."""
  key_text, key_action = jax.random.split(jax.random.fold_in(state.rng, state.step))
  text_logits = text_logits.astype(jnp.float32).at[..., layout.mask_token_id].set(-jnp.inf)
  text_choice, text_confidence = _choose(text_logits, key_text, config.temperature)  # [b, T - I]
  code_choice, action_confidence = _choose(action_logits.astype(jnp.float32), key_action, config.temperature)
  is_action = stages.action_mask
  proposal = jnp.where(is_action, layout.text_vocab_size + code_choice, text_choice)  # int32 [b, T - I]
  confidence = jnp.where(is_action, action_confidence, text_confidence)  # float32 [b, T - I]

  masked = stages.target_mask & (state.tokens == layout.mask_token_id)  # [b, T - I]
  stage = current_stage(state.tokens, stages, layout)
  candidates = masked & (stages.stage_of_position == stage[:, None])
  num_candidates = jnp.sum(candidates, axis=1).astype(jnp.int32)
  scored = jnp.where(candidates, confidence, -jnp.inf)
  order = jnp.argsort(-scored, axis=1, stable=True)  # ties: lower position first
  rank = jnp.argsort(order, axis=1)  # [b, T - I] rank of each position by confidence

  stage_step = jnp.where(stage == state.stage, state.stage_step, 0)
  if config.schedule == "fixed":
    stage_size = jnp.sum(stages.target_mask & (stages.stage_of_position == stage[:, None]), axis=1).astype(jnp.int32)
    stage_steps = jnp.where(stage == 0, stages.first_stage_steps, stages.later_stage_steps)
    stage_steps = jnp.clip(stage_steps, 1, jnp.maximum(stage_size, 1))
    count = stage_size // stage_steps + (stage_step < stage_size % stage_steps)
    count = jnp.where(stage_step >= stage_steps - 1, num_candidates, jnp.minimum(count, num_candidates))
    selected = candidates & (rank < count[:, None])
  else:
    selected = candidates & ((scored >= config.threshold) | (rank == 0))
  active = ~state.done
  selected = selected & active[:, None]

  tokens = jnp.where(selected, proposal, state.tokens)
  n_a = state.action_probs.shape[1]
  committed = selected[:, :n_a, None]  # action positions lead the suffix (the sequence layout)
  action_probs = jnp.where(committed, jax.nn.softmax(action_logits[:, :n_a].astype(jnp.float32), axis=-1),
                           state.action_probs)
  unmask_step = jnp.where(selected, state.step, state.unmask_step)
  still_masked = tokens == layout.mask_token_id
  actions_complete = ~jnp.any(stages.action_mask & still_masked, axis=1)
  targets_complete = ~jnp.any(stages.target_mask & still_masked, axis=1)
  finished = actions_complete if config.plan_only else targets_complete
  steps_done = state.step + 1
  return state.replace(
      tokens=tokens, step=steps_done, done=state.done | finished,
      stage=jnp.where(active, stage, state.stage), stage_step=jnp.where(active, stage_step + 1, state.stage_step),
      unmask_step=unmask_step, action_probs=action_probs,
      steps_to_trajectory=jnp.where(active & actions_complete & (state.steps_to_trajectory == 0), steps_done,
                                    state.steps_to_trajectory),
      total_steps=jnp.where(active & finished, steps_done, state.total_steps))


def decode(forward: Union[ForwardFn, CachedForward], token_ids: jax.Array, action_mask: jax.Array,
           reasoning_mask: jax.Array, rng: jax.Array, *, config: DecodeConfig, layout: SequenceLayout) -> DecodeOutput:
  """Decodes the target positions of a batch (traceable: call it under jit, or use make_decoder).

  Args:
    forward: logits of the current tokens, or a CachedForward when config.prefix_cache. It may return logits over
      all T positions or over the suffix [I, T) only (cheaper: the condition is never decoded).
    token_ids: int32 [b, T] the sequence; target positions are overwritten with the mask token. Targets lie in the
      suffix [I, T) (the sequence layout); mask bits inside the condition are ignored.
    action_mask, reasoning_mask: bool [b, T] (the attention/condition masks are closed over by ``forward``).
    rng: a key (used only when config.temperature > 0).
  """
  validate_config(config)
  start = layout.instruction_tokens
  condition = token_ids[:, :start].astype(jnp.int32)  # [b, I] never changes
  stages = make_schedule(action_mask[:, start:], reasoning_mask[:, start:], config)  # all over the suffix [b, T - I]
  state = DecodeState.make(token_ids[:, start:], stages.target_mask, stages.action_mask, rng, layout.mask_token_id,
                           config.plan_only, layout.num_actions, layout.num_codes)
  max_steps = state.tokens.shape[1] + 1  # every step unmasks >= 1 token per unfinished sample

  def suffix_logits(logits: jax.Array) -> jax.Array:
    return logits[:, start:] if logits.shape[1] == token_ids.shape[1] and start else logits

  def full_pass(s: DecodeState) -> tuple[jax.Array, jax.Array, Any]:
    """Exact logits of the current tokens (and fresh prefix keys/values when caching)."""
    tokens = jnp.concatenate([condition, s.tokens], axis=1)  # [b, T]
    if isinstance(forward, CachedForward):
      text, action, cache = forward.full(tokens)
      cache = cache if config.prefix_cache else s.cache
    else:
      (text, action), cache = forward(tokens), s.cache
    return suffix_logits(text), suffix_logits(action), cache

  def cached_pass(s: DecodeState) -> tuple[jax.Array, jax.Array, Any]:
    """The suffix against the stored prefix keys/values (approximate)."""
    return (*forward.suffix(s.cache, s.tokens), s.cache)

  def step_logits(s: DecodeState) -> tuple[jax.Array, jax.Array, Any]:
    if not config.prefix_cache:
      return full_pass(s)
    if config.prefix_cache_refresh:  # Fast-dLLM: fresh keys/values when a stage (block) begins
      stage_begins = jnp.any(~s.done & (current_stage(s.tokens, stages, layout) != s.stage))
      return jax.lax.cond(stage_begins, full_pass, cached_pass, s)
    return cached_pass(s)

  def step(s: DecodeState, logits: tuple[jax.Array, jax.Array, Any]) -> DecodeState:
    text_logits, action_logits, cache = logits
    return decode_step(s.replace(cache=cache), text_logits, action_logits, stages, config, layout)

  if config.prefix_cache:
    if not isinstance(forward, CachedForward):
      raise ConfigError("decode.prefix_cache=true needs a CachedForward (mvlad_jax.diffusion.forward)")
    state = step(state, full_pass(state))  # the first step fills the cache (the loop carries its shapes)

  def cond(s: DecodeState) -> jax.Array:
    return (s.step < max_steps) & ~jnp.all(s.done)

  def body(s: DecodeState) -> DecodeState:
    return step(s, step_logits(s))

  state = jax.lax.while_loop(cond, body, state)
  never = jnp.full(condition.shape, -1, jnp.int32)
  return DecodeOutput(
      token_ids=jnp.concatenate([condition, state.tokens], axis=1),
      action_codes=state.tokens[:, :layout.num_actions] - layout.text_vocab_size,
      reasoning_ids=state.tokens[:, layout.num_actions:], steps_to_trajectory=state.steps_to_trajectory,
      total_steps=state.total_steps, unmask_step=jnp.concatenate([never, state.unmask_step], axis=1),
      action_probs=state.action_probs)


def make_decoder(build_forward: Callable[[Any, dict], Union[ForwardFn, CachedForward]], config: DecodeConfig,
                 layout: SequenceLayout) -> Callable[[Any, dict, jax.Array], DecodeOutput]:
  """A jitted ``decode_batch(forward_args, batch, rng) -> DecodeOutput``.

  ``build_forward(forward_args, batch)`` runs inside the trace and returns the forward (e.g. merging an nnx graphdef
  with the state in forward_args and closing over the batch's attention mask and images), so weights and batches are
  arguments, not constants. ``batch`` holds at least token_ids, action_mask and reasoning_mask.
  """
  validate_config(config)

  @jax.jit
  def decode_batch(forward_args: Any, batch: dict, rng: jax.Array) -> DecodeOutput:
    return decode(build_forward(forward_args, batch), batch["token_ids"], batch["action_mask"], batch["reasoning_mask"],
                  rng, config=config, layout=layout)

  return decode_batch
