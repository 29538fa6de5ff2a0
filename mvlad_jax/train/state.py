"""The train state (step, trainable parameters, frozen parameters, optimiser state) and its sharded creation.

Mixed precision rule: every trainable parameter is held in the state as a float32 master copy (so the optimiser's
moments, which optax keeps in the parameter dtype, are float32 too), whatever its ``param_dtype``; the model casts
each weight to its compute dtype where it multiplies. Frozen parameters stay in their ``param_dtype``. (A bf16
master would round away any update below half a unit in the last place: 2e-5 on a weight of 0.03 is lost.)

Creation follows the abstract-init recipe: eval_shape the model under the mesh, read every Variable's logical axis
names, map them to NamedShardings by MeshConfig's rules, then run the initialiser under jit with those out_shardings,
so no unsharded copy of the weights ever exists on one device.

Starting weights for a run (train.init_checkpoint, ``init_from``), placed into the fresh train state's shardings:
- a training workdir (WORKDIR/checkpoints/<step>/, e.g. stage 1 for stage 2): every parameter of its latest step
  (the trainable ones' moving average where that run kept one, train.ema_decay);
- a model checkpoint folder (checkpoint.json; `mvlad convert hf-to-jax` output) of kind "llada" (the backbone: its
  parameters land under ``backbone/``) or "mvlad" (the whole model).
Parameters the source lacks (LoRA factors, action rows, a vision tower) keep their fresh initialisation. The step and
the optimiser state always start afresh.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mvlad_jax.errors import CheckpointError, ConfigError
from mvlad_jax.sharding import activate, tree_shardings
from mvlad_jax.train.optimizer import inference_params
from mvlad_jax.tree_paths import flatten, map_named


@flax.struct.dataclass
class TrainState:
  """Pure pytrees only: the nnx States hold plain arrays (no Variable objects), so they cross jit boundaries and
  checkpoints as ordinary leaves; ``nnx.merge(graphdef, params, frozen)`` rebuilds the model."""

  step: jax.Array  # int32 []
  params: nnx.State  # the trainable parameters (what the optimiser updates)
  frozen: nnx.State  # every other variable of the model
  opt_state: optax.OptState


def pure(tree: Any) -> Any:
  """Replaces every nnx Variable in ``tree`` by its value."""
  return jax.tree.map(lambda v: v.get_value() if isinstance(v, nnx.Variable) else v, tree,
                      is_leaf=lambda x: isinstance(x, nnx.Variable))


MASTER_DTYPE = jnp.float32


def to_master(params: Any) -> Any:
  """Trainable parameters (pure arrays or ShapeDtypeStructs) as float32 master copies; non-float leaves unchanged."""

  def one(x):
    if not jnp.issubdtype(x.dtype, jnp.floating) or x.dtype == MASTER_DTYPE:
      return x
    if isinstance(x, jax.ShapeDtypeStruct):
      return jax.ShapeDtypeStruct(x.shape, MASTER_DTYPE, sharding=x.sharding)
    return x.astype(MASTER_DTYPE)

  return jax.tree.map(one, params)


def to_declared(params: Any, declared: Any) -> Any:
  """Master copies cast back to the dtypes the model declares (``declared``: the same tree, arrays or structs)."""
  return jax.tree.map(lambda x, d: x.astype(d.dtype) if x.dtype != d.dtype else x, params, declared)


def abstract_model(model_factory: Callable[[nnx.Rngs], nnx.Module], mesh: Mesh, rules) -> nnx.Module:
  """The model with ShapeDtypeStruct leaves: nothing is allocated."""
  with activate(mesh, rules):
    return nnx.eval_shape(lambda: model_factory(nnx.Rngs(0)))


def abstract_train_state(model_factory, trainable, tx: optax.GradientTransformation, mesh: Mesh, rules
                         ) -> tuple[nnx.GraphDef, TrainState, TrainState]:
  """(graphdef, abstract TrainState of ShapeDtypeStructs, TrainState of NamedShardings)."""
  model = abstract_model(model_factory, mesh, rules)
  graphdef, params, frozen = nnx.split(model, trainable, ...)
  param_shardings = tree_shardings(params, mesh, rules)
  master = to_master(pure(params))
  with activate(mesh, rules):
    opt_state = jax.eval_shape(tx.init, master)
  # Optimiser moments mirror the params' tree: shard them like the parameters they track; scalars are replicated.
  replicated = NamedSharding(mesh, PartitionSpec())
  params_def = jax.tree.structure(master)
  opt_shardings = jax.tree.map(
      lambda sub: param_shardings if jax.tree.structure(sub) == params_def else jax.tree.map(lambda _: replicated, sub),
      opt_state, is_leaf=lambda x: jax.tree.structure(x) == params_def or not jax.tree.leaves(x) or
      isinstance(x, jax.ShapeDtypeStruct))
  abstract = TrainState(step=jax.ShapeDtypeStruct((), jnp.int32), params=master, frozen=pure(frozen),
                        opt_state=opt_state)
  shardings = TrainState(step=replicated, params=param_shardings, frozen=tree_shardings(frozen, mesh, rules),
                         opt_state=opt_shardings)
  # Each ShapeDtypeStruct carries its NamedSharding: a restore target for orbax.
  abstract = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract, shardings)
  return graphdef, abstract, shardings


def init_train_state(model_factory, trainable, tx: optax.GradientTransformation, mesh: Mesh, rules, seed: int
                     ) -> tuple[nnx.GraphDef, TrainState, TrainState]:
  """Builds the model's weights directly into their shardings. Returns (graphdef, state, shardings)."""
  graphdef, _, shardings = abstract_train_state(model_factory, trainable, tx, mesh, rules)

  def init() -> TrainState:
    model = model_factory(nnx.Rngs(seed))
    _, params, frozen = nnx.split(model, trainable, ...)
    params, frozen = to_master(pure(params)), pure(frozen)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, frozen=frozen, opt_state=tx.init(params))

  with activate(mesh, rules):
    state = jax.jit(init, out_shardings=shardings)()
  return graphdef, state, shardings


