"""`mvlad evaluate` and `mvlad plan` end to end: a synthetic nuScenes-format world, prepared by `prepare`, a random
tiny stage-2 MVLAD checkpoint, the tiny tokenizer and a grid codebook."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from flax import nnx
from PIL import Image

from mvlad_jax import cli
from mvlad_jax.actions.codebook import Codebook, save_codebook
from mvlad_jax.checkpoint import save_checkpoint
from mvlad_jax.config import load_config
from mvlad_jax.data.prepare import prepare
from mvlad_jax.data.store import Store
from mvlad_jax.data.synth import synthesize
from mvlad_jax.models.mvlad import MVLAD

CONFIG = f"{Path(__file__).resolve().parents[2] / 'configs' / 'tiny.py'}:stage2"


@pytest.fixture(scope="module")
def setup(tmp_path_factory, tiny_tokenizer_dir):
  tmp = tmp_path_factory.mktemp("evaluate")
  root = synthesize(tmp / "world", 2, seed=0, num_keyframes=10, val_fraction=0.5, image_scale=0.05)
  # Six of the world's questions keep the QA part (and the test) small.
  (tmp / "qa").mkdir()
  questions = json.loads((root / "NuScenes_val_questions.json").read_text())
  (tmp / "qa" / "NuScenes_val_questions.json").write_text(json.dumps({"questions": questions["questions"][:6]}))
  prepare(root, "v1.0-synth", "val", tmp / "prepared", nux_dir=root, qa_dir=tmp / "qa")
  grid_x, grid_y = np.meshgrid(np.linspace(0.0, 30.0, 8), np.linspace(-6.0, 6.0, 8), indexing="ij")
  save_codebook(Codebook(np.stack([grid_x.ravel(), grid_y.ravel()], -1)), tmp / "CODEBOOK.npz")
  overrides = [f"data.prepared_dir={tmp / 'prepared'}", f"data.tokenizer_dir={tiny_tokenizer_dir}",
               f"action.codebook_path={tmp / 'CODEBOOK.npz'}", "decode.batch_size=8", "data.eval_split=val"]
  config = load_config(CONFIG, overrides)
  save_checkpoint(tmp / "ckpt", config, MVLAD(config, rngs=nnx.Rngs(0)), kind="mvlad")
  return tmp, ["--config", str(CONFIG), "--checkpoint", str(tmp / "ckpt")] + [f"--config.{o}" for o in overrides]


def test_evaluate_writes_every_metric_and_rescoring_agrees(setup, capsys):
  tmp, common = setup
  out = tmp / "run" / "metrics.json"
  assert cli.main(["evaluate", *common, "--split", "val", "--out", str(out)]) == 0
  metrics = json.loads(out.read_text())
  store = Store(tmp / "prepared" / "val.store")
  full_future = store.column("future_valid").min(1) > 0
  assert metrics["num_samples"] == int(full_future.sum()) > 0 and metrics["failure_rate"] == 0.0
  # L2 from the written predictions against the store's GT, by numpy.
  predictions = json.loads((tmp / "run" / "metrics.predictions.json").read_text())
  assert len(predictions) == len(store)
  tokens = [store.text("sample_token", i) for i in range(len(store))]
  errors = np.stack([np.linalg.norm(np.asarray(predictions[t]) - store.column("future_waypoints")[i], axis=-1)
                     for i, t in enumerate(tokens) if full_future[i]])
  assert metrics["l2_cumulative_3s"] == pytest.approx(errors.mean(), rel=1e-5)
  assert metrics["l2_at_2s"] == pytest.approx(errors[:, 3].mean(), rel=1e-5)
  # Every trajectory is a sequence of codebook centroids (a valid plan by construction).
  centroids = np.stack(np.meshgrid(np.linspace(0, 30, 8), np.linspace(-6, 6, 8), indexing="ij"), -1).reshape(-1, 2)
  points = np.asarray(list(predictions.values())).reshape(-1, 2)
  assert np.min(np.linalg.norm(points[:, None] - centroids[None], axis=-1), axis=1).max() < 1e-5
  for key in ("collision_cumulative_3s", "narration_bleu_4", "reasoning_cider", "explanation_cider",
              "qa_accuracy_all", "qa_accuracy_h0", "time_to_trajectory_median_s", "time_to_full_output_p90_s",
              "samples_per_second"):
    assert metrics[key] is not None, key
  assert metrics["qa_num_all"] == len(Store(tmp / "prepared" / "val.qa.store")) == 6
  assert 0 < metrics["mean_steps_to_trajectory"] < metrics["mean_total_steps"]
  explanations = json.loads((tmp / "run" / "metrics.explanations.json").read_text())
  assert set(explanations) == set(tokens)
  rescored = tmp / "run" / "rescored.json"
  assert cli.main(["score", "--predictions", str(tmp / "run" / "metrics.predictions.json"), "--ground-truth",
                   str(tmp / "run" / "metrics.ground_truth.json"), "--out", str(rescored)]) == 0
  assert json.loads(rescored.read_text())["l2_cumulative_avg"] == pytest.approx(metrics["l2_cumulative_avg"])


def test_plan_prints_and_saves_pictures(setup, capsys):
  tmp, common = setup
  token = Store(tmp / "prepared" / "val.store").text("sample_token", 0)
  assert cli.main(["plan", *common, "--sample-token", token, "--out", str(tmp / "plan")]) == 0
  printed = capsys.readouterr().out
  assert "t=3.0s" in printed and "explanation:" in printed and "time to trajectory" in printed
  record = json.loads((tmp / "plan" / "plan.json").read_text())
  assert np.asarray(record["trajectory"]).shape == (6, 2) and record["sample_token"] == token
  assert record["plan_only_action_codes"] == record["action_codes"]  # action priority: same plan, sooner
  assert record["steps_to_trajectory"] < record["total_steps"]
  for name in ("front_camera.png", "bev.png"):
    with Image.open(tmp / "plan" / name) as picture:
      assert picture.size[0] > 0
  assert cli.main(["plan", *common, "--sample-token", "no-such-token", "--out", str(tmp / "plan2")]) == 2
  assert "no keyframe with sample_token no-such-token" in capsys.readouterr().err


def test_evaluate_reports_a_missing_checkpoint_in_one_line(setup, capsys):
  tmp, common = setup
  args = [a if a != str(tmp / "ckpt") else str(tmp / "nope") for a in common]
  assert cli.main(["evaluate", *args, "--out", str(tmp / "m.json")]) == 2
  error = capsys.readouterr().err.strip()
  assert error == f"mvlad evaluate: error: checkpoint not found: {tmp / 'nope'}"
  assert not (tmp / "m.json").exists()


@pytest.mark.multiprocess
@pytest.mark.slow
def test_two_processes_on_loopback_equal_one(setup, tmp_path):
  """`mvlad evaluate` in two processes (4 CPU devices each) on 127.0.0.1 decodes the same plans and metrics as one
  process with 8 devices; only process 0 writes."""
  import os
  import socket
  import subprocess
  import sys

  _, common = setup
  args = ["evaluate", *common, "--split", "val", "--no-latency", "--no-captions"]
  assert cli.main([*args, "--out", str(tmp_path / "one" / "metrics.json")]) == 0
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    address = f"127.0.0.1:{s.getsockname()[1]}"
  env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
  out = tmp_path / "two" / "metrics.json"
  procs = [subprocess.Popen([sys.executable, "-m", "mvlad_jax.cli", *args, "--out", str(out), "--coordinator-address",
                             address, "--num-processes", "2", "--process-id", str(i)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env) for i in range(2)]
  results = [p.communicate(timeout=600) for p in procs]
  for p, (_, err) in zip(procs, results):
    assert p.returncode == 0, err[-3000:]
  assert "l2_at_1s" in results[0][0] and "l2_at_1s" not in results[1][0]  # process 1 writes and prints nothing
  one, two = (json.loads(p.read_text()) for p in (tmp_path / "one" / "metrics.json", out))
  assert (two["num_processes"], two["num_devices"], one["num_processes"]) == (2, 8, 1)
  for key in ("num_samples", "qa_num_all", "failure_rate"):
    assert two[key] == one[key], key
  for key in ("l2_at_1s", "l2_at_3s", "l2_cumulative_avg", "collision_cumulative_3s", "qa_accuracy_all",
              "mean_steps_to_trajectory", "mean_total_steps"):
    assert two[key] == pytest.approx(one[key], rel=1e-5, abs=1e-7), key
  plans = [json.loads(p.with_name("metrics.predictions.json").read_text()) for p in (tmp_path / "one" / "metrics.json",
                                                                                      out)]
  assert set(plans[0]) == set(plans[1]) and len(plans[0]) > 0
  for token, waypoints in plans[0].items():
    np.testing.assert_allclose(plans[1][token], waypoints, atol=1e-6)
  explanations = [json.loads(p.with_name("metrics.explanations.json").read_text())
                  for p in (tmp_path / "one" / "metrics.json", out)]
  assert explanations[0] == explanations[1]


def test_damaged_image_stops_or_is_skipped_and_counted(setup, capsys):
  """One camera image truncated: by default one line naming it and nothing written; --bad-images skip leaves its
  sample out and says how many in metrics.json."""
  tmp, common = setup
  store = Store(tmp / "prepared" / "val.store")
  image = Path(store.info["nuscenes_root"]) / store.text("camera_CAM_FRONT", 0)
  original = image.read_bytes()
  out = tmp / "bad_images" / "metrics.json"
  args = ["evaluate", *common, "--split", "val", "--no-latency", "--no-captions", "--out", str(out)]
  try:
    image.write_bytes(original[:len(original) // 3])
    capsys.readouterr()
    assert cli.main(args) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert str(image) in error and "cannot decode image" in error, error
    assert not out.parent.exists() or not any(out.parent.iterdir())
    assert cli.main(args + ["--bad-images", "skip"]) == 0
  finally:
    image.write_bytes(original)
  metrics = json.loads(out.read_text())
  # Samples that read the image: keyframe 0's drive sample and its QA samples.
  questions = int((Store(tmp / "prepared" / "val.qa.store").column("keyframe_row") == 0).sum())
  assert metrics["skipped_bad_images"] == 1 + questions
  predictions = json.loads(out.with_name("metrics.predictions.json").read_text())
  assert store.text("sample_token", 0) not in predictions and len(predictions) == len(store) - 1


def test_sigterm_during_evaluate_writes_nothing(setup, capsys, monkeypatch):
  import os
  import signal

  from mvlad_jax.evaluate import runner

  tmp, common = setup
  real = runner.compute_metrics

  def terminated_midway(*args, **kwargs):  # SIGTERM arrives after decoding, before any file is written
    os.kill(os.getpid(), signal.SIGTERM)
    return real(*args, **kwargs)

  monkeypatch.setattr(runner, "compute_metrics", terminated_midway)
  out = tmp / "terminated" / "metrics.json"
  assert cli.main(["evaluate", *common, "--split", "val", "--no-latency", "--no-captions", "--out", str(out)]) == 143
  assert "terminated (SIGTERM)" in capsys.readouterr().err
  assert not out.parent.exists() or not list(out.parent.iterdir())
  assert signal.getsignal(signal.SIGTERM) is not None  # the CLI put the previous handler back


def test_full_disk_while_writing_keeps_the_earlier_output(setup, capsys, monkeypatch):
  """RLIMIT_FSIZE (as a full disk) while evaluate writes its files: one line, exit 1, the earlier four files intact."""
  import resource
  import signal

  from mvlad_jax.evaluate import cli as evaluate_cli

  tmp, common = setup
  out = tmp / "full_disk" / "metrics.json"
  args = ["evaluate", *common, "--split", "val", "--no-latency", "--no-captions", "--out", str(out)]
  assert cli.main(args) == 0
  before = {p.name: p.read_bytes() for p in out.parent.iterdir()}
  real = evaluate_cli.atomic_write_files

  def on_a_full_disk(contents):
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (1024, hard))  # each file here is larger
    try:
      return real(contents)
    finally:
      resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
      signal.signal(signal.SIGXFSZ, previous)

  monkeypatch.setattr(evaluate_cli, "atomic_write_files", on_a_full_disk)
  capsys.readouterr()
  assert cli.main(args + ["--force"]) == 1
  import re
  lines = [line for line in capsys.readouterr().err.strip().splitlines()
           if line.strip() and not re.search(r"\[\d+:\d+", line)]  # progress bars are not messages
  assert len(lines) == 1 and "disk full" in lines[0], lines
  assert {p.name: p.read_bytes() for p in out.parent.iterdir()} == before
