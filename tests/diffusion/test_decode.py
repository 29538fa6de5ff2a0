"""The while_loop decoder against the step-by-step Python reference, and its invariants over 1,000+ decodes."""

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from mvlad_jax.config import DecodeConfig, load_config
from mvlad_jax.diffusion.decode import make_decoder, validate_config
from mvlad_jax.diffusion.forward import build_forward, make_forward
from mvlad_jax.errors import ConfigError
from mvlad_jax.layout import SequenceLayout
from mvlad_jax.models.mvlad import MVLAD

from tests.helpers.reference_decode import reference_decode

REPO = Path(__file__).resolve().parents[2]
REASONING = 16
# The vision-blind tiny model without LoRA (adapters start as no-ops; leaving them out compiles faster). Shorter slots
# than configs/tiny.py keep the tests fast; the decoder takes any layout.
CONFIG = load_config(REPO / "configs" / "tiny.py", [
    "vision.enabled=false", "data.use_images=false", "lora.enabled=false", "train.stage=2",
    "data.max_instruction_tokens=24", f"data.max_reasoning_tokens={REASONING}"])
MODEL = CONFIG.model
LAYOUT = SequenceLayout.from_config(CONFIG)


def make_batch(seed: int, batch: int, reasoning: int = REASONING) -> dict:
  """A batch in the sequences.py layout: [chat instruction | EOS pads (not attended)] [N_a actions] [reasoning]."""
  rng = np.random.default_rng(seed)
  cond, num_actions = LAYOUT.instruction_tokens, LAYOUT.num_actions
  length = cond + num_actions + reasoning
  token_ids = rng.integers(7, MODEL.vocab_size, (batch, length)).astype(np.int32)
  lengths = rng.integers(4, cond + 1, batch)
  positions = np.arange(length)
  attention_mask = ~((positions[None] >= lengths[:, None]) & (positions[None] < cond))
  token_ids[~attention_mask] = MODEL.eos_token_id
  condition_mask = positions[None] < lengths[:, None]
  action_mask = np.broadcast_to((positions >= cond) & (positions < cond + num_actions), (batch, length))
  reasoning_mask = np.broadcast_to(positions >= cond + num_actions, (batch, length))
  return dict(token_ids=token_ids, attention_mask=attention_mask, condition_mask=condition_mask,
              action_mask=action_mask.copy(), reasoning_mask=reasoning_mask.copy())


GRAPHDEF, _ = nnx.split(nnx.eval_shape(lambda: MVLAD(CONFIG, rngs=nnx.Rngs(0))))


def random_state(seed: int, sharpen: float = 1.0) -> nnx.State:
  """Random tiny-backbone weights; ``sharpen`` scales the heads so that confidences spread over (0, 1)."""
  return _random_state(jax.random.key(seed), sharpen)


@jax.jit
def _random_state(key: jax.Array, sharpen: float) -> nnx.State:
  model = MVLAD(CONFIG, rngs=nnx.Rngs(key))
  model.backbone.lm_head[...] = model.backbone.lm_head[...] * sharpen
  model.backbone.extra_head[...] = model.backbone.extra_head[...] * sharpen
  return nnx.state(model)


@pytest.fixture(scope="module")
def sharp_model():
  return random_state(0, 20.0)


@jax.jit
def _logits(state, tokens, mask):
  """The model's own logits over all T positions (MVLAD.logits), independent of the decoder's forward."""
  return nnx.merge(GRAPHDEF, state).logits({"token_ids": tokens, "attention_mask": mask})


def numpy_forward(state, attention_mask: np.ndarray):
  """The reference's forward: the same weights, one jitted call per step."""

  def forward(tokens: np.ndarray):
    text, action = _logits(state, jnp.asarray(tokens), jnp.asarray(attention_mask))
    return np.asarray(text), np.asarray(action)

  return forward


@functools.lru_cache(maxsize=None)
def decoder_for(config: DecodeConfig):
  build = build_forward(GRAPHDEF, cached=config.prefix_cache)
  return make_decoder(build, config, LAYOUT)