def _named_leaves(state: TrainState) -> dict[str, tuple[str, Any]]:
  """'backbone/extra_embed' -> ('params' | 'frozen', array) for every parameter of the state."""
  return {name: (part, leaf) for part in ("params", "frozen") for name, leaf in flatten(getattr(state, part)).items()}


ACTION_ROWS = {"backbone/extra_embed": "backbone/text_embed", "backbone/extra_head": "backbone/lm_head"}


def action_row_arrays(state: TrainState) -> dict[str, Any]:
  """The action-row arrays of a state (to tell, after init_from, whether a checkpoint replaced them)."""
  leaves = _named_leaves(state)
  return {name: leaves[name][1] for name in ACTION_ROWS if name in leaves}


def overlay_action_embeddings(config, state: TrainState, fresh: dict[str, Any] | None = None) -> TrainState:
  """``state`` with the action rows started from E.npz (action.embedding_path): the input rows always, the output
  rows (the action head's columns, transposed) when action.output_rows_from_embeddings; each scaled to its text
  neighbour's statistics under action.embedding_scale = text_rows. Rows that are no longer the ``fresh`` arrays
  (a checkpoint replaced them, e.g. stage 1 for stage 2) are kept. Runs after init, outside any trace."""
  from mvlad_jax.actions.embeddings import initial_action_rows

  if not config.action.embedding_path:
    return state
  leaves = _named_leaves(state)
  targets = ["backbone/extra_embed"] + (["backbone/extra_head"] if config.action.output_rows_from_embeddings else [])
  replaced = {"params": {}, "frozen": {}}
  for name in targets:
    part, leaf = leaves[name]
    if fresh is not None and leaf is not fresh.get(name):
      print(f"mvlad train: {name} comes from train.init_checkpoint; {config.action.embedding_path} not applied to it")
      continue
    text = leaves[ACTION_ROWS[name]][1]
    stats = (float(jnp.mean(text.astype(jnp.float32))), float(jnp.std(text.astype(jnp.float32))))
    rows = initial_action_rows(config.action, config.model.d_model, stats)  # [codes, d]
    table = rows if name.endswith("extra_embed") else rows.T  # extra_head is [d, codes]
    if table.shape != leaf.shape:
      raise ConfigError(f"{config.action.embedding_path}: action rows {table.shape} do not fit {name} {leaf.shape}")
    replaced[part][name] = jax.device_put(jnp.asarray(table, leaf.dtype), leaf.sharding)

  def swap(part):
    return map_named(lambda name, leaf: replaced[part].get(name, leaf), getattr(state, part))

  return state.replace(params=swap("params"), frozen=swap("frozen"))


