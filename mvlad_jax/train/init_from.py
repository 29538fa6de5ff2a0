"""Starting weights for a run (train.init_checkpoint), placed into the fresh train state's shardings:

- a training workdir (WORKDIR/checkpoints/<step>/, e.g. stage 1 for stage 2): every parameter of its latest step;
- a model checkpoint folder (checkpoint.json; `mvlad convert hf-to-jax` output) of kind "llada" (the backbone: its
  parameters land under ``backbone/``) or "mvlad" (the whole model).
Parameters the source lacks (LoRA factors, action rows, a vision tower) keep their fresh initialisation. The step and
the optimiser state always start afresh.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import optax
from flax import nnx

from mvlad_jax.errors import CheckpointError, ConfigError
from mvlad_jax.train.checkpoint import restore_step
from mvlad_jax.train.state import TrainState
from mvlad_jax.tree_paths import flatten, map_named


def _overlay(tree: Any, source: dict[str, jax.Array], where: str) -> tuple[Any, int]:
  """``tree`` with every leaf whose path is in ``source`` replaced (cast + placed in the leaf's sharding)."""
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

  return map_named(one, tree), count


def _from_workdir(path: Path, abstract: TrainState) -> dict[str, jax.Array]:
  _, restored = restore_step(path, None, abstract)
  if restored is None:
    raise ConfigError(f"train.init_checkpoint {str(path)!r}: its checkpoints/ folder holds no checkpoint")
  return {**flatten(restored.params), **flatten(restored.frozen)}


def _from_model_checkpoint(path: Path, mesh) -> dict[str, jax.Array]:
  from mvlad_jax.checkpoint import load_checkpoint, read_meta
  _, kind = read_meta(path)
  _, model = load_checkpoint(path, mesh=mesh)
  prefix = "backbone/" if kind == "llada" else ""
  return flatten(nnx.to_pure_dict(nnx.state(model, nnx.Param)), prefix)


def init_from(source: str, fresh: TrainState, abstract: TrainState, tx: optax.GradientTransformation, mesh
              ) -> TrainState:
  """``fresh`` with the weights of ``source`` (see the module docstring) and a fresh optimiser state."""
  path = Path(source)
  if (path / "checkpoints").is_dir():
    weights = _from_workdir(path, abstract)
  elif (path / "checkpoint.json").is_file():
    weights = _from_model_checkpoint(path, mesh)
  else:
    raise ConfigError(f"train.init_checkpoint {source!r}: neither a training workdir (checkpoints/) nor a model "
                      "checkpoint folder (checkpoint.json)")
  params, n_params = _overlay(fresh.params, weights, source)
  frozen, n_frozen = _overlay(fresh.frozen, weights, source)
  if n_params + n_frozen == 0:
    raise CheckpointError(f"train.init_checkpoint {source!r}: none of its {len(weights)} parameters is in this model")
  shardings = jax.tree.map(lambda x: x.sharding, fresh.opt_state)
  opt_state = jax.jit(tx.init, out_shardings=shardings)(params)
  print(f"mvlad train: initialised {n_params + n_frozen} parameter arrays from {source}")
  return fresh.replace(params=params, frozen=frozen, opt_state=opt_state)
