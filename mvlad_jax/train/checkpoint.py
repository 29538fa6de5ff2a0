"""Checkpoints of a run: train state + data-iterator state + config, with orbax (async, keep-N, resume-latest).

Layout: WORKDIR/checkpoints/<step>/{state,data,config}. ``state`` is the TrainState (pure arrays) restored into the
shardings of the current mesh; ``data`` is the grain iterator's state (JSON, or bytes kept as base64) so a resumed run
reads exactly the batches the interrupted one would have read; ``config`` is the run's config as JSON.

Damage: once a save has finished, <step>/mvlad_files.json records the size of every file in it (written before the
next save starts, and at close). ``restore_latest`` checks the newest checkpoint against it (a missing or truncated
file, an empty folder) and tries to restore it; a damaged one is moved to WORKDIR/damaged_checkpoints/ with a warning
naming what was wrong, and the next older one is tried. Orbax's temporary folders of a killed save are removed when
the manager opens. ``WorkdirLock``: one live run per workdir (an flock, released by the kernel when a run dies).
"""

from __future__ import annotations

import base64
import contextlib
import errno
import fcntl
import json
import os
import re
import socket
import time
from pathlib import Path
from typing import Any, Callable

import orbax.checkpoint as ocp

from mvlad_jax.config import Config, from_dict, to_dict
from mvlad_jax.errors import CheckpointError
from mvlad_jax.fileio import atomic_write_json

FILES_RECORD = "mvlad_files.json"
DAMAGED_DIR = "damaged_checkpoints"


class RunCheckpoints:
  """The checkpoints of one workdir."""

  def __init__(self, workdir: str | Path, *, keep: int, async_save: bool = True, primary: bool = True,
               cleanup: bool = False):
    """``cleanup``: remove the temporary folders of a killed save (only the run that holds the WorkdirLock may)."""
    self.directory = Path(workdir).resolve() / "checkpoints"
    options = ocp.CheckpointManagerOptions(max_to_keep=max(keep, 1), enable_async_checkpointing=async_save,
                                           create=True, cleanup_tmp_directories=cleanup)
    self.manager = ocp.CheckpointManager(self.directory, options=options)
    self.primary = primary  # the process that writes the file records (process 0)
    self._unsealed: int | None = None

  def latest_step(self) -> int | None:
    return self.manager.latest_step()

  def wait(self) -> None:
    """Waits for the save in flight, then records its files' sizes."""
    step, self._unsealed = self._unsealed, None
    try:
      self.manager.wait_until_finished()
    except Exception as e:  # the background write failed (a full disk, a lost mount): say so in one line
      raise self._failed(step, e) from None
    folder = self.directory / str(step) if step is not None else None
    if self.primary and folder is not None and folder.is_dir():
      sizes = {str(p.relative_to(folder)): p.stat().st_size for p in sorted(folder.rglob("*")) if p.is_file()}
      atomic_write_json(folder / FILES_RECORD, {"step": step, "files": sizes})

  def check(self, step: int) -> str | None:
    """What is wrong with checkpoint ``step`` on disk (None: nothing found; a restore may still fail)."""
    folder = self.directory / str(step)
    if not folder.is_dir():
      return "folder missing"
    if not any(folder.iterdir()):
      return "empty folder"
    record_path = folder / FILES_RECORD
    if not record_path.is_file():
      return None  # killed between the end of the save and the record: the restore decides
    try:
      sizes = json.loads(record_path.read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError) as e:
      return f"unreadable {FILES_RECORD} ({type(e).__name__})"
    for name, size in sizes.items():
      path = folder / name
      if not path.is_file():
        return f"missing file {name}"
      if path.stat().st_size != size:
        return f"truncated file {name} ({path.stat().st_size} of {size} bytes)"
    return None

  def restore_latest(self, abstract_state: Any, warn: Callable[[str], None] = print,
                     sync: Callable[[str], None] = lambda name: None) -> tuple[int, Any, Any, Config] | None:
    """(step, state, iterator state, config) of the newest intact checkpoint, or None when there is none at all.

    Damaged newer ones are moved to WORKDIR/damaged_checkpoints/ (by the primary process, after ``sync``) with a
    warning; none intact is a CheckpointError."""
    steps = sorted(self.manager.all_steps(), reverse=True)
    damaged: list[tuple[int, str]] = []
    found = None
    for step in steps:
      problem = self.check(step)
      if problem is None:
        try:
          found = (step, *self.restore(step, abstract_state))
        except Exception as e:  # orbax / tensorstore raise many kinds; each means this step cannot be used
          cause = getattr(e, "__cause__", None) or e
          problem = f"cannot restore: {type(cause).__name__}: {(str(cause).splitlines() or [''])[0][:200]}"
      if found is not None:
        break
      damaged.append((step, problem))
      warn(f"mvlad train: warning: checkpoint {self.directory / str(step)} is damaged ({problem}); "
           f"{'trying an older one' if step != steps[-1] else 'no older one'}")
    if damaged and found is None:
      raise CheckpointError(f"{self.directory}: no intact checkpoint ({len(damaged)} damaged; newest, step "
                            f"{damaged[0][0]}: {damaged[0][1]})")
    if damaged:
      sync("mvlad_fallback_restored")
      if self.primary:
        aside = self.directory.parent / DAMAGED_DIR
        aside.mkdir(exist_ok=True)
        for step, _ in damaged:
          target = aside / f"{step}-{time.strftime('%Y%m%dT%H%M%S')}"
          os.replace(self.directory / str(step), target)
          warn(f"mvlad train: moved the damaged checkpoint {step} to {target}; resuming from step {found[0]}")
      sync("mvlad_fallback_moved")
      self.manager.reload()
    return found

  def save(self, step: int, state: Any, iterator_state: Any, config: Config) -> None:
    """Starts saving (async): returns once the arrays are copied off the devices."""
    self.wait()  # orbax would wait for the previous save here anyway
    self._unsealed = step
    try:
      # The data iterator's get_state() (a dict, or JSON bytes for DataLoader iterators) as a JSON object.
      if isinstance(iterator_state, (bytes, bytearray)):
        data = {"kind": "bytes", "value": base64.b64encode(bytes(iterator_state)).decode("ascii")}
      else:
        json.dumps(iterator_state)  # fails loudly on a state that is not JSON-serialisable
        data = {"kind": "json", "value": iterator_state}
      self.manager.save(step, args=ocp.args.Composite(
          state=ocp.args.StandardSave(state),
          data=ocp.args.JsonSave(data),
          config=ocp.args.JsonSave(to_dict(config))))
    except Exception as e:
      self._unsealed = None
      raise self._failed(step, e) from None

  def _failed(self, step: int | None, error: Exception) -> Exception:
    cause = error
    while cause.__cause__ is not None or cause.__context__ is not None:  # the OSError under orbax's wrappers
      cause = cause.__cause__ or cause.__context__
    # Orbax/tensorstore report a full disk (or RLIMIT_FSIZE) as ValueError text: the OSError it is.
    text = str(cause)
    code = re.search(r"os_error_code='?(\d+)", text)
    number = int(code.group(1)) if code else (errno.ENOSPC if "No space left" in text else
                                              errno.EFBIG if "File too large" in text else None)
    if number in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT):
      return OSError(number, os.strerror(number), str(self.directory / str(step)))
    first = (str(cause).splitlines() or [""])[0][:200]
    return CheckpointError(f"{self.directory}: saving checkpoint {step} failed ({type(cause).__name__}: {first}); "
                           "the earlier checkpoints are intact")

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
    data = restored["data"]
    iterator_state = base64.b64decode(data["value"]) if data.get("kind") == "bytes" else data.get("value")
    return restored["state"], iterator_state, config

  def close(self) -> None:
    try:
      self.wait()
    finally:
      self.manager.close()


