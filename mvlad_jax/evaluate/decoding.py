"""Jitted MVLAD batch decoding for evaluation and planning, sharded over the mesh's batch axis, with wall-clock timing.

The decoder (mvlad_jax.diffusion.decode) wants ``forward(tokens) -> (text_logits, action_logits)`` over the token
region. For MVLAD the vision tokens do not change while decoding, so ``mvlad_build_forward`` encodes the cameras once
per batch (inside the jitted decode, before its while_loop) and each step re-runs only the backbone over
[vision tokens; token region]. With the prefix cache the cached prefix is the vision tokens plus the instruction slot.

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
from typing import Any, Callable, Mapping, Union

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding, PartitionSpec

from mvlad_jax.config import Config
from mvlad_jax.data.images import to_model_range
from mvlad_jax.diffusion.decode import CachedForward, DecodeOutput, ForwardFn, TokenLayout, make_decoder
from mvlad_jax.errors import ConfigError
from mvlad_jax.models.ego_encoder import ego_vectors, insert_ego
from mvlad_jax.models.llada import KVCache
from mvlad_jax.sharding import logical_to_spec

# The batch entries the decoder reads (the rest of a batch stays on the host).
DECODE_KEYS = ("token_ids", "attention_mask", "action_mask", "reasoning_mask", "images", "ego_features", "ego_valid")


def mvlad_build_forward(graphdef: nnx.GraphDef, *, cached: bool, condition_length: int
                        ) -> Callable[[Any, Mapping[str, jax.Array]], Union[ForwardFn, CachedForward]]:
  """``build_forward(state, batch)`` for make_decoder over an MVLAD model (vision tokens computed once per batch)."""

  def build_forward(state: Any, batch: Mapping[str, jax.Array]) -> Union[ForwardFn, CachedForward]:
    model = nnx.merge(graphdef, state)
    token_mask = batch["attention_mask"].astype(bool)  # [b, T]
    batch_size = token_mask.shape[0]
    if model.vision is not None:
      images = batch["images"]
      if jnp.issubdtype(images.dtype, jnp.integer):
        images = to_model_range(images)  # uint8 -> float32 in [-1, 1]
      vision_tokens = model.vision(images)  # [b, V, d]
    else:
      vision_tokens = jnp.zeros((batch_size, 0, model.config.model.d_model), jnp.float32)
    n_vision = vision_tokens.shape[1]
    mask = jnp.concatenate([jnp.ones((batch_size, n_vision), bool), token_mask], axis=1)  # [b, V + T]
    ego = ego_vectors(model.ego_encoder, batch)  # [b, k, d] or None (data.ego_state="embed"), once per batch

    def current():  # re-merged per call so the backbone's scan traces at the caller's level (the loop body)
      return nnx.merge(graphdef, state, copy=True)

    def sequence(backbone, tokens: jax.Array) -> jax.Array:
      x = insert_ego(backbone.embed(tokens), ego, condition_length)  # [b, T, d]
      return jnp.concatenate([vision_tokens.astype(x.dtype), x], axis=1)

    def forward(tokens: jax.Array) -> tuple[jax.Array, jax.Array]:
      backbone = current().backbone
      hidden = backbone.encode(sequence(backbone, tokens), mask)[:, n_vision:]
      return backbone.text_logits(hidden), backbone.action_logits(hidden)

    if not cached:
      return forward
    prefix = n_vision + condition_length

    def full(tokens: jax.Array) -> tuple[jax.Array, jax.Array, KVCache]:
      backbone = current().backbone
      hidden, kv = backbone.encode(sequence(backbone, tokens), mask, return_kv=True)
      cache = KVCache(keys=kv.keys[:, :, :prefix], values=kv.values[:, :, :prefix], mask=mask[:, :prefix])
      hidden = hidden[:, n_vision:]
      return backbone.text_logits(hidden), backbone.action_logits(hidden), cache

    def suffix(cache: KVCache, suffix_tokens: jax.Array) -> tuple[jax.Array, jax.Array]:
      backbone = current().backbone
      hidden = backbone.encode(backbone.embed(suffix_tokens), token_mask[:, condition_length:], prefix_kv=cache)
      return backbone.text_logits(hidden), backbone.action_logits(hidden)

    return CachedForward(full=full, suffix=suffix)

  return build_forward


@dataclasses.dataclass
class TimedOutput:
  output: dict[str, np.ndarray]  # DecodeOutput fields as host numpy arrays
  seconds: float  # wall clock from dispatch to the result on the host


def batch_spec(config: Config, mesh: jax.sharding.Mesh) -> PartitionSpec:
  """The leading-axis spec of a batch (logical "batch" by the config's rules); checks that it splits the batch across
  processes, so that each process's own rows make up its part of the global batch."""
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
  return spec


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
    layout = TokenLayout.from_config(config)
    build = mvlad_build_forward(graphdef, cached=config.decode.prefix_cache,
                                condition_length=config.data.max_instruction_tokens)
    self._decoders = {
        plan_only: make_decoder(build, dataclasses.replace(config.decode, plan_only=plan_only), layout)
        for plan_only in (False, True)}
    self.spec = batch_spec(config, mesh)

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