def run_decoder(state, batch: dict, config: DecodeConfig, seed: int = 0):
  out = decoder_for(config)(state, {k: jnp.asarray(v) for k, v in batch.items()}, jax.random.key(seed))
  return jax.tree.map(np.asarray, out)


CASES = [
    DecodeConfig(policy="action_priority", steps=8),
    DecodeConfig(policy="action_priority", steps=8, temperature=0.7),
    DecodeConfig(policy="action_priority", steps=10, action_steps=3, schedule="threshold", threshold=0.5),
    DecodeConfig(policy="action_priority", steps=6, plan_only=True, temperature=1.0),
    DecodeConfig(policy="global_confidence", steps=7),
    DecodeConfig(policy="global_confidence", steps=7, schedule="threshold", threshold=0.4, temperature=0.5),
    DecodeConfig(policy="semi_ar", steps=12, block_length=16),
    DecodeConfig(policy="semi_ar", steps=4, block_length=8, schedule="threshold", threshold=0.5, temperature=0.8),
]


@pytest.mark.parametrize("config", CASES, ids=lambda c: f"{c.policy}-{c.schedule}-t{c.temperature}-p{c.plan_only}")
def test_while_loop_equals_python_reference(sharp_model, config):
  batch = make_batch(1, 4)
  out = run_decoder(sharp_model, batch, config, seed=3)
  ref = reference_decode(numpy_forward(sharp_model, batch["attention_mask"]), batch["token_ids"],
                         batch["action_mask"], batch["reasoning_mask"], jax.random.key(3), config,
                         vocab_size=MODEL.vocab_size, mask_token_id=MODEL.mask_token_id,
                         condition_length=LAYOUT.instruction_tokens)
  np.testing.assert_array_equal(out.token_ids, ref.tokens)
  np.testing.assert_array_equal(out.unmask_step, ref.unmask_step)
  np.testing.assert_array_equal(out.steps_to_trajectory, ref.steps_to_trajectory)
  np.testing.assert_array_equal(out.total_steps, ref.total_steps)
  cond, n_a = LAYOUT.instruction_tokens, LAYOUT.num_actions
  np.testing.assert_array_equal(out.action_codes, ref.tokens[:, cond:cond + n_a] - MODEL.vocab_size)
  np.testing.assert_array_equal(out.reasoning_ids, ref.tokens[:, cond + n_a:])
  if config.schedule == "threshold":  # the sharpened heads make the threshold commit several tokens in some steps
    assert ref.total_steps.min() < int(batch["action_mask"][0].sum() + batch["reasoning_mask"][0].sum())


@pytest.mark.parametrize("config", [CASES[0], CASES[2], CASES[6]], ids=["priority", "threshold", "semi_ar"])
def test_per_sample_target_counts_match_reference(sharp_model, config):
  """Samples with different numbers of reasoning targets get their own schedules and finish on their own."""
  batch = make_batch(8, 4)
  for i in range(4):
    batch["reasoning_mask"][i, batch["reasoning_mask"].shape[1] - 4 * i:] = False
  out = run_decoder(sharp_model, batch, config)
  ref = reference_decode(numpy_forward(sharp_model, batch["attention_mask"]), batch["token_ids"],
                         batch["action_mask"], batch["reasoning_mask"], jax.random.key(0), config,
                         vocab_size=MODEL.vocab_size, mask_token_id=MODEL.mask_token_id,
                         condition_length=LAYOUT.instruction_tokens)
  np.testing.assert_array_equal(out.token_ids, ref.tokens)
  np.testing.assert_array_equal(out.unmask_step, ref.unmask_step)
  np.testing.assert_array_equal(out.total_steps, ref.total_steps)


def test_stage_one_layout_without_reasoning(sharp_model):
  config = DecodeConfig(policy="action_priority", steps=4)
  batch = make_batch(2, 3, reasoning=0)
  out = run_decoder(sharp_model, batch, config)
  ref = reference_decode(numpy_forward(sharp_model, batch["attention_mask"]), batch["token_ids"],
                         batch["action_mask"], batch["reasoning_mask"], jax.random.key(0), config,
                         vocab_size=MODEL.vocab_size, mask_token_id=MODEL.mask_token_id,
                         condition_length=LAYOUT.instruction_tokens)
  np.testing.assert_array_equal(out.token_ids, ref.tokens)
  assert out.reasoning_ids.shape == (3, 0)
  # decode.action_steps=0 (the default): one step per action token even when decode.steps (4) is smaller
  assert (out.steps_to_trajectory == 6).all() and (out.total_steps == 6).all()


