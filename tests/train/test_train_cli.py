"""`mvlad train` end to end on the synthetic world: the data is synthesised when missing, stage-1 batches hold no
reasoning, the loss falls well below its start, metrics.jsonl and TensorBoard are written, a rerun resumes."""

import json

import numpy as np
import pytest

from mvlad_jax.cli import main as mvlad
from mvlad_jax.config import load_config
from mvlad_jax.data.synth import ensure_data

WORLD = ("--config.data.synth_scenes=4",)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
  return tmp_path_factory.mktemp("mvlad_cache")


def _overrides(cache_dir, *more):
  return [f"--config.data.synth_cache_dir={cache_dir}", *WORLD, *more]


def test_stage_batches_from_the_synthetic_world(cache_dir, capsys):
  from mvlad_jax.data.pipeline import builder_from_config, make_dataset
  overrides = [o.removeprefix("--config.") for o in _overrides(cache_dir)]
  config = ensure_data(load_config("configs/tiny.py", overrides))
  assert "synthesising" in capsys.readouterr().out
  I, Na, R = config.data.max_instruction_tokens, config.action.num_waypoints, config.data.max_reasoning_tokens
  for stage, length in ((1, I + Na), (2, I + Na + R)):
    staged = load_config("configs/tiny.py", overrides + [f"train.stage={stage}", "data.use_images=false"])
    staged = ensure_data(staged, quiet=True)
    batch = next(iter(make_dataset(staged, "train", builder_from_config(staged), train=True)))
    assert batch["token_ids"].shape == (config.train.global_batch_size, length)
    assert batch["action_mask"][:, I:I + Na].all() and batch["action_mask"].sum() == Na * len(batch["token_ids"])
    # The condition (real instruction tokens) is never a target.
    assert not (batch["condition_mask"] & (batch["action_mask"] | batch["reasoning_mask"])).any()
    if stage == 1:
      assert not batch["reasoning_mask"].any()
    else:
      assert batch["reasoning_mask"][:, I + Na:].all()
  assert "synthesising" not in capsys.readouterr().out  # cached


@pytest.mark.slow
def test_tiny_loss_falls_on_the_synthetic_world(cache_dir, tmp_path, capsys):
  workdir = tmp_path / "run"
  args = ["train", "--config", "configs/tiny.py", "--workdir", str(workdir), "--no-progress",
          *_overrides(cache_dir, "--config.vision.enabled=false", "--config.data.use_images=false",
                      "--config.train.steps=160", "--config.train.checkpoint_every=80",
                      "--config.train.log_every=1")]
  assert mvlad(args) == 0
  records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
  assert [r["step"] for r in records] == list(range(1, 161))
  # The per-batch loss is CE / p_mask: heavy-tailed over t, so compare means over windows of steps.
  losses = np.array([r["loss"] for r in records])
  first, last = losses[:10].mean(), losses[-30:].mean()
  assert last < 0.7 * first, (first, last)
  accuracy = np.array([r["action_accuracy"] for r in records])
  assert accuracy[-30:].mean() > accuracy[:10].mean() + 0.1
  assert list((workdir / "tensorboard").glob("events.out.tfevents.*"))
  saved = json.loads((workdir / "config.json").read_text())
  assert saved["data"]["prepared_dir"].startswith(str(cache_dir))  # the resolved data paths, for evaluation
  # Rerunning the finished run resumes at its last checkpoint and has nothing left to do.
  capsys.readouterr()
  assert mvlad(args) == 0
  assert "resuming" in capsys.readouterr().out
  assert len((workdir / "metrics.jsonl").read_text().splitlines()) == 160


def test_missing_data_without_synth_is_one_line_error(tmp_path, capsys):
  code = mvlad(["train", "--config", "configs/tiny.py", "--workdir", str(tmp_path), "--no-progress",
                "--config.data.synth_if_missing=false", f"--config.data.prepared_dir={tmp_path / 'none'}"])
  err = capsys.readouterr().err.strip()
  assert code == 2 and len(err.splitlines()) == 1 and "prepared data not found" in err
