"""MVLAD batch decoding for evaluation: the per-step forward (diffusion/forward.py) equals MVLAD.logits on the
suffix it returns, the prefix-cache pair is exact on the step it was built from, and decoding sharded over 8 devices
gives the single-device result (plan-only decoding is covered end to end in test_evaluate_cli)."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from flax import nnx

from mvlad_jax.config import MeshConfig, load_config
from mvlad_jax.diffusion.forward import make_forward
from mvlad_jax.evaluate import decoding
from mvlad_jax.models.mvlad import MVLAD
from mvlad_jax.sharding import make_mesh

REPO_CONFIGS = __import__("pathlib").Path(__file__).resolve().parents[2] / "configs"


@pytest.fixture(scope="module")
def tiny():
  config = load_config(REPO_CONFIGS / "tiny.py", ["train.stage=2", "vision.cameras=CAM_FRONT,CAM_BACK",
                                                  "data.max_instruction_tokens=24", "data.max_reasoning_tokens=10",
                                                  "decode.batch_size=8", "decode.steps=6"])
  model = MVLAD(config, rngs=nnx.Rngs(0))
  return config, model


def _batch(config, batch_size: int, seed: int = 0) -> dict:
  rng = np.random.default_rng(seed)
  instruction, actions, reasoning = config.data.max_instruction_tokens, config.action.num_waypoints, 10
  length = instruction + actions + reasoning
  token_ids = rng.integers(7, config.model.vocab_size, (batch_size, length)).astype(np.int32)
  token_ids[:, instruction:instruction + actions] = config.model.vocab_size + rng.integers(0, 64, (batch_size, 6))
  attention_mask = np.ones((batch_size, length), bool)
  for row, prompt in enumerate(rng.integers(8, instruction, batch_size)):
    attention_mask[row, prompt:instruction] = False  # instruction padding is not attended
  action_mask = np.zeros((batch_size, length), bool)
  action_mask[:, instruction:instruction + actions] = True
  reasoning_mask = np.zeros((batch_size, length), bool)
  reasoning_mask[:, instruction + actions:] = True
  size = config.vision.image_size
  images = rng.integers(0, 256, (batch_size, len(config.vision.cameras), size, size, 3)).astype(np.uint8)
  return {"token_ids": token_ids, "attention_mask": attention_mask, "action_mask": action_mask,
          "reasoning_mask": reasoning_mask, "images": images}


def test_forward_equals_mvlad_logits_and_cache_is_exact_on_its_step(tiny):
  config, model = tiny
  batch = {k: jax.numpy.asarray(v) for k, v in _batch(config, 2).items()}
  graphdef, state = nnx.split(model)

  @jax.jit
  def run(state, batch):
    reference = nnx.merge(graphdef, state).logits(batch)
    forward = make_forward(graphdef, state, batch)
    cached = make_forward(graphdef, state, batch, cached=True)
    _, action_full, cache = cached.full(batch["token_ids"])
    return reference, forward(batch["token_ids"]), action_full, cached.suffix(cache, batch["token_ids"][:, 24:])

  (text_ref, action_ref), (text, action), action_full, (text_suffix, action_suffix) = run(state, batch)
  # The forwards return the logits of the suffix [I, T) the decoder reads (I = 24).
  np.testing.assert_allclose(text, text_ref[:, 24:], rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(action, action_ref[:, 24:], rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(action_full, action_ref[:, 24:], rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(text_suffix, text_ref[:, 24:], rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(action_suffix, action_ref[:, 24:], rtol=1e-4, atol=1e-4)


def test_sharded_decode_matches_one_device(tiny):
  config, model = tiny
  batch = _batch(config, 8, seed=1)
  eight = decoding.BatchDecoder(config, model, make_mesh(MeshConfig(shape=(8, 1, 1))))
  one = decoding.BatchDecoder(config, model, make_mesh(MeshConfig(shape=(1, 1, 1)), jax.devices()[:1]))
  key = jax.random.key(0)
  full = eight(batch, key, plan_only=False)
  reference = one(batch, key, plan_only=False)
  np.testing.assert_array_equal(full.output["token_ids"], reference.output["token_ids"])
  codes = full.output["action_codes"]
  assert codes.shape == (8, 6) and codes.min() >= 0 and codes.max() < config.model.extra_vocab_size
  assert (full.output["token_ids"][:, 30:] < config.model.vocab_size).all()  # reasoning decoded as text
  assert (full.output["token_ids"] != config.model.mask_token_id).all()
  assert full.seconds > 0


def test_batch_size_must_split_over_the_data_axis(tiny):
  config, model = tiny
  odd = dataclasses.replace(config, decode=dataclasses.replace(config.decode, batch_size=6))
  with pytest.raises(Exception, match="decode.batch_size 6 is not a multiple"):
    decoding.BatchDecoder(odd, model, make_mesh(MeshConfig(shape=(8, 1, 1))))


def test_batch_follows_the_logical_batch_rule(tiny):
  """With "batch" mapped to "fsdp" (the 8B configs' FSDP mesh) the batch is split over fsdp, not replicated."""
  config, model = tiny
  rules = tuple((name, "fsdp" if name == "batch" else axis) for name, axis in config.mesh.logical_axis_rules)
  fsdp = dataclasses.replace(config, mesh=dataclasses.replace(config.mesh, shape=(1, 8, 1), logical_axis_rules=rules))
  decoder = decoding.BatchDecoder(fsdp, model, make_mesh(fsdp.mesh))
  assert tuple(decoder.spec) == ("fsdp",)
  arrays = decoder.put(_batch(config, 8, seed=2))
  assert {s.data.shape[0] for s in arrays["token_ids"].addressable_shards} == {1}
  out = decoder(_batch(config, 8, seed=2), jax.random.key(0), plan_only=True)
  assert out.output["action_codes"].shape == (8, 6)