def check_valid(out, batch: dict, policy: str) -> None:
  """Every target holds a token of its modality; the rest is untouched; action-priority order."""
  tokens, action, reasoning = out.token_ids, batch["action_mask"], batch["reasoning_mask"]
  target = action | reasoning
  assert not (tokens[target] == MODEL.mask_token_id).any()
  assert ((tokens[action] >= MODEL.vocab_size) & (tokens[action] < MODEL.vocab_size + MODEL.extra_vocab_size)).all()
  assert ((tokens[reasoning] >= 0) & (tokens[reasoning] < MODEL.vocab_size)).all()
  np.testing.assert_array_equal(tokens[~target], batch["token_ids"][~target])
  assert ((out.action_codes >= 0) & (out.action_codes < MODEL.extra_vocab_size)).all()
  assert (out.unmask_step[target] >= 0).all() and (out.unmask_step[~target] == -1).all()
  if policy == "action_priority":
    last_action = np.where(action, out.unmask_step, -1).max(axis=1)
    first_reasoning = np.where(reasoning, out.unmask_step, np.iinfo(np.int32).max).min(axis=1)
    assert (last_action < first_reasoning).all()
    assert (out.steps_to_trajectory == last_action + 1).all()
  assert (out.steps_to_trajectory <= out.total_steps).all()


VALIDITY_CASES = [
    DecodeConfig(policy="action_priority", steps=6, temperature=1.0),
    DecodeConfig(policy="global_confidence", steps=6, schedule="threshold", threshold=0.3),
]


def test_thousand_decodes_are_valid():
  """8 random models x 128 samples, sampled and greedy: never a mask or an out-of-modality id at a target."""
  decodes = 0
  for seed in range(8):
    config = VALIDITY_CASES[seed % 2]
    batch = make_batch(100 + seed, 128)
    out = run_decoder(random_state(seed, 1.0 + 10.0 * seed), batch, config, seed)
    check_valid(out, batch, config.policy)
    decodes += len(batch["token_ids"])
  assert decodes >= 1000


def test_action_priority_against_global_confidence(sharp_model):
  batch = make_batch(5, 16)
  priority = run_decoder(sharp_model, batch, DecodeConfig(policy="action_priority", steps=11, action_steps=-1))
  global_ = run_decoder(sharp_model, batch, DecodeConfig(policy="global_confidence", steps=11))
  # action_steps=-1: 6 of 22 targets take a proportional 3 of the 11 steps (rounded half up).
  assert (priority.steps_to_trajectory == 3).all()
  assert (priority.total_steps == 11).all() and (global_.total_steps == 11).all()
  # The global schedule mixes the modalities: some sample unmasks reasoning before its last action.
  action, reasoning = batch["action_mask"], batch["reasoning_mask"]
  last_action = np.where(action, global_.unmask_step, -1).max(axis=1)
  first_reasoning = np.where(reasoning, global_.unmask_step, 99).min(axis=1)
  assert (first_reasoning < last_action).any()
  np.testing.assert_array_equal(global_.steps_to_trajectory, last_action + 1)
  plan = run_decoder(sharp_model, batch, DecodeConfig(policy="action_priority", steps=11, action_steps=-1,
                                                      plan_only=True))
  np.testing.assert_array_equal(plan.action_codes, priority.action_codes)
  assert (plan.total_steps == 3).all() and (plan.reasoning_ids == MODEL.mask_token_id).all()


