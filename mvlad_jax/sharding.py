"""Device meshes and logical-axis sharding. Model code names logical axes only; MeshConfig maps them to mesh axes."""

from __future__ import annotations

import contextlib
import math
import threading
from typing import Any, Iterator, Sequence

import jax
import numpy as np
from flax import nnx
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

from mvlad_jax.config import MeshConfig
from mvlad_jax.errors import ConfigError


def mesh_shape(config: MeshConfig, num_devices: int) -> tuple[int, ...]:
  """Resolves a -1 entry of ``config.shape`` to the devices left over; checks the product."""
  shape = list(config.shape)
  if len(shape) != len(config.axis_names):
    raise ConfigError(f"mesh.shape {tuple(shape)} and mesh.axis_names {config.axis_names} differ in length")
  if shape.count(-1) > 1:
    raise ConfigError(f"mesh.shape {tuple(shape)} has more than one -1")
  known = math.prod(s for s in shape if s != -1)
  if -1 in shape:
    if num_devices % known:
      raise ConfigError(f"mesh.shape {tuple(shape)} does not divide {num_devices} devices")
    shape[shape.index(-1)] = num_devices // known
  if math.prod(shape) != num_devices:
    raise ConfigError(f"mesh.shape {tuple(shape)} needs {math.prod(shape)} devices, have {num_devices}")
  return tuple(shape)


def make_mesh(config: MeshConfig, devices: Sequence[jax.Device] | None = None) -> Mesh:
  """A mesh over ``devices`` (default: all) with Auto axis types, as jit with NamedSharding expects."""
  devices = list(jax.devices() if devices is None else devices)
  shape = mesh_shape(config, len(devices))
  try:
    grid = jax.experimental.mesh_utils.create_device_mesh(shape, devices)
  except Exception:  # non-physical device sets (virtual CPU, AOT topologies with odd shapes)
    grid = np.asarray(devices).reshape(shape)
  return Mesh(grid, config.axis_names, axis_types=(AxisType.Auto,) * len(shape))


def logical_to_spec(logical_axes: Sequence[str | None], rules: Sequence[tuple[str, str | None]],
                    shape: Sequence[int] | None = None, mesh: Mesh | None = None) -> PartitionSpec:
  """Maps logical axis names to a PartitionSpec by ``rules``; an unknown name is replicated; a mesh axis is used once.

  With ``shape`` and ``mesh``, a dim the mesh axis does not divide stays replicated (jit refuses uneven shardings;
  e.g. a LoRA rank of 6 on 4 FSDP devices).
  """
  table = dict(rules)
  sizes = dict(mesh.shape) if mesh is not None else {}
  used: set[str] = set()
  spec = []
  for dim, name in enumerate(logical_axes):
    axis = table.get(name) if name is not None else None
    if axis is not None and (axis in used or (shape is not None and shape[dim] % sizes.get(axis, 1))):
      axis = None
    if axis is not None:
      used.add(axis)
    spec.append(axis)
  return PartitionSpec(*spec)


def tree_shardings(tree: Any, mesh: Mesh, rules) -> Any:
  """NamedShardings for every leaf of a tree holding nnx Variables (by their axis names) and plain arrays
  (replicated). Variables become one NamedSharding each, a valid prefix for jit's in/out_shardings."""

  def one(leaf):
    if isinstance(leaf, nnx.Variable):  # its logical axis names: the out_sharding it was annotated with
      names, value = leaf.get_metadata().get("out_sharding"), leaf.get_value()
      if names and len(names) == np.ndim(value):
        return NamedSharding(mesh, logical_to_spec(names, rules, np.shape(value), mesh))
    return NamedSharding(mesh, PartitionSpec())

  return jax.tree.map(one, tree, is_leaf=lambda x: isinstance(x, nnx.Variable))


def sharding_context():
  """Builds variables without eager sharding when no mesh is active (tests, conversion on one host); under
  ``activate`` they are sharded at creation."""
  if jax.sharding.get_abstract_mesh().empty:
    return nnx.use_eager_sharding(False)
  return contextlib.nullcontext()


_activation_context = threading.local()  # (mesh, rules) for constrain_batch, set by ``activations``


def constrain_batch(x: jax.Array) -> jax.Array:
  """Pins the leading (batch) dim of an activation to the mesh axis the rules give "batch"; the other dims stay
  unconstrained. A no-op outside ``activations`` (entered by the train step only, so decoding is as before), or
  when that axis does not divide the batch.

  Why: under FSDP ("batch" and "embed" both on "fsdp") nothing else tells XLA's sharding propagation that
  activations split by batch; from the weights alone it shards the activations' embed dim instead and keeps the
  whole global batch on every device (the 8B plan held [32, 1470, 12288] fp32 MLP activations per device).
  """
  found = batch_axis(x.shape[0]) if x.ndim else None
  if found is None:
    return x
  mesh, axis = found
  spec = PartitionSpec(axis, *([PartitionSpec.UNCONSTRAINED] * (x.ndim - 1)))
  return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))


def batch_axis(batch: int) -> tuple[Mesh, str] | None:
  """(mesh, the mesh axis "batch" maps to) inside ``activations`` when that axis splits a batch of ``batch`` over
  more than one device; None otherwise (e.g. for models.attention's splash kernel, run per device under it)."""
  mesh, rules = getattr(_activation_context, "value", (None, None))
  if mesh is None:
    return None
  axis = logical_to_spec(("batch",), rules, (batch,), mesh)[0]
  if axis is None or mesh.shape[axis] == 1:
    return None
  return mesh, axis


@contextlib.contextmanager
def activations(mesh: Mesh, rules) -> Iterator[None]:
  """Turns on ``constrain_batch`` for the code traced inside; unlike ``activate`` it may be entered inside jit."""
  previous = getattr(_activation_context, "value", (None, None))
  _activation_context.value = (mesh, tuple(rules))
  try:
    yield
  finally:
    _activation_context.value = previous


@contextlib.contextmanager
def activate(mesh: Mesh, rules) -> Iterator[None]:
  """The context in which sharded modules are built and run: the mesh and the logical axis rules."""
  with jax.set_mesh(mesh), nnx.logical_axis_rules(tuple(rules)):
    yield
