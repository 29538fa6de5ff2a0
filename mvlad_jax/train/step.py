"""The jitted train step, built by one factory: in/out NamedShardings over the mesh, donated state,
rng = fold_in(seed, step), gradient accumulation over micro-batches.

The masks are drawn once for the whole global batch; micro-batch m takes rows m, m + A, m + 2A, ... (A = the number
of accumulation steps), so every device keeps its own rows and the accumulated gradient is that of the big batch.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding

from mvlad_jax.config import Config
from mvlad_jax.diffusion.loss import diffusion_loss, sample_mask, soft_target_matrix, soft_target_sharpness, summarize
from mvlad_jax.errors import ConfigError, DataError
from mvlad_jax.layout import SequenceLayout
from mvlad_jax.sharding import activations, logical_to_spec
from mvlad_jax.train.optimizer import learning_rate_schedule
from mvlad_jax.train.state import TrainState, pure

# The batch entries the step reads (the token region and masks of mvlad_jax.layout / data/sequences.py); images only
# when the model sees them.
STEP_KEYS = ("token_ids", "attention_mask", "action_mask", "reasoning_mask")


def config_codebook(config: Config, needed_by: str, why: str):
  """The action codebook at action.codebook_path, for a train-step option that needs it (ConfigError naming it)."""
  from mvlad_jax.actions.codebook import load_codebook
  if not config.action.codebook_path:
    raise ConfigError(f"{needed_by} needs action.codebook_path ({why})")
  return load_codebook(config.action.codebook_path)


def action_soft_targets(config: Config):
  """The soft-target matrix of train.action_soft_tau over the codebook (None when 0: one-hot labels)."""
  tau = config.train.action_soft_tau
  if tau == 0:
    return None
  codebook = config_codebook(config, "train.action_soft_tau > 0", "the centroid distances")
  return soft_target_matrix(codebook.centroids, tau, config.model.extra_vocab_size)


def soft_target_note(config: Config) -> str | None:
  """One line on train.action_soft_tau against the codebook's spacing (None without soft targets): a tau several
  times the spacing leaves the true code a small share of its own target."""
  tau = config.train.action_soft_tau
  if tau == 0:
    return None
  codebook = config_codebook(config, "train.action_soft_tau > 0", "the centroid distances")
  share, spacing = soft_target_sharpness(codebook.centroids, tau)
  return (f"mvlad train: soft action targets, tau {tau:g} m against a nearest-code spacing of {spacing:.2f} m "
          f"(median): the true code keeps {share:.0%} of its target")


def batch_shardings(config: Config, mesh: Mesh) -> dict[str, NamedSharding]:
  """Every batch entry the step reads sharded along its leading (logical "batch") axis."""
  from mvlad_jax.models.ego_encoder import EGO_KEYS

  keys = (STEP_KEYS + (("images",) if config.vision.enabled and config.data.use_images else ())
          + (EGO_KEYS if config.data.ego_state == "embed" else ()) + perturbation_keys(config))
  spec = logical_to_spec(("batch",), config.mesh.logical_axis_rules)
  return {key: NamedSharding(mesh, spec) for key in keys}


def make_grad_fn(config: Config, graphdef: nnx.GraphDef, trainable) -> Callable:
  """grad_fn(params, frozen, batch, masked, p_mask) -> ((loss, summed metrics), grads of params); pure.

  nnx.value_and_grad over the merged model (with the trainable filter as its DiffState) rather than jax.grad over
  the params: nnx's scanned layers require all of a module's variables to live at one trace level.
  """

  model_loss = functools.partial(diffusion_loss, layout=SequenceLayout.from_config(config),
                                 balance=config.train.loss_balance, action_soft_targets=action_soft_targets(config))
  model_grad = nnx.value_and_grad(model_loss, argnums=nnx.DiffState(0, trainable), has_aux=True)

  def grad_fn(params, frozen, batch, masked, p_mask):
    (loss, metrics), grads = model_grad(nnx.merge(graphdef, params, frozen), batch, masked, p_mask)
    return (loss, metrics), pure(grads)

  return grad_fn


def _micro_batches(tree: Any, accum: int, mesh: Mesh, spec) -> Any:
  """[B, ...] -> [accum, B / accum, ...] with micro-batch m = rows m, m + accum, ...; keeps rows on their device."""

  def split(x):
    micro = x.reshape((x.shape[0] // accum, accum) + x.shape[1:]).swapaxes(0, 1)
    return jax.lax.with_sharding_constraint(micro, NamedSharding(mesh, jax.sharding.PartitionSpec(None, *spec)))

  return jax.tree.map(split, tree)


def ego_history_dropout(config: Config, rng: jax.Array, batch: Mapping[str, jax.Array]) -> Mapping[str, jax.Array]:
  """data.ego_history_dropout (beyond the paper; ChauffeurNet's past-motion dropout, Bansal et al. 2018): each
  sample's past motion (sequences.ego_history_columns: acceleration, yaw rate, past waypoints) is marked unknown
  with that probability, as for a scene start. In closed loop the past is the car's own, and a plan that continues
  it continues its drift; without the past the plan has to come from the route and the camera."""
  p = config.data.ego_history_dropout
  if p == 0 or config.data.ego_state != "embed":
    return batch
  from mvlad_jax.data.sequences import ego_history_columns

  columns = ego_history_columns(config.data.past_steps, config.data.route_input)
  features, valid = batch["ego_features"], batch["ego_valid"]
  if features.shape[-1] != len(columns):
    raise ConfigError(f"data.ego_history_dropout needs sequences.ego_vector's layout ({len(columns)} features); "
                      f"the batch has {features.shape[-1]}")
  drop = jax.random.bernoulli(rng, p, features.shape[:1])[:, None] & jnp.asarray(columns)[None]
  return dict(batch, ego_features=jnp.where(drop, 0.0, features).astype(features.dtype),
              ego_valid=jnp.where(drop, 0.0, valid).astype(valid.dtype))


def perturbation_codebook(config: Config):
  """The action codebook route_perturbation re-encodes with (None when it is off)."""
  if not config.data.route_perturbation:
    return None
  return config_codebook(config, "data.route_perturbation", "it re-encodes the bent future")


def perturbation_keys(config: Config) -> tuple[str, ...]:
  """The batch entries route_perturbation reads besides the step's own (the future it bends)."""
  return ("future_waypoints", "future_valid") if config.data.route_perturbation else ()


# route_perturbation: the recovery path rejoins the route over at least this many metres along it.
REJOIN_MIN_M = 10.0


def route_perturbation(config: Config, codebook, rng: jax.Array, batch: Mapping[str, jax.Array]
                       ) -> Mapping[str, jax.Array]:
  """data.route_perturbation (beyond the paper; ChauffeurNet's trajectory perturbation, Bansal et al. 2018, applied
  to the numbers only): with that probability a training sample's car is moved sideways off its route by
  e ~ U(-E, E) metres (data.route_perturbation_m) and turned by psi ~ U(-Psi, Psi) (data.route_perturbation_deg),
  and its target future becomes the path back: the logged future shifted sideways by d(x), a cubic in the distance x
  ahead with d(0) = e, d'(0) = tan psi and d = d' = 0 from L = max(distance of the last valid waypoint,
  REJOIN_MIN_M) on, seen from the moved pose. The route points (which the car reads from the moved pose) move with
  it and the action tokens are re-encoded with the codebook; the past (the car's own motion relative to itself),
  speed, command and the cameras stay as logged. In training the car is always on its route, so without this the
  route never says "steer back" (docs/benchmarks.md "Closed loop"); here it is the one input that does.

  ``codebook``: the action Codebook (either mode). Needs batch future_waypoints / future_valid.
  """
  p = config.data.route_perturbation
  if p == 0:
    return batch
  from mvlad_jax.actions.codebook import encode_trajectory
  from mvlad_jax.data.sequences import EGO_SCALES, ego_vector_size

  features, valid = batch["ego_features"], batch["ego_valid"]
  future, future_valid = batch["future_waypoints"].astype(jnp.float32), batch["future_valid"].astype(bool)
  route_start = ego_vector_size(config.data.past_steps)
  route_end = ego_vector_size(config.data.past_steps, True)
  if features.shape[-1] != route_end:
    raise ConfigError(f"data.route_perturbation needs sequences.ego_vector's layout with the route ({route_end} "
                      f"features); the batch has {features.shape[-1]}")
  b = features.shape[0]
  pick, shift, turn = jax.random.split(rng, 3)
  moved = jax.random.bernoulli(pick, p, (b,))
  e = jnp.where(moved, jax.random.uniform(shift, (b,), minval=-1.0, maxval=1.0) * config.data.route_perturbation_m,
                0.0)
  psi = jnp.where(moved, jax.random.uniform(turn, (b,), minval=-1.0, maxval=1.0)
                  * jnp.deg2rad(config.data.route_perturbation_deg), 0.0)
  cos, sin = jnp.cos(psi)[:, None], jnp.sin(psi)[:, None]

  def seen_from_moved(xy):  # [b, n, 2] in the logged ego frame -> the moved ego frame (origin (0, e), heading psi)
    dx, dy = xy[..., 0], xy[..., 1] - e[:, None]
    return jnp.stack([cos * dx + sin * dy, -sin * dx + cos * dy], axis=-1)

  # The path back to the route, in the logged frame: the future shifted sideways by d(x).
  ahead = jnp.where(future_valid, future[..., 0], 0.0)
  rejoin = jnp.maximum(ahead.max(axis=-1), REJOIN_MIN_M)[:, None]
  u = jnp.clip(ahead / rejoin, 0.0, 1.0)
  d = e[:, None] * (2 * u**3 - 3 * u**2 + 1) + rejoin * jnp.tan(psi)[:, None] * (u**3 - 2 * u**2 + u)
  back = seen_from_moved(future + jnp.stack([jnp.zeros_like(d), d], axis=-1))
  codes = encode_trajectory(codebook, back)  # [b, N_a]

  layout = SequenceLayout.from_config(config)
  start, stop = layout.action_start, layout.reasoning_start
  tokens = batch["token_ids"]
  old = tokens[:, start:stop]
  new = jnp.where(moved[:, None] & future_valid, layout.text_vocab_size + codes, old).astype(tokens.dtype)

  scale = EGO_SCALES["position"]
  route = features[:, route_start:route_end].reshape(b, -1, 2) * scale
  route_ok = valid[:, route_start:route_end] > 0
  moved_route = (seen_from_moved(route) / scale).reshape(b, -1)
  features = features.at[:, route_start:route_end].set(
      jnp.where(route_ok, moved_route, features[:, route_start:route_end]).astype(features.dtype))
  return dict(batch, token_ids=tokens.at[:, start:stop].set(new), ego_features=features)


def make_train_step(config: Config, graphdef: nnx.GraphDef, trainable, tx: optax.GradientTransformation,
                    mesh: Mesh, state_shardings: TrainState, total_steps: int) -> Callable:
  """The jitted step(state, batch) -> (state, metrics); state is donated. Metrics are float32 scalars."""
  accum = config.train.grad_accum_steps
  if config.train.global_batch_size % accum:
    raise ConfigError(f"train.global_batch_size {config.train.global_batch_size} is not divisible by "
                      f"train.grad_accum_steps {accum}")
  grad_fn = make_grad_fn(config, graphdef, trainable)
  schedule = learning_rate_schedule(config.train, total_steps)
  base_rng = jax.random.key(config.train.seed)
  spec = logical_to_spec(("batch",), config.mesh.logical_axis_rules)
  codebook = perturbation_codebook(config)

  def step(state: TrainState, batch: Mapping[str, jax.Array]) -> tuple[TrainState, dict[str, jax.Array]]:
    rng = jax.random.fold_in(base_rng, state.step)
    masked, p_mask = sample_mask(rng, batch["action_mask"] | batch["reasoning_mask"], config.train.mask_eps)
    batch = ego_history_dropout(config, jax.random.fold_in(rng, 1), batch)
    batch = route_perturbation(config, codebook, jax.random.fold_in(rng, 2), batch)
    if accum == 1:
      with activations(mesh, config.mesh.logical_axis_rules):  # batch-sharded activations (sharding.py)
        (_, metrics), grads = grad_fn(state.params, state.frozen, batch, masked, p_mask)
    else:
      micro = _micro_batches((dict(batch), masked, p_mask), accum, mesh, spec)

      def body(carry, xs):
        grads_sum, metrics_sum = carry
        with activations(mesh, config.mesh.logical_axis_rules):
          (_, metrics), grads = grad_fn(state.params, state.frozen, *xs)
        return (jax.tree.map(jnp.add, grads_sum, grads), jax.tree.map(jnp.add, metrics_sum, metrics)), None

      zero_grads = jax.tree.map(jnp.zeros_like, state.params)
      zero_metrics = jax.eval_shape(lambda: grad_fn(state.params, state.frozen, *jax.tree.map(lambda x: x[0], micro))
                                    )[0][1]
      zero_metrics = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), zero_metrics)
      (grads, metrics), _ = jax.lax.scan(body, (zero_grads, zero_metrics), micro)
      grads = jax.tree.map(lambda g: g / accum, grads)
      # Losses are per-micro-batch means: average them; counts stay sums.
      metrics = {k: (v / accum if k.endswith("loss") else v) for k, v in metrics.items()}
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {**summarize(metrics), "grad_norm": optax.tree.norm(grads), "learning_rate": schedule(state.step)}
    metrics = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

  return jax.jit(step, in_shardings=(state_shardings, batch_shardings(config, mesh)),
                 out_shardings=(state_shardings, NamedSharding(mesh, jax.sharding.PartitionSpec())),
                 donate_argnums=(0,))


def global_batch(config: Config, mesh: Mesh, local_batch: Mapping[str, Any]) -> dict[str, jax.Array]:
  """This process's rows of the batch -> global jax Arrays sharded over the mesh (multi-host safe)."""
  shardings = batch_shardings(config, mesh)
  missing = [key for key in shardings if key not in local_batch]
  if missing:
    raise DataError(f"the data pipeline's batch has no {missing[0]!r} entry (needed by the train step)")
  return {key: jax.make_array_from_process_local_data(shardings[key], local_batch[key]) for key in shardings}