def test_prefix_cache_suffix_matches_full_forward_with_fresh_keys(sharp_model):
  """With keys/values of the current tokens, the suffix pass equals the full pass (the cache is only stale)."""
  batch = make_batch(6, 2)
  tokens, mask = jnp.asarray(batch["token_ids"]), jnp.asarray(batch["attention_mask"])
  cached = make_forward(GRAPHDEF, sharp_model, {"token_ids": tokens, "attention_mask": mask}, cached=True)
  text, action, cache = cached.full(tokens)  # suffix logits
  text_suffix, action_suffix = cached.suffix(cache, tokens[:, LAYOUT.instruction_tokens:])
  want_text, want_action = _logits(sharp_model, tokens, mask)  # all positions, no cache
  np.testing.assert_allclose(text, want_text[:, LAYOUT.instruction_tokens:], rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(text_suffix, want_text[:, LAYOUT.instruction_tokens:], rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(action_suffix, want_action[:, LAYOUT.instruction_tokens:], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("refresh", [False, True])
def test_prefix_cache_decode_is_valid_and_keeps_the_schedule(sharp_model, refresh):
  batch = make_batch(7, 8)
  config = DecodeConfig(policy="action_priority", steps=8)
  exact = run_decoder(sharp_model, batch, config)
  cached = run_decoder(sharp_model, batch, dataclasses.replace(config, prefix_cache=True,
                                                               prefix_cache_refresh=refresh))
  check_valid(cached, batch, "action_priority")
  np.testing.assert_array_equal(cached.steps_to_trajectory, exact.steps_to_trajectory)
  first = exact.unmask_step == 0  # the first step runs the full, exact forward
  np.testing.assert_array_equal(cached.token_ids[first], exact.token_ids[first])
  np.testing.assert_array_equal(cached.unmask_step == 0, first)
  # The first reasoning step refreshes the cache: where the plans agree, that step is exact again.
  same_plan = (cached.action_codes == exact.action_codes).all(axis=1)
  assert same_plan.any()
  reasoning_start = exact.unmask_step == exact.steps_to_trajectory[:, None]
  agree = [(cached.token_ids[i] == exact.token_ids[i])[reasoning_start[i]].all() for i in np.flatnonzero(same_plan)]
  if refresh:
    assert all(agree)
  else:  # the stale cache really is used: the decode is not the exact one
    assert (cached.token_ids != exact.token_ids).any()


@pytest.mark.parametrize("field,value", [("policy", "beam"), ("schedule", "cosine"), ("steps", 0),
                                         ("threshold", 1.5), ("temperature", -1.0), ("block_length", 0),
                                         ("action_steps", -2)])
def test_bad_decode_config_names_the_field(field, value):
  with pytest.raises(ConfigError, match=f"decode.{field}"):
    validate_config(dataclasses.replace(DecodeConfig(), **{field: value}))


def test_action_probs_are_the_distribution_each_action_was_committed_with(sharp_model):
  """DecodeOutput.action_probs (the input of decode.action_readout="centroid") against a replay: the tokens as they
  stood before each action's commit step, one forward, the softmax of the action head at that position."""
  from mvlad_jax.actions.codebook import Codebook, read_trajectory

  batch = make_batch(5, 2)
  out = run_decoder(sharp_model, batch, CASES[0])
  cond, n_a = LAYOUT.instruction_tokens, LAYOUT.num_actions
  forward = numpy_forward(sharp_model, batch["attention_mask"])
  target = batch["action_mask"] | batch["reasoning_mask"]
  for b in range(2):
    for i in range(n_a):
      step = out.unmask_step[b, cond + i]
      before = np.where(target & ~((out.unmask_step >= 0) & (out.unmask_step < step)), MODEL.mask_token_id,
                        out.token_ids)
      _, action = forward(before)
      logits = action[b, cond + i].astype(np.float64)
      expected = np.exp(logits - logits.max())
      np.testing.assert_allclose(out.action_probs[b, i], expected / expected.sum(), rtol=1e-4, atol=1e-6)
  centroids = np.random.default_rng(0).normal(size=(LAYOUT.num_codes, 2)).astype(np.float32)
  codebook = Codebook(centroids)
  p = out.action_probs.astype(np.float64)
  np.testing.assert_allclose(read_trajectory(codebook, out.action_codes, out.action_probs, "centroid"),
                             (p / p.sum(-1, keepdims=True)) @ centroids, rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(read_trajectory(codebook, out.action_codes), centroids[out.action_codes])
