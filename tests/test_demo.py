"""`mvlad demo`: the report writer's pieces against hand-computed values, the constant-velocity entry against a numpy
transcription, a --quick run end to end (every metrics.json entry, every picture the report links), and a failure
that leaves no output folder behind."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mvlad_jax import demo, report
from mvlad_jax.cli import main as mvlad
from mvlad_jax.errors import ConfigError
from mvlad_jax.evaluate.planning import METRIC_KEYS

MVLAD = Path(sys.executable).with_name("mvlad")


def test_read_metrics_log_keeps_complete_records(tmp_path):
  lines = [json.dumps({"step": 5, "loss": 3.5}), json.dumps({"note": "no step"}), json.dumps({"step": 10, "loss": 2.0}),
           '{"step": 15, "lo']  # a torn last line of a killed run
  (tmp_path / "metrics.jsonl").write_text("\n".join(lines))
  assert report.read_metrics_log(tmp_path) == [{"step": 5, "loss": 3.5}, {"step": 10, "loss": 2.0}]
  assert report.read_metrics_log(tmp_path / "missing") == []


def test_improvements_are_relative_error_reductions():
  entries = {"model": {"l2_at_3s": 1.5}, "vision_blind": {"l2_at_3s": 2.0}, "constant_velocity": {"l2_at_3s": 1.2}}
  gains = report.improvements(entries, "l2_at_3s")
  assert gains["vision_blind"] == pytest.approx(0.25)  # 1 - 1.5 / 2.0
  assert gains["constant_velocity"] == pytest.approx(-0.25)  # 1 - 1.5 / 1.2: worse than the baseline
  assert report.improvements({"model": {"l2_at_3s": None}, "vision_blind": {"l2_at_3s": 2.0}},
                             "l2_at_3s") == {"constant_velocity": None, "vision_blind": None}


def test_markdown_lists_every_entry_sample_and_answer():
  entry = {key: 0.5 + i for i, key in enumerate(METRIC_KEYS)} | {"num_scored": 7}
  metrics = {"model": entry, "vision_blind": {**entry, "l2_at_3s": 4.0}, "constant_velocity": {**entry, "l2_at_3s": None},
             "improvement_at_3s": {"vision_blind": 0.375, "constant_velocity": None}, "seconds": {"total": 12.0},
             "world": {"scenes": 5, "seed": 0}}
  samples = [{"token": "tok0", "scene": "synth-0001", "bev": "figures/bev_0.png", "camera": "figures/camera_0.png",
              "l2_at_3s": {"model": 1.25}, "explanation": "slow | down", "reference": {"narration": "n", "reasoning": "r"}}]
  answers = [{"question": "How many cars?", "answer": "2", "reference": "3"}]
  text = report.markdown(metrics, samples, None, answers)
  table = [line for line in text.splitlines() if line.startswith("| MVLAD")][0]
  assert "| 2.500 |" in table and table.endswith("| 7 |")  # l2_at_3s is the third key: 0.5 + 2
  assert "| n/a |" in [line for line in text.splitlines() if line.startswith("| constant velocity")][0]
  assert "+37.5%" in text and "L2 at 3 s vs constant_velocity: n/a" in text
  assert "slow \\| down" in text and "| How many cars? | 2 | 3 |" in text
  assert "![front camera](figures/camera_0.png)" in text and "model 1.25 m" in text


def test_pick_tokens_spreads_over_fully_valid_keyframes():
  truth = {f"t{i:02d}": {"valid": [1] * 6 if i != 3 else [1] * 5 + [0]} for i in range(10)}
  assert report.pick_tokens(truth, 3) == ["t00", "t05", "t09"]  # t03 is not fully valid: 9 candidates
  assert report.pick_tokens(truth, 50) == sorted(set(truth) - {"t03"})
  assert report.pick_tokens({}, 3) == []


def test_settings_and_variant_configs(tmp_path):
  from mvlad_jax.config import load_config
  config = load_config(demo.DEFAULT_CONFIG)
  blind = demo.variant_config(config, "vision_blind", 2, 40, init=str(tmp_path), learning_rate=1e-4)
  assert blind.train.learning_rate == 1e-4
  assert not blind.vision.enabled and not blind.data.use_images and blind.train.stage == 2
  assert blind.train.init_checkpoint == str(tmp_path) and blind.train.steps == 40
  assert blind.train.warmup_steps <= 8
  seen = demo.variant_config(config, "model", 1, 300)
  assert seen.vision.enabled and seen.data.use_images and seen.train.warmup_steps == config.train.warmup_steps
  assert seen.train.learning_rate == config.train.learning_rate


@pytest.fixture(scope="module")
def small_world(tmp_path_factory):
  """A cache folder holding a 2-scene world (1 train, 1 val) prepared for configs/demo.py."""
  from mvlad_jax.config import load_config
  from mvlad_jax.data.synth import ensure_data
  cache = tmp_path_factory.mktemp("demo_cache")
  config = ensure_data(load_config(demo.DEFAULT_CONFIG, [f"data.synth_cache_dir={cache}", "data.synth_scenes=2"]),
                       quiet=True)
  return cache, config


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
  cache, out = tmp_path_factory.mktemp("demo_cache"), tmp_path_factory.mktemp("demo") / "out"
  # A subprocess sees the one CPU device a user's machine shows (the suite's 8 virtual devices compile slower).
  env = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "").replace(
      "--xla_force_host_platform_device_count=8", "")}
  subprocess.run([str(MVLAD), "demo", "--quick", "--no-progress", "--out", str(out),
                  f"--config.data.synth_cache_dir={cache}"], check=True, env=env, timeout=900)
  return cache, out


@pytest.mark.slow  # ~2 CPU minutes: 4 training and 5 decoder compilations
def test_quick_demo_writes_metrics_and_report(quick_run):
  _, out = quick_run
  metrics = json.loads((out / "metrics.json").read_text())
  for name in ("model", "vision_blind", "constant_velocity"):
    assert metrics[name]["num_scored"] == metrics["model"]["num_samples"] > 0
    assert all(np.isfinite(metrics[name][key]) for key in METRIC_KEYS), name
  assert set(metrics["improvement_at_3s"]) == {"vision_blind", "constant_velocity"}
  closed_loop = metrics["closed_loop"]  # the closed-loop section (mvlad_jax/demo.py demo_closed_loop)
  for name in ("model", "vision_blind", "constant_velocity", "expert"):
    assert 0.0 <= closed_loop[name]["driving_score"] <= 100.0 and set(closed_loop[name]["infractions"]), name
  assert (out / "closed_loop" / "closed_loop.json").is_file() and closed_loop["expert"]["route_completion"] == 100.0
  for name in ("model", "vision_blind", "constant_velocity"):  # every entry is what `mvlad score` gives
    rescored = out / f"rescored_{name}.json"
    assert mvlad(["score", "--predictions", str(out / "predictions" / f"{name}.json"),
                  "--ground-truth", str(out / "predictions" / "ground_truth.json"), "--out", str(rescored)]) == 0
    assert json.loads(rescored.read_text()) == pytest.approx(metrics[name]), name
    rescored.unlink()
  text = (out / "report.md").read_text()
  links = re.findall(r"\]\(([^)]+\.png)\)", text)
  assert {"figures/loss_curves.png", "figures/codebook/centroids.png"} <= set(links)
  assert any(link.startswith("figures/camera_") for link in links)
  for link in links:
    assert (out / link).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", link
  for variant in demo.VARIANTS:  # both stages of both variants trained and logged
    for stage in (1, 2):
      assert report.read_metrics_log(out / "runs" / variant / f"stage{stage}"), (variant, stage)
  assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temp folder left beside it
  # The runs' configs point at files that exist after the rename (embeddings, the stage-1 run stage 2 started from).
  stage2 = json.loads((out / "runs" / "model" / "stage2" / "config.json").read_text())
  assert Path(stage2["action"]["embedding_path"]).is_file()
  assert (Path(stage2["train"]["init_checkpoint"]) / "checkpoints").is_dir()


def test_constant_velocity_entry_matches_numpy(small_world):
  from mvlad_jax.data.store import Store
  _, config = small_world
  predicted = demo.constant_velocity_predictions(config, "val")
  store = Store(Path(config.data.prepared_dir) / "val.store")
  past = store.column("past_waypoints")
  for row in (0, len(store) // 2, len(store) - 1):
    step = -np.asarray(past[row, -1], np.float64)  # current position (origin) minus the last past one
    expected = np.stack([k * step for k in range(1, 7)])
    np.testing.assert_allclose(predicted[store.text("sample_token", row)], expected, atol=1e-9)


def test_failure_leaves_no_output(small_world, tmp_path, monkeypatch, capsys):
  cache, _ = small_world

  def broken(*args, **kwargs):
    raise ConfigError("embeddings failed on purpose")

  monkeypatch.setattr(demo, "action_embeddings", broken)
  out = tmp_path / "out"
  code = mvlad(["demo", "--quick", "--no-progress", "--out", str(out), f"--config.data.synth_cache_dir={cache}",
                "--config.data.synth_scenes=2"])
  assert code == 2 and "embeddings failed on purpose" in capsys.readouterr().err
  assert list(tmp_path.iterdir()) == []


def test_bad_step_count_is_one_line_error(capsys):
  assert mvlad(["demo", "--out", "/nonexistent/x", "--stage1-steps", "0"]) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "--stage1-steps" in err
