"""Model checkpoints: a folder with ``config.json`` (our Config), ``checkpoint.json`` (what model it holds) and
``state/`` (the model's parameters keyed by their "/"-joined nnx path, in safetensors files ``part-NNNNN.safetensors``
of at most 256 MiB each (or one larger array), listed in ``state/parts.json``).

``save_checkpoint`` writes atomically (nothing is left at ``path`` if it fails); ``StateWriter`` writes the parts as
arrays (or single layers of stacked arrays) arrive, so a converter holds one tensor at a time; ``load_checkpoint(path)``
builds the model abstractly (nnx.eval_shape) and reads each array (each device's slice, from a memory map, when it
is sharded) straight into its sharding; ``open_state`` gives every stored array's place, for reading one at a time.
Kinds: "llada" (a converted backbone; models.llada.LLaDA(config.model, config.lora)), "siglip" (a vision tower;
models.vision.SiglipVisionTower(config.vision)) and "mvlad" (the assembled
planner, models.mvlad.MVLAD(config)).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from mvlad_jax.config import Config, read_config_json, save_config
from mvlad_jax.convert import safetensors_io
from mvlad_jax.convert.safetensors_io import (NUMPY_NAMES, TensorInfo, Writer, cast, dtype_name, group_by_size,
                                              read_header, read_tensor)
from mvlad_jax.errors import CheckpointError, ConfigError
from mvlad_jax.fileio import atomic_directory, atomic_write_json, read_json

# jax and flax are imported where they are used: `mvlad convert` reads and writes checkpoints without them.

CONFIG_FILE = "config.json"
META_FILE = "checkpoint.json"
STATE_DIR = "state"
PARTS_FILE = "parts.json"
PART_NAME = "part-{:05d}.safetensors"
PART_BYTES = 256 * 1024 ** 2
FORMAT_VERSION = 2  # 1: orbax parts (before the streaming converter); not read any more


KINDS = ("llada", "mvlad", "siglip")


class StateWriter(Writer):
  """Writes ``state/`` at ``directory`` (must not exist) for arrays ``specs`` [(path, shape, dtype)], in any order.

  Every part's header is written first (all shapes are known), then ``write(path, value, layer)`` puts an array, or
  one layer (index on axis 0) of a stacked one, at its place in its part (``copy`` does the same from another
  safetensors file, file to file); nothing is held in memory, and writes may come from several threads.
  ``close()`` checks that every array was written in full, fsyncs and lists the parts; use it as a context manager.
  """

  def __init__(self, directory: Path, specs: list[tuple[str, tuple[int, ...], np.dtype]],
               part_bytes: int | None = None):
    self.directory = Path(directory).absolute()
    self.directory.mkdir(parents=True)
    self.parts = group_by_size(specs, PART_BYTES if part_bytes is None else part_bytes)
    super().__init__([(self.directory / PART_NAME.format(i), part) for i, part in enumerate(self.parts)],
                     {"format": "mvlad"})

  def write(self, path: str, value: np.ndarray, layer: int | None = None) -> None:
    super().write(path, cast(np.ascontiguousarray(value), self.where[path][3]), layer, layer=True)

  def copy(self, path: str, source: TensorInfo, layer: int | None = None) -> None:
    super().copy(path, source, layer, layer=True)

  def close(self) -> None:
    super().close()
    atomic_write_json(self.directory / PARTS_FILE, {"parts": [[key for key, _, _ in part] for part in self.parts]})


def write_state(directory: Path, tree: dict[str, Any], part_bytes: int | None = None) -> None:
  """Writes a nested dict of arrays (numpy or jax, fully addressable) at ``directory`` (must not exist), in parts."""
  import jax

  leaves = [("/".join(map(str, keys)), leaf) for keys, leaf in _leaves(tree)]
  specs = [(path, tuple(np.shape(leaf)), np.dtype(leaf.dtype)) for path, leaf in leaves]
  with StateWriter(directory, specs, part_bytes) as writer:
    for path, leaf in leaves:
      writer.write(path, np.asarray(jax.device_get(leaf)))


def open_state(directory: Path) -> dict[str, TensorInfo]:
  """Every stored array's place ("/"-joined path -> TensorInfo), from ``parts.json`` and the parts' headers."""
  directory = Path(directory).absolute()
  try:
    parts = json.loads((directory / PARTS_FILE).read_text())["parts"]
    if not isinstance(parts, list):
      raise TypeError("parts is not a list")
  except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
    raise CheckpointError(f"{directory}: unreadable {PARTS_FILE} ({type(e).__name__}: {e})") from None
  stored: dict[str, TensorInfo] = {}
  for i, paths in enumerate(parts):
    header = read_header(directory / PART_NAME.format(i))
    listed = set(map(str, paths)) if isinstance(paths, list) else set()
    if set(header) != listed:
      raise CheckpointError(f"{directory / PART_NAME.format(i)}: holds other arrays than {PARTS_FILE} lists")
    stored.update(header)
  return stored


def _read_into_sharding(info: TensorInfo, target: jax.ShapeDtypeStruct) -> jax.Array:
  """One stored array as a jax.Array in ``target.sharding``; each device reads only its slice when sharded."""
  import jax

  if target.sharding is None or target.sharding.is_fully_replicated or not info.shape:
    return jax.device_put(read_tensor(info), target.sharding)
  mapped = np.memmap(info.file, safetensors_io.numpy_dtype(info.dtype), "r", offset=info.begin, shape=info.shape)
  try:
    return jax.make_array_from_callback(info.shape, target.sharding, lambda index: np.array(mapped[index]))
  finally:
    mapped._mmap.close()  # unmaps now: its pages leave this process's resident set


def restore_state(directory: Path, target: dict[str, Any]) -> dict[str, Any]:
  """Restores ``write_state``'s arrays into ``target`` (nested dict of ShapeDtypeStruct with shardings), one array
  at a time; a missing, unexpected or differently shaped parameter is a CheckpointError naming it."""
  from mvlad_jax.tree_paths import nest

  directory = Path(directory).absolute()
  wanted = {"/".join(map(str, keys)): (keys, leaf) for keys, leaf in _leaves(target)}
  stored = open_state(directory)
  check_tree_matches(stored, {path: leaf for path, (_, leaf) in wanted.items()}, str(directory))
  return nest([(keys, _read_into_sharding(stored[path], leaf)) for path, (keys, leaf) in wanted.items()])


@contextlib.contextmanager
def checkpoint_folder(path: str | Path, config: Config, kind: str) -> Iterator[Path]:
  """Yields a temp folder holding config.json + checkpoint.json, for the caller to add ``STATE_DIR``; it becomes
  ``path`` (atomically) only if the block succeeds."""
  if kind not in KINDS:
    raise CheckpointError(f"unknown checkpoint kind {kind!r} ({', '.join(KINDS)})")
  try:
    with atomic_directory(path) as tmp:
      save_config(config, tmp / CONFIG_FILE)
      atomic_write_json(tmp / META_FILE, {"kind": kind, "format": FORMAT_VERSION})
      yield tmp
  except OSError as e:  # e.g. a full disk: one line, and atomic_directory has removed the temp folder
    raise CheckpointError(f"{path}: write failed ({e.strerror or e})") from None


def save_checkpoint(path: str | Path, config: Config, model: nnx.Module, kind: str = "llada") -> None:
  """Atomically writes ``path`` = config.json + checkpoint.json + state/ holding ``model``'s parameters (all
  nnx.Param, LoRA included)."""
  from flax import nnx

  with checkpoint_folder(path, config, kind) as tmp:
    write_state(tmp / STATE_DIR, nnx.to_pure_dict(nnx.state(model, nnx.Param)))


def read_meta(path: Path) -> tuple[Config, str]:
  if not path.is_dir():
    raise CheckpointError(f"checkpoint not found: {path}")
  for name in (CONFIG_FILE, META_FILE, STATE_DIR):
    if not (path / name).exists():
      raise CheckpointError(f"{path}: not a checkpoint folder (missing {name})")
  meta = read_json(path / META_FILE, "checkpoint.json", CheckpointError)
  kind = meta.get("kind") if isinstance(meta, dict) else None
  if kind not in KINDS:
    raise CheckpointError(f"{path / META_FILE}: unknown kind {kind!r} ({', '.join(KINDS)})")
  if meta.get("format") != FORMAT_VERSION:
    raise CheckpointError(f"{path / META_FILE}: checkpoint format {meta.get('format')!r}, this version reads "
                          f"{FORMAT_VERSION} (format 1 was orbax parts: convert the source again)")
  try:
    config = read_config_json(path / CONFIG_FILE)
  except ConfigError as e:
    raise CheckpointError(str(e)) from None
  return config, kind


def abstract_model(config: Config, kind: str = "llada") -> nnx.Module:
  """The model of checkpoint ``kind`` (one of KINDS, see the module docstring) for ``config``, with ShapeDtypeStruct
  leaves (no memory allocated)."""
  from flax import nnx

  from mvlad_jax.models.llada import LLaDA
  from mvlad_jax.models.mvlad import MVLAD
  from mvlad_jax.models.vision import SiglipVisionTower

  build = {"llada": lambda: LLaDA(config.model, config.lora, rngs=nnx.Rngs(0)),
           "siglip": lambda: SiglipVisionTower(config.vision, rngs=nnx.Rngs(0))}.get(
               kind, lambda: MVLAD(config, rngs=nnx.Rngs(0)))  # "mvlad"
  return nnx.eval_shape(build)


def load_checkpoint(path: str | Path, *, mesh: jax.sharding.Mesh | None = None,
                    config: Config | None = None) -> tuple[Config, nnx.Module]:
  """Loads a checkpoint folder; returns (config, model).

  With ``mesh``, every array is restored directly into the sharding its logical axes map to under
  ``config.mesh.logical_axis_rules``; otherwise onto the first device. ``config`` overrides the stored one (it must
  describe the same parameters, e.g. other dtypes of computation or remat policy).
  """
  import jax
  from flax import nnx

  from mvlad_jax import sharding

  path = Path(path)
  stored_config, kind = read_meta(path)
  config = config or stored_config
  model = abstract_model(config, kind)
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)
  if mesh is None:
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    shardings = jax.tree.map(lambda _: device, params)
  else:
    shardings = sharding.tree_shardings(params, mesh, config.mesh.logical_axis_rules)
  target = jax.tree.map(lambda v, s: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=s), nnx.to_pure_dict(params),
                        nnx.to_pure_dict(shardings))
  restored = restore_state(path / STATE_DIR, target)
  nnx.replace_by_pure_dict(params, restored)
  if jax.tree.leaves(rest):
    raise CheckpointError(f"{path}: model kind {kind!r} has non-parameter state, which checkpoints do not hold")
  return config, nnx.merge(graphdef, params, rest)


def _leaves(tree: Any, keys: tuple = ()) -> list[tuple[tuple, Any]]:
  """(key path, leaf) of a nested dict, depth first in key order (keys keep their type, e.g. int list indices)."""
  if isinstance(tree, dict):
    return [leaf for key in tree for leaf in _leaves(tree[key], keys + (key,))]
  return [(keys, tree)]


def check_tree_matches(stored: dict[str, TensorInfo], wanted: dict[str, Any], where: str) -> None:
  """Stored arrays of known dtypes with the same keys, shapes and dtypes, or a CheckpointError naming the first
  difference."""
  for path, info in stored.items():
    if info.dtype not in NUMPY_NAMES:
      raise CheckpointError(f"{info.file}: parameter {path!r} has unsupported dtype {info.dtype}")
  missing = sorted(set(wanted) - set(stored))
  if missing:
    raise CheckpointError(f"{where}: missing parameter {missing[0]!r} ({len(missing)} missing)")
  unexpected = sorted(set(stored) - set(wanted))
  if unexpected:
    raise CheckpointError(f"{where}: unexpected parameter {unexpected[0]!r} ({len(unexpected)} unexpected)")
  for key in sorted(wanted):
    have, want = stored[key], wanted[key]
    if tuple(have.shape) != tuple(want.shape):
      raise CheckpointError(f"{where}: parameter {key!r} has shape {tuple(have.shape)}, expected {tuple(want.shape)}")
    if have.dtype != dtype_name(want.dtype):
      raise CheckpointError(f"{where}: parameter {key!r} has dtype {NUMPY_NAMES[have.dtype]}, expected {want.dtype}")
