"""One training run of a config: the prepared data it reads (the same selection the dry run counts) and the loop.

`mvlad train` (train/cli.py), its dry run (train/dry_run.py) and the demo all go through here, so a config means one
run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mvlad_jax.config import Config


class PipelineBatches:
  """The grain iterator of mvlad_jax.data.pipeline behind the loop's get_state/set_state protocol."""

  def __init__(self, dataset):
    from mvlad_jax.data import pipeline
    self._pipeline = pipeline
    self.iterator = iter(dataset)

  def __next__(self) -> dict[str, Any]:
    return next(self.iterator)

  def get_state(self) -> bytes:
    return self._pipeline.iterator_state(self.iterator)

  def set_state(self, state: bytes) -> None:
    self._pipeline.restore_iterator(self.iterator, state)


def train_source(config: Config):
  """The PreparedSource a training run of ``config`` reads: the same selection as make_dataset(train=True), so the
  counts here are the run's (stage, full futures, the stage-2 QA mix of data.max_qa_per_keyframe)."""
  from mvlad_jax.data.pipeline import PreparedSource

  data = config.data
  return PreparedSource(data.prepared_dir, data.train_split, stage=config.train.stage,
                        require_full_future=data.require_full_future, use_qa=data.use_qa,
                        max_qa_per_keyframe=data.max_qa_per_keyframe)


def sample_mix(source) -> dict[str, Any]:
  """Samples by kind: drive keyframes (in stage 2 each carries its Nu-X explanation as reasoning targets), QA
  questions, their share, and what was excluded (and why)."""
  from mvlad_jax.data.sequences import TASK_DRIVE, TASK_QA

  tasks = source.items[:, 0]
  drive, qa = int((tasks == TASK_DRIVE).sum()), int((tasks == TASK_QA).sum())
  return {"drive": drive, "nux": drive if source.stage == 2 else 0, "qa": qa,
          "qa_fraction": round(qa / max(drive + qa, 1), 4), "max_qa_per_keyframe": source.max_qa_per_keyframe,
          "excluded": {k: int(v) for k, v in sorted(source.excluded.items())}}


def train_from_config(config: Config, workdir: str | Path, *, progress: bool = True):
  """One training run of ``config`` in ``workdir`` (resuming when it has checkpoints): `mvlad train` and the demo
  both run this, so a config means one run. Epochs count over the drive keyframes (mvlad_jax.train.loop.total_steps).
  ``config`` must point at usable data (setup_data.ensure_data). Returns the loop's RunResult."""
  from mvlad_jax.data.pipeline import builder_from_config, make_dataset
  from mvlad_jax.train.loop import train

  source = train_source(config)
  dataset = make_dataset(config, config.data.train_split, builder_from_config(config), train=True)
  return train(config, workdir, PipelineBatches(dataset), dataset_size=sample_mix(source)["drive"],
               progress=progress)
