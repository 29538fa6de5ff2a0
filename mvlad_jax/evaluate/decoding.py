"""Jitted MVLAD batch decoding for evaluation and planning, sharded over the mesh's batch axis, with wall-clock timing.

The decoder is mvlad_jax.diffusion.decode, its forward mvlad_jax.diffusion.forward (the cameras encoded once per
batch, each step re-running only the backbone), the token layout mvlad_jax.layout.SequenceLayout.

Two compiled decoders serve one model: ``full`` (actions then explanation) and ``plan`` (stops when the trajectory
is complete: time-to-trajectory). Weights are an argument of the jitted function, so a new checkpoint of the same
shapes reuses the compiled code.

Multi-host: each process passes its own rows of the global batch (the eval pipeline's per-process shard) and gets
its own rows of the outputs back; ``gather_rows`` then concatenates host arrays of every process in process order, so
process 0 can score the whole split. The batch is split over the mesh axis that config.mesh.logical_axis_rules maps
"batch" to (as in training), which must split the batch across processes.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Mapping

import jax
import numpy as np
from flax import nnx
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding, PartitionSpec

from mvlad_jax.config import Config
from mvlad_jax.diffusion.decode import DecodeOutput, make_decoder
from mvlad_jax.diffusion.forward import build_forward
from mvlad_jax.errors import ConfigError
from mvlad_jax.layout import SequenceLayout
from mvlad_jax.sharding import logical_to_spec

# The batch entries the decoder reads (the rest of a batch stays on the host).
DECODE_KEYS = ("token_ids", "attention_mask", "action_mask", "reasoning_mask", "images", "ego_features", "ego_valid")


@dataclasses.dataclass
class TimedOutput:
  output: dict[str, np.ndarray]  # DecodeOutput fields as host numpy arrays
  seconds: float  # wall clock from dispatch to the result on the host


def batch_spec(config: Config, mesh: jax.sharding.Mesh) -> tuple[PartitionSpec, int]:
  """The leading-axis spec of a batch (logical "batch" by the config's rules) and its number of shards (rows per batch
  must split over them); checks that it splits the batch across processes, so that each process's own rows make up
  its part of the global batch."""
  spec = logical_to_spec(("batch",), config.mesh.logical_axis_rules)
  shards = int(np.prod([mesh.shape[a] for a in jax.tree.leaves(tuple(spec))], dtype=np.int64))
  if config.decode.batch_size % shards:
    raise ConfigError(f"decode.batch_size {config.decode.batch_size} is not a multiple of the {shards} shards of "
                      f"the batch axis {tuple(spec)} of the mesh {dict(mesh.shape)}")
  if jax.process_count() > 1:
    rows = NamedSharding(mesh, spec).devices_indices_map((config.decode.batch_size,))
    mine = {rows[d][0].indices(config.decode.batch_size) for d in mesh.devices.flat if d.process_index ==
            jax.process_index()}
    if len(mine) * jax.process_count() != shards:
      raise ConfigError(f"the batch axis {tuple(spec)} of the mesh {dict(mesh.shape)} does not split the batch "
                        f"evenly across the {jax.process_count()} processes (config.mesh.logical_axis_rules 'batch')")
  return spec, shards


def gather_rows(tree: Any) -> Any:
  """Host arrays with this process's rows -> the same arrays with every process's rows (process order); a no-op in
  one process. A collective: every process calls it the same number of times."""
  if jax.process_count() == 1:
    return tree
  return multihost_utils.process_allgather(tree, tiled=True)


class BatchDecoder:
  """Decodes host batches on ``mesh``: the batch is split over its mesh axis, the weights as they were loaded."""

  def __init__(self, config: Config, model: nnx.Module, mesh: jax.sharding.Mesh):
    self.config = config
    self.mesh = mesh
    graphdef, self.state = nnx.split(model)
    layout = SequenceLayout.from_config(config)
    build = build_forward(graphdef, cached=config.decode.prefix_cache)
    self._decoders = {
        plan_only: make_decoder(build, dataclasses.replace(config.decode, plan_only=plan_only), layout)
        for plan_only in (False, True)}
    self.spec, self.shards = batch_spec(config, mesh)

  def put(self, batch: Mapping[str, np.ndarray]) -> dict[str, jax.Array]:
    """The decoder's entries of this process's rows of a batch, as global arrays split over the batch axis."""
    local = {key: np.asarray(batch[key]) for key in DECODE_KEYS if key in batch}
    specs = {key: PartitionSpec(*tuple(self.spec), *([None] * (value.ndim - 1))) for key, value in local.items()}
    return multihost_utils.host_local_array_to_global_array(local, self.mesh, specs)

  def __call__(self, batch: Mapping[str, np.ndarray], rng: jax.Array, *, plan_only: bool) -> TimedOutput:
    """Decodes this process's rows (the whole batch in one process); the outputs are this process's rows."""
    arrays = self.put(batch)
    jax.block_until_ready(arrays)
    start = time.perf_counter()
    with jax.set_mesh(self.mesh):
      output: DecodeOutput = self._decoders[plan_only](self.state, arrays, rng)
    fields = {field.name: getattr(output, field.name) for field in dataclasses.fields(output)}
    if jax.process_count() > 1:
      fields = multihost_utils.global_array_to_host_local_array(
          fields, self.mesh, {k: PartitionSpec(*tuple(self.spec)) for k in fields})
    host = {name: np.asarray(value) for name, value in fields.items()}
    return TimedOutput(output=host, seconds=time.perf_counter() - start)


def latency_summary(seconds: list[float], prefix: str) -> dict[str, float | None]:
  """Median and p90 of per-batch wall times (s)."""
  if not seconds:
    return {f"{prefix}_median_s": None, f"{prefix}_p90_s": None}
  values = np.asarray(seconds, np.float64)
  return {f"{prefix}_median_s": float(np.median(values)), f"{prefix}_p90_s": float(np.percentile(values, 90))}