def count_parameters(state: TrainState) -> tuple[int, int]:
  """(trainable, frozen) parameter counts."""
  size = lambda tree: int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))  # noqa: E731
  return size(state.params), size(state.frozen)


def with_weights(state: TrainState, source: dict[str, Any], where: str) -> tuple[TrainState, int]:
  """``state`` with every parameter (trainable or frozen) whose "/"-path is in ``source`` replaced, cast and placed in
  its sharding (a shape mismatch is an error naming ``where``); and how many were replaced. The optimiser state is
  ``state``'s: AdamW's fresh moments do not depend on the weights."""
  count = 0

  def one(name, leaf):
    nonlocal count
    if name not in source:
      return leaf
    value = source[name]
    if tuple(value.shape) != tuple(leaf.shape):
      raise CheckpointError(f"{where}: parameter {name} has shape {tuple(value.shape)}, the model needs "
                            f"{tuple(leaf.shape)}")
    count += 1
    return jax.device_put(value.astype(leaf.dtype), leaf.sharding)

  params, frozen = map_named(one, state.params), map_named(one, state.frozen)
  return state.replace(params=params, frozen=frozen), count


def init_from(source: str, fresh: TrainState, abstract: TrainState, tx: optax.GradientTransformation, mesh
              ) -> TrainState:
  """``fresh`` with the weights of ``source`` (see the module docstring) and a fresh optimiser state."""
  path = Path(source)
  if (path / "checkpoints").is_dir():  # every parameter of the workdir's latest step
    from mvlad_jax.train.checkpoint import restore_step

    _, restored = restore_step(path, None, abstract)
    if restored is None:
      raise ConfigError(f"train.init_checkpoint {str(path)!r}: its checkpoints/ folder holds no checkpoint")
    weights = {**flatten(inference_params(restored)), **flatten(restored.frozen)}
  elif (path / "checkpoint.json").is_file():  # a "llada" backbone lands under backbone/, an "mvlad" model as is
    from mvlad_jax.checkpoint import load_checkpoint, read_meta

    _, kind = read_meta(path)
    _, model = load_checkpoint(path, mesh=mesh)
    weights = flatten(nnx.to_pure_dict(nnx.state(model, nnx.Param)), "backbone/" if kind == "llada" else "")
  else:
    raise ConfigError(f"train.init_checkpoint {source!r}: neither a training workdir (checkpoints/) nor a model "
                      "checkpoint folder (checkpoint.json)")
  started, count = with_weights(fresh, weights, source)
  if count == 0:
    raise CheckpointError(f"train.init_checkpoint {source!r}: none of its {len(weights)} parameters is in this model")
  shardings = jax.tree.map(lambda x: x.sharding, fresh.opt_state)
  opt_state = jax.jit(tx.init, out_shardings=shardings)(started.params)
  print(f"mvlad train: initialised {count} parameter arrays from {source}")
  return started.replace(opt_state=opt_state)
