"""The training loop: resume from the workdir's latest checkpoint, step, log, checkpoint, stop on a bad loss.

Outputs in WORKDIR: checkpoints/<step>/ (orbax, async, keep-N), metrics.jsonl (one JSON object per logged step with
``step``, ``loss``, the per-modality losses, masked action accuracy, learning rate, tokens/s and MFU), tensorboard/
(tensorboardX), config.json (the resolved config). Throughput is measured from a process's second step on (the first
one compiles). A resumed run first drops the metrics.jsonl lines past the restored step, so the file
reads as if the run had never stopped. Losses are checked every step; a NaN or inf stops the run before anything of
that step is saved, leaving the last good checkpoint as the latest.

Faults (docs/reliability.md): one live run per workdir (WORKDIR/.lock); a damaged newest checkpoint is set aside and
the newest intact one resumed (train.checkpoint); SIGTERM saves a checkpoint at the next step boundary (the same step
on every process, train.distributed.PreemptionWatch) and returns with ``preempted`` set.

One training run of a config (``train_from_config``): the prepared data it reads (``train_source``, the same
selection the dry run counts with ``sample_mix``) and the loop. `mvlad train` (train/cli.py), its dry run
(train/dry_run.py) and the demo all go through it, so a config means one run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Protocol

import jax
import numpy as np
from tqdm import tqdm

from mvlad_jax import config_checks
from mvlad_jax.config import Config, read_config_json, save_config
from mvlad_jax.data.pipeline import (builder_from_config, iterator_state, make_dataset, restore_iterator,
                                     source_from_config)
from mvlad_jax.errors import CheckpointError, ConfigError, MvladError
from mvlad_jax.fileio import atomic_write_text, remove_stray_temporaries
from mvlad_jax.models.mvlad import MVLAD, num_vision_tokens
from mvlad_jax.sharding import make_mesh
from mvlad_jax.train import flops
from mvlad_jax.train.checkpoint import RunCheckpoints, WorkdirLock
from mvlad_jax.train.distributed import PreemptionWatch
from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
from mvlad_jax.train.state import (abstract_train_state, action_row_arrays, count_parameters, init_from,
                                   init_train_state, overlay_action_embeddings)
from mvlad_jax.train.step import global_batch, make_train_step, soft_target_note


class TrainingDiverged(MvladError):
  """The loss became NaN or inf."""


class BatchIterator(Protocol):
  """What the loop needs from the data pipeline: local batches and a checkpointable position."""

  def __next__(self) -> dict[str, np.ndarray]: ...
  def get_state(self) -> Any: ...
  def set_state(self, state: Any) -> None: ...


@dataclasses.dataclass
class RunResult:
  start_step: int
  final_step: int
  last_metrics: dict[str, float]
  preempted: bool = False  # stopped by SIGTERM after saving final_step


def total_steps(config: Config, drive_keyframes: int | None) -> int:
  """train.steps, or train.epochs * (drive_keyframes // global_batch_size) when epochs > 0.

  An epoch counts over the drive keyframes the stage trains on (in stage 2, those with Nu-X text), not over every
  sample: the stage-2 QA questions (data.max_qa_per_keyframe) share those steps' batches rather than lengthening
  the epoch, so an 8-epoch stage 2 takes as many steps as an 8-epoch stage 1 (the paper: ~9 h each)."""
  if config.train.epochs <= 0:
    return config.train.steps
  if not drive_keyframes:
    raise ConfigError("train.epochs > 0 needs the number of drive keyframes, which the data pipeline did not report")
  per_epoch = drive_keyframes // config.train.global_batch_size
  if per_epoch == 0:
    raise ConfigError(f"train.global_batch_size {config.train.global_batch_size} exceeds the dataset "
                      f"({drive_keyframes} drive keyframes)")
  return config.train.epochs * per_epoch


def _truncate_metrics(path: Path, last_step: int) -> None:
  """Keeps the complete metrics.jsonl lines with step <= last_step (a killed run may leave later or partial ones)."""
  def kept(line: str) -> bool:
    try:
      record = json.loads(line)
    except json.JSONDecodeError:
      return False
    return isinstance(record, dict) and record.get("step", math.inf) <= last_step

  if path.exists():
    atomic_write_text(path, "".join(line + "\n" for line in path.read_text().splitlines() if kept(line)))


class MetricsLog:
  """metrics.jsonl + TensorBoard, written by process 0 only."""

  def __init__(self, workdir: Path, tensorboard: bool):
    self.enabled = jax.process_index() == 0
    self.path = workdir / "metrics.jsonl"
    self.writer = None
    if self.enabled and tensorboard:
      from tensorboardX import SummaryWriter
      self.writer = SummaryWriter(str(workdir / "tensorboard"))

  def write(self, record: dict[str, float]) -> None:
    if not self.enabled:
      return
    with open(self.path, "a") as f:  # closing flushes the line
      f.write(json.dumps(record) + "\n")
    if self.writer is not None:
      for key, value in record.items():
        if key != "step":
          self.writer.add_scalar(f"train/{key}", value, record["step"])

  def close(self) -> None:
    if self.writer is not None:
      self.writer.close()


def train(config: Config, workdir: str | Path, batches: BatchIterator, *, dataset_size: int | None = None,
          progress: bool = True) -> RunResult:
  """Trains ``config`` in ``workdir`` on ``batches`` (local rows of each global batch), resuming if possible.
  ``dataset_size`` is the number of drive keyframes (what train.epochs counts, see total_steps)."""
  workdir = Path(workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  with WorkdirLock(workdir) if jax.process_index() == 0 else contextlib.nullcontext() as lock:
    if lock is not None:  # what a killed run's atomic writes left (metrics.jsonl, checkpoint size records)
      remove_stray_temporaries(workdir)
      remove_stray_temporaries(workdir / "checkpoints", recursive=True)
    return _train(config, workdir, batches, dataset_size, progress)


def config_change(workdir: Path, config: Config) -> str:
  """What a failed resume's error adds when this config is not the one the workdir was trained with."""
  saved = workdir / "config.json"
  try:
    changed = config_checks.differences(read_config_json(saved), config)
  except (OSError, ValueError, ConfigError):
    return ""
  return (f"; this config differs from the one that trained the workdir ({saved}) in {changed}: resume with that "
          "config, or train in a new workdir") if changed else ""


def _sync(name: str) -> None:
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils
    multihost_utils.sync_global_devices(name)


def _train(config: Config, workdir: Path, batches: BatchIterator, dataset_size: int | None,
           progress: bool) -> RunResult:
  steps = total_steps(config, dataset_size)
  mesh = make_mesh(config.mesh)
  rules = config.mesh.logical_axis_rules
  tx = make_optimizer(config.train, steps)
  trainable = trainable_filter(config)
  factory = lambda rngs: MVLAD(config, rngs=rngs)  # noqa: E731
  primary = jax.process_index() == 0
  checkpoints = RunCheckpoints(workdir, keep=config.train.keep_checkpoints, primary=primary, cleanup=True)
  metrics_path = workdir / "metrics.jsonl"
  restored = None
  if checkpoints.latest_step() is not None:
    graphdef, abstract, shardings = abstract_train_state(factory, trainable, tx, mesh, rules)
    say = (lambda line: print(line, file=sys.stderr, flush=True)) if primary else (lambda line: None)
    try:
      restored = checkpoints.restore_latest(abstract, warn=say, sync=_sync)
    except CheckpointError as e:  # often not damage: a config that shapes the train state differently
      raise CheckpointError(f"{e}{config_change(workdir, config)}") from e
  latest = restored[0] if restored is not None else None
  if latest is None:
    graphdef, state, shardings = init_train_state(factory, trainable, tx, mesh, rules, config.train.seed)
    fresh_rows = action_row_arrays(state)
    if config.train.init_checkpoint:
      _, abstract, _ = abstract_train_state(factory, trainable, tx, mesh, rules)
      state = init_from(config.train.init_checkpoint, state, abstract, tx, mesh)
    state = overlay_action_embeddings(config, state, fresh_rows)  # E.npz after the weights it is scaled to
    if config.train.vision_warmup_steps:  # the tower's warm-up (beyond the paper), before step 1
      from mvlad_jax.train.vision_warmup import warm_up_vision
      state = warm_up_vision(config, state, progress=progress and primary)
    start = 0
    if primary:
      atomic_write_text(metrics_path, "")
  else:
    _, state, iterator_state, _ = restored
    batches.set_state(iterator_state)
    start = latest
    if primary:
      _truncate_metrics(metrics_path, latest)
      print(f"mvlad train: resuming {workdir} from step {latest}")
  if primary:
    save_config(config, workdir / "config.json")
  step_fn = make_train_step(config, graphdef, trainable, tx, mesh, shardings, steps)
  n_trainable, n_frozen = count_parameters(state)
  log = MetricsLog(workdir, config.train.tensorboard)
  peak = flops.device_peak_flops() or flops.measure_matmul_peak(seconds=0.2)
  result = RunResult(start, start, {})
  bar = tqdm(total=steps, initial=start, desc=f"train {config.name}", disable=not (progress and primary), unit="step",
             dynamic_ncols=True)
  if progress and primary:
    bar.write(f"mvlad train: {n_trainable:,} trainable / {n_frozen:,} frozen parameters, {steps} steps, "
              f"mesh {dict(mesh.shape)}")
    if (note := soft_target_note(config)) is not None:
      bar.write(note)
  last_saved = latest
  preemption = PreemptionWatch()
  tick, token_region_length = time.perf_counter(), None
  try:
    for step in range(start, steps):
      local = next(batches)
      if token_region_length is None:
        token_region_length = int(local["token_ids"].shape[1])
      state, metrics = step_fn(state, global_batch(config, mesh, local))
      values = {k: float(v) for k, v in jax.device_get(metrics).items()}
      done = step + 1
      if not math.isfinite(values["loss"]):
        raise TrainingDiverged(
            f"loss is {values['loss']} at step {done}; stopped without saving it. The last good checkpoint is "
            + (f"step {last_saved} in {checkpoints.directory}" if last_saved is not None else "none (none saved yet)"))
      now = time.perf_counter()
      seconds, tick = now - tick, now
      if step > start:  # the first step of a process includes compilation: no throughput figure for it
        tokens = config.train.global_batch_size * (num_vision_tokens(config) + token_region_length)
        values["tokens_per_second"] = tokens / seconds
        values["mfu"] = flops.step_flops(config, token_region_length) / seconds / (peak * mesh.devices.size)
        bar.set_postfix(loss=f"{values['loss']:.4f}", tok_s=f"{values['tokens_per_second']:.0f}",
                        mfu=f"{100 * values['mfu']:.1f}%")
      bar.update(1)
      if done % config.train.log_every == 0 or done == steps:
        log.write({"step": done, **values})
      if done % config.train.checkpoint_every == 0 or done == steps:
        checkpoints.save(done, state, batches.get_state(), config)
        last_saved = done
      result = RunResult(start, done, values)
      if done < steps and preemption.reached(done):
        if last_saved != done:
          checkpoints.save(done, state, batches.get_state(), config)
          last_saved = done
        checkpoints.wait()
        result = RunResult(start, done, values, preempted=True)
        break
  finally:
    preemption.close()
    bar.close()
    log.close()
    checkpoints.close()
  return result


class PipelineBatches:
  """The grain iterator of mvlad_jax.data.pipeline behind the loop's get_state/set_state protocol."""

  def __init__(self, dataset):
    self.iterator = iter(dataset)

  def __next__(self) -> dict[str, Any]:
    return next(self.iterator)

  def get_state(self) -> bytes:
    return iterator_state(self.iterator)

  def set_state(self, state: bytes) -> None:
    restore_iterator(self.iterator, state)


def train_source(config: Config):
  """The PreparedSource a training run of ``config`` reads (pipeline.source_from_config, as make_dataset builds it), so
  the counts here are the run's (stage, full futures, the stage-2 QA mix, the hard-keyframe repeats)."""
  return source_from_config(config, config.data.train_split, train=True)


def sample_mix(source) -> dict[str, Any]:
  """Samples by kind: drive keyframes (in stage 2 each carries its Nu-X explanation as reasoning targets), QA
  questions, their share, and what was excluded (and why)."""
  from mvlad_jax.data.sequences import TASK_DRIVE, TASK_QA

  tasks = source.items[:, 0]
  repeats = source.hard_repeats  # data.oversample_hard's extra drive samples: not more keyframes
  drive, qa = int((tasks == TASK_DRIVE).sum()) - repeats, int((tasks == TASK_QA).sum())
  return {"drive": drive, "nux": drive if source.stage == 2 else 0, "qa": qa,
          "qa_fraction": round(qa / max(drive + repeats + qa, 1), 4), "max_qa_per_keyframe": source.max_qa_per_keyframe,
          "hard_repeats": repeats, "excluded": {k: int(v) for k, v in sorted(source.excluded.items())}}


def train_from_config(config: Config, workdir: str | Path, *, progress: bool = True):
  """One training run of ``config`` in ``workdir`` (resuming when it has checkpoints): `mvlad train` and the demo
  both run this, so a config means one run. Epochs count over the drive keyframes (mvlad_jax.train.loop.total_steps).
  ``config`` must point at usable data (setup_data.ensure_data). Returns the loop's RunResult."""
  source = train_source(config)
  dataset = make_dataset(config, config.data.train_split, builder_from_config(config), train=True)
  return train(config, workdir, PipelineBatches(dataset), dataset_size=sample_mix(source)["drive"],
               progress=progress)
