"""Small shared pieces for the training tests: a shrunken tiny config and a resumable synthetic batch stream."""

from __future__ import annotations

import numpy as np

from mvlad_jax.config import Config, load_config

TINY_OVERRIDES = ("model.num_layers=1", "vision.num_layers=1", "vision.image_size=32", "vision.patch_size=8",
                  "vision.cameras=CAM_FRONT,CAM_BACK", "data.max_instruction_tokens=24", "data.max_reasoning_tokens=8",
                  "train.global_batch_size=8", "train.log_every=1", "train.tensorboard=false")


def tiny_config(*overrides: str) -> Config:
  return load_config("configs/tiny.py", TINY_OVERRIDES + tuple(overrides))


def make_batch(config: Config, rng: np.random.Generator, batch_size: int | None = None) -> dict[str, np.ndarray]:
  """A batch with the sequence layout of interfaces item 4 and a learnable rule: every action code is determined by
  the instruction's first token (so the loss can fall)."""
  b = batch_size or config.train.global_batch_size
  I, Na = config.data.max_instruction_tokens, config.action.num_waypoints
  R = config.data.max_reasoning_tokens if config.train.stage == 2 else 0
  T = I + Na + R
  V = config.model.vocab_size
  ids = np.full((b, T), config.model.eos_token_id, np.int32)
  attention = np.ones((b, T), bool)
  condition = np.zeros((b, T), bool)
  key = rng.integers(0, 8, b)
  for row in range(b):
    n = int(rng.integers(4, I))
    ids[row, :n] = rng.integers(7, V, n)
    ids[row, 1] = 100 + key[row]
    condition[row, :n] = True
    attention[row, n:I] = False
  ids[:, I:I + Na] = V + (key[:, None] * 7 + np.arange(Na)) % config.action.num_codes
  action = np.zeros((b, T), bool)
  action[:, I:I + Na] = True
  reasoning = np.zeros((b, T), bool)
  if R:
    reasoning[:, I + Na:] = True
    ids[:, I + Na:I + Na + 3] = 200 + key[:, None]
  batch = dict(token_ids=ids, attention_mask=attention, condition_mask=condition, action_mask=action,
               reasoning_mask=reasoning)
  if config.vision.enabled and config.data.use_images:
    size = config.vision.image_size
    batch["images"] = rng.integers(0, 256, (b, len(config.vision.cameras), size, size, 3)).astype(np.uint8)
  return batch


class SyntheticBatches:
  """An endless, checkpointable stream of ``make_batch`` batches: batch n depends only on (seed, n)."""

  def __init__(self, config: Config, seed: int = 0):
    self.config, self.seed, self.position = config, seed, 0

  def __next__(self) -> dict[str, np.ndarray]:
    batch = make_batch(self.config, np.random.default_rng([self.seed, self.position]))
    self.position += 1
    return batch

  def get_state(self) -> dict:
    return {"position": self.position}

  def set_state(self, state: dict) -> None:
    self.position = int(state["position"])


def first_step_loss(config: Config, batch: dict[str, np.ndarray]) -> float:
  """The loss of one train step from a fresh seed-0 state of the tiny MVLAD on one device."""
  import jax

  from mvlad_jax.models.mvlad import MVLAD
  from mvlad_jax.sharding import make_mesh
  from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
  from mvlad_jax.train.state import init_train_state
  from mvlad_jax.train.step import global_batch, make_train_step

  mesh = make_mesh(config.mesh, jax.devices()[:1])
  tx = make_optimizer(config.train, 10)
  graphdef, state, shardings = init_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable_filter(config), tx,
                                                mesh, config.mesh.logical_axis_rules, seed=0)
  step = make_train_step(config, graphdef, trainable_filter(config), tx, mesh, shardings, 10)
  return float(step(state, global_batch(config, mesh, batch))[1]["loss"])
