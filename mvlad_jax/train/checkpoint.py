"""Checkpoints of a run: train state + data-iterator state + config, with orbax (async, keep-N, resume-latest).

Layout: WORKDIR/checkpoints/<step>/{state,data,config}. ``state`` is the TrainState (pure arrays) restored into the
shardings of the current mesh; ``data`` is the grain iterator's state (JSON, or bytes kept as base64) so a resumed run
reads exactly the batches the interrupted one would have read; ``config`` is the run's config as JSON.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

import orbax.checkpoint as ocp

from mvlad_jax.config import Config, from_dict, to_dict
from mvlad_jax.errors import CheckpointError


def encode_iterator_state(state: Any) -> dict:
  """A grain iterator's get_state() (a dict, or JSON bytes for DataLoader iterators) as a JSON object."""
  if isinstance(state, (bytes, bytearray)):
    return {"kind": "bytes", "value": base64.b64encode(bytes(state)).decode("ascii")}
  json.dumps(state)  # fails loudly on a state that is not JSON-serialisable
  return {"kind": "json", "value": state}


def decode_iterator_state(record: dict) -> Any:
  if record.get("kind") == "bytes":
    return base64.b64decode(record["value"])
  return record.get("value")


class RunCheckpoints:
  """The checkpoints of one workdir."""

  def __init__(self, workdir: str | Path, *, keep: int, async_save: bool = True):
    self.directory = Path(workdir).resolve() / "checkpoints"
    options = ocp.CheckpointManagerOptions(max_to_keep=max(keep, 1), enable_async_checkpointing=async_save,
                                           create=True)
    self.manager = ocp.CheckpointManager(self.directory, options=options)

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def save(self, step: int, state: Any, iterator_state: Any, config: Config) -> None:
    """Starts saving (async): returns once the arrays are copied off the devices."""
    self.manager.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(state),
        data=ocp.args.JsonSave(encode_iterator_state(iterator_state)),
        config=ocp.args.JsonSave(to_dict(config))))

  def restore(self, step: int, abstract_state: Any) -> tuple[Any, Any, Config]:
    """(state in the shardings of ``abstract_state``, iterator state, saved config) of checkpoint ``step``."""
    try:
      restored = self.manager.restore(step, args=ocp.args.Composite(
          state=ocp.args.StandardRestore(abstract_state),
          data=ocp.args.JsonRestore(),
          config=ocp.args.JsonRestore()))
    except (ValueError, KeyError, FileNotFoundError) as e:
      raise CheckpointError(f"{self.directory / str(step)}: cannot restore ({type(e).__name__}: "
                            f"{str(e).splitlines()[0] if str(e) else ''})") from e
    config = from_dict(Config, restored["config"], str(self.directory / str(step) / "config"))
    return restored["state"], decode_iterator_state(restored["data"]), config

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.wait_until_finished()
    self.manager.close()
