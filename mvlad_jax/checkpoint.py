"""Model checkpoints: a folder with ``config.json`` (our Config), ``checkpoint.json`` (what model it holds) and
``state/`` (the model's parameters as a nested dict of arrays keyed by nnx path, in orbax checkpoints of at most
256 MiB each, listed in ``state/parts.json``).

``save_checkpoint`` writes atomically (nothing is left at ``path`` if it fails); ``load_checkpoint(path)`` builds the
model abstractly (nnx.eval_shape) and restores the arrays straight into it, optionally into a mesh's shardings.
Kinds: "llada" (a converted backbone; models.llada.LLaDA(config.model, config.lora)), "siglip" (a vision tower;
models.vision.SiglipVisionTower(config.vision)) and "mvlad" (the assembled
planner, models.mvlad.MVLAD(config)).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from mvlad_jax.config import Config, read_config_json, save_config
from mvlad_jax.errors import CheckpointError, ConfigError
from mvlad_jax.fileio import atomic_directory, atomic_write_json

CONFIG_FILE = "config.json"
META_FILE = "checkpoint.json"
STATE_DIR = "state"
PARTS_FILE = "parts.json"
PART_NAME = "part-{:05d}"
PART_BYTES = 256 * 1024 ** 2
FORMAT_VERSION = 1


def _build_llada(config: Config, rngs: nnx.Rngs) -> nnx.Module:
  from mvlad_jax.models.llada import LLaDA

  return LLaDA(config.model, config.lora, rngs=rngs)


def _build_mvlad(config: Config, rngs: nnx.Rngs) -> nnx.Module:
  from mvlad_jax.models.mvlad import MVLAD

  return MVLAD(config, rngs=rngs)


def _build_siglip(config: Config, rngs: nnx.Rngs) -> nnx.Module:
  from mvlad_jax.models.vision import SiglipVisionTower

  return SiglipVisionTower(config.vision, rngs=rngs)


BUILDERS: dict[str, Callable[[Config, nnx.Rngs], nnx.Module]] = {
    "llada": _build_llada, "mvlad": _build_mvlad, "siglip": _build_siglip}


def write_state(directory: Path, tree: dict[str, Any], part_bytes: int | None = None) -> None:
  """Writes a nested dict of arrays (numpy or jax) at ``directory`` (must not exist), in parts.

  Each part is its own orbax checkpoint of at most ``part_bytes`` (or one larger array), written one after the
  other, because orbax's write holds a copy of everything it is given: in parts, a save holds the model plus one part.
  ``parts.json`` lists each part's "/"-joined parameter paths.
  """
  directory = Path(directory).absolute()
  directory.mkdir(parents=True)
  part_bytes = PART_BYTES if part_bytes is None else part_bytes
  parts: list[list[tuple[tuple, Any]]] = [[]]
  size = 0
  for keys, leaf in _leaves(tree):
    nbytes = int(np.prod(np.shape(leaf))) * np.dtype(leaf.dtype).itemsize
    if parts[-1] and size + nbytes > part_bytes:
      parts.append([])
      size = 0
    parts[-1].append((keys, leaf))
    size += nbytes
  parts = [part for part in parts if part]
  checkpointer = ocp.StandardCheckpointer()
  try:
    for i, part in enumerate(parts):
      try:
        checkpointer.save(directory / PART_NAME.format(i), _nest(part))
        checkpointer.wait_until_finished()
      except Exception as e:
        raise_if_disk_full(e, directory)
        raise
  finally:
    checkpointer.close()
  sizes = {str(p.relative_to(directory)): p.stat().st_size for p in sorted(directory.rglob("*")) if p.is_file()}
  atomic_write_json(directory / PARTS_FILE, {"parts": [["/".join(map(str, k)) for k, _ in part] for part in parts],
                                             "files": sizes})


def raise_if_disk_full(error: BaseException, where: Path) -> None:
  """Orbax/tensorstore report a full disk (or RLIMIT_FSIZE) as ValueError text; make it the OSError it is."""
  import errno
  import re

  text = str(error)
  code = re.search(r"os_error_code='?(\d+)", text)
  number = int(code.group(1)) if code else (errno.ENOSPC if "No space left" in text else
                                            errno.EFBIG if "File too large" in text else None)
  if number in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT):
    raise OSError(number, os.strerror(number), str(where)) from None


def check_state_files(directory: Path, record: dict) -> None:
  """A file of ``record["files"]`` (sizes written by ``write_state``) missing or truncated: a CheckpointError."""
  sizes = record.get("files") if isinstance(record, dict) else None
  if not isinstance(sizes, dict):
    return  # written before sizes were recorded
  for name, size in sizes.items():
    path = directory / name
    if not path.is_file():
      raise CheckpointError(f"{directory}: damaged checkpoint, missing file {name}")
    if path.stat().st_size != size:
      raise CheckpointError(f"{directory}: damaged checkpoint, truncated file {name} ({path.stat().st_size} of "
                            f"{size} bytes)")


def write_checkpoint_folder(path: str | Path, config: Config, tree: dict[str, Any], kind: str = "llada") -> None:
  """Atomically writes ``path`` = config.json + checkpoint.json + state/ from a nested dict of arrays."""
  if kind not in BUILDERS:
    raise CheckpointError(f"unknown checkpoint kind {kind!r} ({', '.join(BUILDERS)})")
  with atomic_directory(path) as tmp:
    save_config(config, tmp / CONFIG_FILE)
    atomic_write_json(tmp / META_FILE, {"kind": kind, "format": FORMAT_VERSION})
    write_state(tmp / STATE_DIR, tree)


def save_checkpoint(path: str | Path, config: Config, model: nnx.Module, kind: str = "llada") -> None:
  """Saves ``model``'s parameters (all nnx.Param, LoRA included) with ``config``."""
  write_checkpoint_folder(path, config, nnx.to_pure_dict(nnx.state(model, nnx.Param)), kind)