def restore_step(workdir: str | Path, step: int | None, abstract_state: Any) -> tuple[int | None, Any]:
  """(step, state in the shardings of ``abstract_state``) of checkpoint ``step`` (None: the newest) of a run's
  WORKDIR/checkpoints, opened for this one read; (None, None) when it holds no checkpoint."""
  checkpoints = RunCheckpoints(workdir, keep=1, async_save=False)
  try:
    step = checkpoints.latest_step() if step is None else step
    return (None, None) if step is None else (step, checkpoints.restore(step, abstract_state)[0])
  finally:
    checkpoints.close()


class WorkdirLock:
  """One live `mvlad train` per workdir: an exclusive flock on WORKDIR/.lock, which dies with its process."""

  def __init__(self, workdir: str | Path):
    self.path = Path(workdir) / ".lock"
    self._file = None

  def acquire(self) -> "WorkdirLock":
    self.path.parent.mkdir(parents=True, exist_ok=True)
    handle = open(self.path, "a+")
    try:
      fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
      handle.seek(0)
      holder = handle.read().strip() or "another process"
      handle.close()
      raise CheckpointError(f"{self.path.parent} is in use by a live run ({holder}); one run per workdir") from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
    handle.flush()
    self._file = handle
    return self

  def release(self) -> None:
    if self._file is not None:
      with contextlib.suppress(OSError):
        self._file.seek(0)
        self._file.truncate()
      fcntl.flock(self._file, fcntl.LOCK_UN)
      self._file.close()
      self._file = None

  def __enter__(self) -> "WorkdirLock":
    return self.acquire()

  def __exit__(self, *exc) -> None:
    self.release()
