"""The vision warm-up (beyond the paper): a random-init vision tower learns what the cameras show before stage 1.

With train.vision_warmup_steps = S > 0, a fresh stage-1 run (no checkpoint in its workdir, no train.init_checkpoint)
first trains the vision tower + projector + camera embedding for S steps as a regressor of the future: a throwaway
MLP head reads the projected camera tokens (flattened) and the ego vector (data/sequences.py ego_vector, whatever
data.ego_state is) and predicts the N_a future waypoints; the loss is their mean Euclidean error in metres. The
trained weights replace the fresh ``vision/`` parameters before step 1, and the head is dropped.

Why: in the stage-1 loss the tower's only signal is what the backbone makes of its tokens, and a random tower's tokens
are noise the backbone learns to ignore (docs/benchmarks.md "Demo": its gradient is 0.3% of its weight norm, and the
model reads its camera for ~4% of the plan). Trained on the plan's target first, its tokens show the lights, the lead
vehicle and the pedestrians from the first step. The demo keeps the warmed-up tower frozen afterwards (vision not in
train.trainable; the projector and the camera embedding still train). A pre-trained SigLIP (`mvlad convert`) needs
no warm-up: the 8B configs leave it off.

Single-process only (the tiny and demo configs): the warm-up reads the train split through the same grain pipeline
as training, at its own batch size, and trains on the default device.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from tqdm import tqdm

from mvlad_jax.config import Config
from mvlad_jax.data.images import to_model_range
from mvlad_jax.data.sequences import row_ego_vector
from mvlad_jax.errors import ConfigError
from mvlad_jax.models.mvlad import ego_feature_count
from mvlad_jax.models.vision import MultiCameraEncoder
from mvlad_jax.tree_paths import flatten

BATCH_SIZE = 64
LEARNING_RATE = 1e-3  # peak; 50 warmup steps, cosine to 5% of it; AdamW, weight decay 1e-4
HIDDEN = 256
IMAGE_CACHE_BYTES = 2 << 30  # decoded images kept across its epochs (the demo's 3,769 train frames: 46 MB)


class WarmupModel(nnx.Module):
  """The MVLAD's vision encoder (same parameter names) + a 2-layer GELU MLP head -> future waypoints [b, N_a, 2]."""

  def __init__(self, config: Config, *, rngs: nnx.Rngs):
    self.vision = MultiCameraEncoder(config.vision, config.model.d_model, rngs=rngs)
    width = self.vision.num_tokens * config.model.d_model + 2 * ego_feature_count(config)
    self.num_waypoints = config.action.num_waypoints
    self.hidden1 = nnx.Linear(width, HIDDEN, rngs=rngs)
    self.hidden2 = nnx.Linear(HIDDEN, HIDDEN, rngs=rngs)
    self.out = nnx.Linear(HIDDEN, 2 * self.num_waypoints, rngs=rngs)

  def __call__(self, images: jax.Array, ego_features: jax.Array, ego_valid: jax.Array) -> jax.Array:
    tokens = self.vision(to_model_range(images))  # [b, V, d]
    x = jnp.concatenate([tokens.reshape(tokens.shape[0], -1), ego_features * ego_valid, ego_valid], axis=-1)
    x = jax.nn.gelu(self.hidden2(jax.nn.gelu(self.hidden1(x))))
    return self.out(x).reshape(-1, self.num_waypoints, 2)


def ego_arrays(batch: dict[str, np.ndarray], route: bool = False) -> tuple[np.ndarray, np.ndarray]:
  """(ego_features, ego_valid) float32 [b, F] of a pipeline batch, from its command, ego state and past (and with
  ``route`` its route points)."""
  keys = ("command", "ego_state", "past_waypoints", "past_valid") + (("route_points", "route_valid") if route else ())
  keys = tuple(k for k in keys if k in batch)  # a batch without the route: row_ego_vector's error
  rows = [row_ego_vector(dict(zip(keys, values)), route) for values in zip(*(batch[k] for k in keys))]
  return np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])


