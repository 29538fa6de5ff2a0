"""The stage-2 data mix and the epoch count (issue 13 items 3, 4): epochs count over drive keyframes, QA questions
are capped per keyframe by an explicit setting, and `mvlad train` and the demo run one train_from_config, so the
same config gives the same step count."""

import dataclasses

import numpy as np
import pytest

from mvlad_jax.cli import main as mvlad
from mvlad_jax.config import load_config
from mvlad_jax.train import loop
from mvlad_jax.data.synth import ensure_data

WORLD = ("data.synth_scenes=4", "train.stage=2", "train.epochs=3", "train.global_batch_size=4",
         "data.use_images=false", "vision.enabled=false")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
  cache = tmp_path_factory.mktemp("mvlad_cache")
  overrides = (f"data.synth_cache_dir={cache}",) + WORLD
  return overrides, ensure_data(load_config("configs/tiny.py", overrides), quiet=True)


def test_8b_stage2_sets_the_mix_explicitly():
  stage2 = load_config("configs/llada8b.py:stage2")
  assert stage2.train.stage == 2 and stage2.data.use_qa and stage2.data.max_qa_per_keyframe == 1
  assert stage2.train.epochs == 8


def test_epochs_count_over_drive_keyframes(world):
  from mvlad_jax.data.sequences import TASK_DRIVE, TASK_QA
  from mvlad_jax.train.loop import sample_mix, train_source

  _, config = world
  source = train_source(config)
  tasks = source.items[:, 0]
  drive, qa = int((tasks == TASK_DRIVE).sum()), int((tasks == TASK_QA).sum())
  assert qa > 0 and drive > config.train.global_batch_size
  mix = sample_mix(source)
  assert (mix["drive"], mix["nux"], mix["qa"]) == (drive, drive, qa)
  # at most one question per keyframe by default
  keyframes = np.asarray(source.qa_store.column("keyframe_row"))[source.items[tasks == TASK_QA, 1]]
  assert np.bincount(keyframes).max() == 1
  assert loop.total_steps(config, mix["drive"]) == 3 * (drive // 4)
  uncapped = dataclasses.replace(config, data=dataclasses.replace(config.data, max_qa_per_keyframe=0))
  assert sample_mix(train_source(uncapped))["qa"] > qa  # the synthetic world has several questions a keyframe


def test_train_cli_and_demo_count_the_same_run(world, monkeypatch, tmp_path):
  from mvlad_jax import demo
  from mvlad_jax.train.loop import sample_mix, train_source

  overrides, config = world
  seen = []

  def fake_train(cfg, workdir, batches, *, dataset_size=None, **kwargs):
    seen.append(loop.total_steps(cfg, dataset_size))
    return loop.RunResult(0, 0, {})

  monkeypatch.setattr(loop, "train", fake_train)
  assert mvlad(["train", "--config", "configs/tiny.py", "--workdir", str(tmp_path / "a"), "--no-progress",
                *[f"--config.{o}" for o in overrides]]) == 0
  demo._train_run(config, tmp_path / "b", progress=False)
  drive = sample_mix(train_source(config))["drive"]
  assert seen == [3 * (drive // 4)] * 2


def test_dry_run_counts_the_synthetic_world(world, monkeypatch):
  """The dry run on the tiny config with its synthetic world reports the real counts and steps."""
  from mvlad_jax.train import flops
  from mvlad_jax.train.loop import sample_mix, train_source
  from mvlad_jax.train.dry_run import dry_run

  _, config = world
  monkeypatch.setattr(flops, "step_cost", lambda config, compile_step: {"flops": 1e12, "bytes_accessed": 1e9})
  small = load_config("configs/tiny.py", list(world[0]) + [
      "model.num_layers=1", "data.max_instruction_tokens=24", "data.max_reasoning_tokens=8"])
  result = dry_run(small, devices=2)
  mix = sample_mix(train_source(config))
  assert result["sample_mix"] == mix and result["steps_per_epoch"] == mix["drive"] // 4
  assert result["total_steps"] == 3 * (mix["drive"] // 4)
  assert result["estimated_total_hours"] == pytest.approx(result["total_steps"] * result["estimated_step_seconds"]
                                                          / 3600)
