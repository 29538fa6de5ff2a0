"""The train state (step, trainable parameters, frozen parameters, optimiser state) and its sharded creation.

Creation follows the abstract-init recipe: eval_shape the model under the mesh, read every Variable's logical axis
names, map them to NamedShardings by MeshConfig's rules, then run the initialiser under jit with those out_shardings,
so no unsharded copy of the weights ever exists on one device.
"""

from __future__ import annotations

from typing import Any, Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mvlad_jax.sharding import activate, logical_to_spec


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


def variable_axes(variable: nnx.Variable) -> tuple[str | None, ...] | None:
  """The logical axis names a Variable was annotated with (None when it has none)."""
  metadata = variable.get_metadata() if hasattr(variable, "get_metadata") else {}
  names = metadata.get("out_sharding") or metadata.get("sharding_names") or metadata.get("sharding")
  return tuple(names) if names else None


def tree_shardings(tree: Any, mesh: Mesh, rules) -> Any:
  """NamedShardings for every leaf of a tree holding nnx Variables (by their axis names) and plain arrays
  (replicated). Variables become one NamedSharding each, a valid prefix for jit's in/out_shardings."""

  def one(leaf):
    if isinstance(leaf, nnx.Variable):
      names = variable_axes(leaf)
      value = leaf.get_value() if hasattr(leaf, "get_value") else leaf.value
      if names and len(names) == np.ndim(value):
        return NamedSharding(mesh, logical_to_spec(names, rules, np.shape(value), mesh))
    return NamedSharding(mesh, PartitionSpec())

  return jax.tree.map(one, tree, is_leaf=lambda x: isinstance(x, nnx.Variable))


def with_shardings(abstract: Any, shardings: Any) -> Any:
  """``abstract`` with each ShapeDtypeStruct carrying its NamedSharding (a restore target for orbax)."""
  leaves, treedef = jax.tree.flatten(abstract)
  sharding_leaves = jax.tree.leaves(shardings)
  return jax.tree.unflatten(treedef, [jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s)
                                      for x, s in zip(leaves, sharding_leaves, strict=True)])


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
  with activate(mesh, rules):
    opt_state = jax.eval_shape(tx.init, pure(params))
  # Optimiser moments mirror the params' tree: shard them like the parameters they track; scalars are replicated.
  replicated = NamedSharding(mesh, PartitionSpec())
  params_def = jax.tree.structure(pure(params))
  opt_shardings = jax.tree.map(
      lambda sub: param_shardings if jax.tree.structure(sub) == params_def else jax.tree.map(lambda _: replicated, sub),
      opt_state, is_leaf=lambda x: jax.tree.structure(x) == params_def or not jax.tree.leaves(x) or
      isinstance(x, jax.ShapeDtypeStruct))
  abstract = TrainState(step=jax.ShapeDtypeStruct((), jnp.int32), params=pure(params), frozen=pure(frozen),
                        opt_state=opt_state)
  shardings = TrainState(step=replicated, params=param_shardings, frozen=tree_shardings(frozen, mesh, rules),
                         opt_state=opt_shardings)
  abstract = with_shardings(abstract, shardings)
  return graphdef, abstract, shardings


def init_train_state(model_factory, trainable, tx: optax.GradientTransformation, mesh: Mesh, rules, seed: int
                     ) -> tuple[nnx.GraphDef, TrainState, TrainState]:
  """Builds the model's weights directly into their shardings. Returns (graphdef, state, shardings)."""
  graphdef, _, shardings = abstract_train_state(model_factory, trainable, tx, mesh, rules)

  def init() -> TrainState:
    model = model_factory(nnx.Rngs(seed))
    _, params, frozen = nnx.split(model, trainable, ...)
    params, frozen = pure(params), pure(frozen)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, frozen=frozen, opt_state=tx.init(params))

  with activate(mesh, rules):
    state = jax.jit(init, out_shardings=shardings)()
  return graphdef, state, shardings


def count_parameters(state: TrainState) -> tuple[int, int]:
  """(trainable, frozen) parameter counts."""
  size = lambda tree: int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))  # noqa: E731
  return size(state.params), size(state.frozen)
