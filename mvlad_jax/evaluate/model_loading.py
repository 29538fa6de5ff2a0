"""The MVLAD model to evaluate, from either kind of checkpoint, restored straight into the mesh's shardings.

``--checkpoint`` may be
- a model checkpoint folder of kind "mvlad" (config.json + checkpoint.json + state/, mvlad_jax.checkpoint), or
- a training workdir (WORKDIR/checkpoints/<step>/, mvlad_jax.train.checkpoint): its latest step, or
- one step folder of a workdir (WORKDIR/checkpoints/<step>).
The parameters must match the given config's model; the config's decode/data sections are what evaluation uses.
"""

from __future__ import annotations

from pathlib import Path

import jax
from flax import nnx

from mvlad_jax.config import Config
from mvlad_jax.errors import CheckpointError, ConfigError


def add_model_arguments(parser) -> None:
  """--config (default: the checkpoint's), --checkpoint and --force, as every command that loads a model takes them."""
  from mvlad_jax.cli import add_config_argument
  from mvlad_jax.fileio import add_force_argument

  add_config_argument(parser, missing="default: the config --checkpoint recorded")
  parser.add_argument("--checkpoint", required=True, help="model checkpoint folder or training workdir")
  add_force_argument(parser)


def config_path(config: str | None, checkpoint: str | Path) -> str:
  """--config, or the config a training workdir (or a model checkpoint folder) recorded when --config is not given."""
  if config:
    return config
  path = Path(checkpoint)
  for candidate in (path / "config.json", path.parent.parent / "config.json" if path.name.isdigit() else None):
    if candidate is not None and candidate.is_file():
      return str(candidate)
  raise ConfigError(f"--config not given and {path} records no config.json (pass --config FILE)")


def load_model(checkpoint: str | Path, config: Config, mesh: jax.sharding.Mesh) -> nnx.Module:
  """The MVLAD model of ``checkpoint`` with its parameters sharded on ``mesh`` by config.mesh's rules."""
  path = Path(checkpoint)
  if not path.exists():
    raise CheckpointError(f"checkpoint not found: {path}")
  if (path / "checkpoint.json").is_file():
    from mvlad_jax.checkpoint import load_checkpoint, read_meta

    _, kind = read_meta(path)
    if kind != "mvlad":
      raise CheckpointError(f"{path}: holds a {kind!r} model; evaluation needs an assembled 'mvlad' checkpoint")
    return load_checkpoint(path, mesh=mesh, config=config)[1]
  if (path / "checkpoints").is_dir():
    return load_training_step(path, None, config, mesh)[0]
  if path.parent.name == "checkpoints" and path.name.isdigit():
    return load_training_step(path.parent.parent, int(path.name), config, mesh)[0]
  raise CheckpointError(f"{path}: neither a model checkpoint (checkpoint.json) nor a training workdir (checkpoints/)")


def load_on_mesh(checkpoint: str | Path, config: Config) -> tuple[jax.sharding.Mesh, nnx.Module]:
  """The mesh of config.mesh and ``checkpoint``'s model sharded on it by the mesh's rules."""
  from mvlad_jax.sharding import activate, make_mesh

  mesh = make_mesh(config.mesh)
  with activate(mesh, config.mesh.logical_axis_rules):
    return mesh, load_model(checkpoint, config, mesh)


def load_training_step(workdir: Path, step: int | None, config: Config, mesh: jax.sharding.Mesh
                       ) -> tuple[nnx.Module, int]:
  """(model, step) of checkpoint ``step`` (None: the newest) of a training workdir."""
  from mvlad_jax.models.mvlad import MVLAD
  from mvlad_jax.train.checkpoint import restore_step
  from mvlad_jax.train.optimizer import inference_params, make_optimizer, trainable_filter
  from mvlad_jax.train.state import abstract_model, abstract_train_state, pure, to_declared

  # The optimiser only shapes the restore target; its moments are restored and dropped (a weight average, if the run
  # kept one, is what the model gets).
  tx = make_optimizer(config.train, max(config.train.steps, 1))
  graphdef, abstract, _ = abstract_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable_filter(config), tx,
                                               mesh, config.mesh.logical_axis_rules)
  step, state = restore_step(workdir, step, abstract)
  if state is None:
    raise CheckpointError(f"{workdir}/checkpoints holds no checkpoint")
  # The state holds fp32 masters of the trainable parameters: the model gets them in its declared dtypes.
  declared = nnx.split(abstract_model(lambda rngs: MVLAD(config, rngs=rngs), mesh, config.mesh.logical_axis_rules),
                       trainable_filter(config), ...)[1]
  return nnx.merge(graphdef, to_declared(inference_params(state), pure(declared)), state.frozen), step
