"""Parameters by their "/"-joined path ("backbone/layers/q_proj/kernel"): the one naming that checkpoints, the train
state, init_from and the dry-run report share.

A path is jax's key path of a leaf (DictKey, GetAttrKey, SequenceKey entries, or plain keys of nnx paths); each entry
is written by its key, attribute name or index.
"""

from __future__ import annotations

from typing import Any, Callable, Iterable

import jax


def path_name(path: Iterable[Any]) -> str:
  """A key path as "a/b/c"."""
  return "/".join(str(getattr(k, "key", getattr(k, "name", k))) for k in path)


def flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
  """{prefix + path name: leaf} for every leaf of ``tree``."""
  return {prefix + path_name(path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def map_named(fn: Callable[[str, Any], Any], tree: Any) -> Any:
  """``tree`` with every leaf replaced by ``fn(path name, leaf)``."""
  return jax.tree_util.tree_map_with_path(lambda path, leaf: fn(path_name(path), leaf), tree)


def nest(leaves: Iterable[tuple[tuple | str, Any]]) -> dict[str, Any]:
  """A nested dict from (key tuple or "/"-joined path, leaf) pairs."""
  tree: dict = {}
  for keys, leaf in leaves:
    keys = tuple(keys.split("/")) if isinstance(keys, str) else tuple(keys)
    node = tree
    for key in keys[:-1]:
      node = node.setdefault(key, {})
    node[keys[-1]] = leaf
  return tree