def train_vision_warmup(config: Config, steps: int, *, seed: int = 0, batch_size: int = BATCH_SIZE,
                        progress: bool = True) -> tuple[dict[str, np.ndarray], list[float]]:
  """Trains the warm-up model on ``config``'s train split; returns its ``vision/...`` weights (the names of the
  MVLAD's parameters) and the loss (metres) of every step."""
  model, losses = fit_warmup_model(config, steps, seed=seed, batch_size=batch_size, progress=progress)
  weights = flatten(nnx.to_pure_dict(nnx.state(model, nnx.Param))["vision"], "vision/")
  return {name: np.asarray(value) for name, value in weights.items()}, losses


def fit_warmup_model(config: Config, steps: int, *, seed: int = 0, batch_size: int = BATCH_SIZE,
                     progress: bool = True) -> tuple[WarmupModel, list[float]]:
  """The warm-up model (tower and head) trained for ``steps`` on ``config``'s train split, and the loss (metres) of
  every step. benchmarks/warmup_heldout.py scores its head on held-out keyframes."""
  from mvlad_jax.data.pipeline import builder_from_config, make_dataset

  data_config = dataclasses.replace(config, train=dataclasses.replace(config.train, stage=1),
                                    data=dataclasses.replace(config.data, use_images=True))
  batches = iter(make_dataset(data_config, config.data.train_split, builder_from_config(data_config), train=True,
                              batch_size=batch_size, image_cache_bytes=IMAGE_CACHE_BYTES))
  model = WarmupModel(config, rngs=nnx.Rngs(seed))
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)
  tx = optax.adamw(optax.warmup_cosine_decay_schedule(0.0, LEARNING_RATE, min(50, steps // 5), steps,
                                                      LEARNING_RATE * 0.05), weight_decay=1e-4)
  opt_state = tx.init(params)

  def loss_fn(params, images, features, valid, future, future_valid):
    predicted = nnx.merge(graphdef, params, rest)(images, features, valid)
    error = jnp.linalg.norm(predicted - future, axis=-1)  # [b, N_a]
    return jnp.sum(error * future_valid) / jnp.maximum(jnp.sum(future_valid), 1.0)

  @jax.jit
  def step(params, opt_state, *batch):
    loss, grads = jax.value_and_grad(loss_fn)(params, *batch)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss

  losses = []
  with tqdm(total=steps, desc="vision warm-up", disable=not progress, mininterval=1.0) as bar:
    for _ in range(steps):
      batch = next(batches)
      features, valid = ego_arrays(batch, config.data.route_input)
      params, opt_state, loss = step(params, opt_state, batch["images"], features, valid,
                                     batch["future_waypoints"].astype(np.float32),
                                     batch["future_valid"].astype(np.float32))
      losses.append(float(loss))
      bar.set_postfix(loss=f"{losses[-1]:.3f} m", refresh=False)
      bar.update()
  return nnx.merge(graphdef, params, rest), losses


def warm_up_vision(config: Config, state, *, progress: bool = True):
  """The train state with its vision tower warmed up (train.vision_warmup_steps; the module docstring). Called by the
  training loop on a fresh start, after init_checkpoint and the action embeddings."""
  from mvlad_jax.train.state import with_weights

  steps = config.train.vision_warmup_steps
  if not steps or not config.vision.enabled or config.train.stage != 1:
    return state
  if config.train.init_checkpoint:
    print(f"mvlad train: the vision tower comes from train.init_checkpoint; train.vision_warmup_steps={steps} "
          "not run")
    return state
  if jax.process_count() > 1:
    raise ConfigError(f"train.vision_warmup_steps={steps}: the vision warm-up runs in single-process jobs only (it "
                      "is for a random-init tower; start a multi-host run from a converted SigLIP instead)")
  weights, losses = train_vision_warmup(config, steps, seed=config.train.seed, progress=progress)
  state, count = with_weights(state, weights, "the vision warm-up")
  if count != len(weights):
    raise ConfigError(f"the vision warm-up trained {len(weights)} arrays, the model has {count} of them")
  if progress:
    tail = losses[-min(50, len(losses)):]
    print(f"mvlad train: vision warm-up, {steps} steps of {BATCH_SIZE}: future L2 {losses[0]:.2f} -> "
          f"{sum(tail) / len(tail):.2f} m (mean of the last {len(tail)} steps)")
  return state
