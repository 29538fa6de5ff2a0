"""Every action token gets its own decoding step by default, in both stages of the 8B recipe (issue 13 item 1): with
stage 2's layout (6 actions + 128 reasoning targets, 32 steps) the old proportional share gave the actions one step."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mvlad_jax.config import load_config
from mvlad_jax.diffusion.decode import action_step_budget, decode
from mvlad_jax.layout import SequenceLayout


@pytest.mark.parametrize("stage_file", ["configs/llada8b.py:stage1", "configs/llada8b.py:stage2"])
def test_8b_layout_gives_each_action_its_own_step(stage_file):
  config = load_config(stage_file)
  layout = SequenceLayout.from_config(config)
  assert layout.num_actions == 6 and layout.reasoning_tokens == (128 if config.train.stage == 2 else 0)
  assert action_step_budget(config.decode, layout.num_actions, layout.reasoning_tokens) == 6
  # decode.action_steps still sets it; -1 is the old proportional share ((32 * 6 + 67) // 134 = 1 in stage 2).
  assert action_step_budget(dataclasses.replace(config.decode, action_steps=3), 6, layout.reasoning_tokens) == 3
  old = action_step_budget(dataclasses.replace(config.decode, action_steps=-1), 6, layout.reasoning_tokens)
  assert old == (1 if config.train.stage == 2 else 6)


def test_decoder_fixes_one_action_per_step_in_the_8b_stage2_layout():
  """The real decoder on the 8B stage-2 slot layout (small vocabularies): the six actions are unmasked at six
  different steps, most confident first, before any reasoning token."""
  config = load_config("configs/llada8b.py:stage2")
  seq = SequenceLayout.from_config(config)
  vocab, codes = 32, 16
  layout = dataclasses.replace(seq, text_vocab_size=vocab, num_codes=codes, mask_token_id=3)
  T = seq.length
  rng = np.random.default_rng(0)
  text = jnp.asarray(rng.normal(size=(1, T, vocab)), jnp.float32)
  action = jnp.asarray(rng.normal(size=(1, T, codes)) * 3, jnp.float32)
  tokens = jnp.zeros((1, T), jnp.int32)
  action_mask = jnp.zeros((1, T), bool).at[:, seq.action_start:seq.reasoning_start].set(True)
  reasoning_mask = jnp.zeros((1, T), bool).at[:, seq.reasoning_start:].set(True)
  out = jax.jit(lambda t: decode(lambda _: (text, action), t, action_mask, reasoning_mask, jax.random.key(0),
                                 config=config.decode, layout=layout))(tokens)
  steps = np.asarray(out.unmask_step)[0]
  action_steps = steps[seq.action_start:seq.reasoning_start]
  assert sorted(action_steps.tolist()) == list(range(6))
  assert int(out.steps_to_trajectory[0]) == 6
  assert steps[seq.reasoning_start:].min() == 6
  # most confident first: the order of the steps follows the max action probability of each position
  probs = jax.nn.softmax(action[0, seq.action_start:seq.reasoning_start], axis=-1).max(axis=-1)
  np.testing.assert_array_equal(np.argsort(action_steps), np.argsort(-np.asarray(probs), kind="stable"))