def read_meta(path: Path) -> tuple[Config, str]:
  if not path.is_dir():
    raise CheckpointError(f"checkpoint not found: {path}")
  for name in (CONFIG_FILE, META_FILE, STATE_DIR):
    if not (path / name).exists():
      raise CheckpointError(f"{path}: not a checkpoint folder (missing {name})")
  try:
    meta = json.loads((path / META_FILE).read_text())
  except json.JSONDecodeError as e:
    raise CheckpointError(f"{path / META_FILE}: malformed JSON ({e})") from None
  kind = meta.get("kind") if isinstance(meta, dict) else None
  if kind not in BUILDERS:
    raise CheckpointError(f"{path / META_FILE}: unknown kind {kind!r} ({', '.join(BUILDERS)})")
  try:
    config = read_config_json(path / CONFIG_FILE)
  except ConfigError as e:
    raise CheckpointError(str(e)) from None
  return config, kind


def abstract_model(config: Config, kind: str = "llada") -> nnx.Module:
  """The model for ``config`` with ShapeDtypeStruct leaves (no memory allocated)."""
  return nnx.eval_shape(lambda: BUILDERS[kind](config, nnx.Rngs(0)))


def restore_state(directory: Path, target: dict[str, Any]) -> dict[str, Any]:
  """Restores ``write_state``'s arrays into ``target`` (nested dict of ShapeDtypeStruct with shardings), part by
  part; a missing, unexpected or differently shaped parameter is a CheckpointError naming it."""
  directory = Path(directory).absolute()
  wanted = {"/".join(map(str, keys)): (keys, leaf) for keys, leaf in _leaves(target)}
  try:
    record = json.loads((directory / PARTS_FILE).read_text())
    parts = record["parts"]
  except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
    raise CheckpointError(f"{directory}: unreadable {PARTS_FILE} ({type(e).__name__}: {e})") from None
  check_state_files(directory, record)
  checkpointer = ocp.StandardCheckpointer()
  try:
    stored: dict[str, Any] = {}
    for i, _ in enumerate(parts):
      meta = _orbax_call(lambda: checkpointer.metadata(directory / PART_NAME.format(i)), directory, i)
      meta = getattr(getattr(meta, "item_metadata", meta), "tree", getattr(meta, "item_metadata", meta))
      stored.update({"/".join(map(str, k)): leaf for k, leaf in _leaves(meta)})
    check_tree_matches(stored, {path: leaf for path, (_, leaf) in wanted.items()}, str(directory))
    restored = []
    for i, paths in enumerate(parts):
      sub_target = _nest([wanted[path] for path in paths])
      restored += _leaves(_orbax_call(lambda: checkpointer.restore(directory / PART_NAME.format(i), sub_target),
                                      directory, i))
  finally:
    checkpointer.close()
  return _nest(restored)


def _orbax_call(call: Callable[[], Any], directory: Path, part: int) -> Any:
  """Runs an orbax read; any failure (orbax and tensorstore raise many kinds) is one CheckpointError line."""
  try:
    return call()
  except CheckpointError:
    raise
  except Exception as e:
    first = (str(e).splitlines() or [""])[0][:200]
    raise CheckpointError(f"{directory / PART_NAME.format(part)}: damaged checkpoint part ({type(e).__name__}: "
                          f"{first})") from None


def load_checkpoint(path: str | Path, *, mesh: jax.sharding.Mesh | None = None,
                    config: Config | None = None) -> tuple[Config, nnx.Module]:
  """Loads a checkpoint folder; returns (config, model).

  With ``mesh``, every array is restored directly into the sharding its logical axes map to under
  ``config.mesh.logical_axis_rules``; otherwise onto the first device. ``config`` overrides the stored one (it must
  describe the same parameters, e.g. other dtypes of computation or remat policy).
  """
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
    shardings = sharding.state_shardings(params, mesh, config.mesh.logical_axis_rules)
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
    out = []
    for key in tree:
      out += _leaves(tree[key], keys + (key,))
    return out
  return [(keys, tree)]


def _nest(leaves: list[tuple[tuple, Any]]) -> dict[str, Any]:
  tree: dict = {}
  for keys, leaf in leaves:
    node = tree
    for key in keys[:-1]:
      node = node.setdefault(key, {})
    node[keys[-1]] = leaf
  return tree


def check_tree_matches(stored: dict[str, Any], wanted: dict[str, Any], where: str) -> None:
  """Same keys, shapes and dtypes, or a CheckpointError naming the first difference."""
  missing = sorted(set(wanted) - set(stored))
  if missing:
    raise CheckpointError(f"{where}: missing parameter {missing[0]!r} ({len(missing)} missing)")
  unexpected = sorted(set(stored) - set(wanted))
  if unexpected:
    raise CheckpointError(f"{where}: unexpected parameter {unexpected[0]!r} ({len(unexpected)} unexpected)")
  for key in sorted(wanted):
    have, want = stored[key], wanted[key]
    have_shape = tuple(getattr(have, "shape", ()))
    if have_shape != tuple(want.shape):
      raise CheckpointError(f"{where}: parameter {key!r} has shape {have_shape}, expected {tuple(want.shape)}")
    have_dtype = getattr(have, "dtype", None)
    if have_dtype is not None and np.dtype(have_dtype) != np.dtype(want.dtype):
      raise CheckpointError(f"{where}: parameter {key!r} has dtype {np.dtype(have_dtype)}, expected {want.dtype}")
