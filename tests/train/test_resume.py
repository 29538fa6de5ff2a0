"""Resumption and failure: SIGKILL mid-run, restart, same losses bitwise; a NaN loss stops with the last good
checkpoint intact."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from mvlad_jax.train.checkpoint import RunCheckpoints
from mvlad_jax.train.loop import TrainingDiverged, train

from tests.helpers.train import SyntheticBatches, tiny_config

RUNNER = Path(__file__).with_name("run_synthetic.py")
REPO = Path(__file__).resolve().parents[2]
OVERRIDES = ("vision.enabled=false", "data.use_images=false", "train.steps=8", "train.checkpoint_every=2",
             "train.warmup_steps=2", "train.keep_checkpoints=2")


def _losses(workdir: Path) -> dict[int, float]:
  records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
  steps = [r["step"] for r in records]
  assert steps == sorted(set(steps)), steps  # no step logged twice after the restart
  return {r["step"]: r["loss"] for r in records}


def _logged_steps(path: Path) -> int:
  if not path.exists():
    return 0
  lines = [line for line in path.read_text().splitlines() if line.endswith("}")]
  return json.loads(lines[-1])["step"] if lines else 0


@pytest.mark.slow
def test_sigkill_then_restart_logs_the_uninterrupted_losses(tmp_path):
  # The restarted child reuses the killed child's compiled programs (persistent cache): same executables, less time.
  env = dict(os.environ, PYTHONPATH=str(REPO), JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jax_cache"),
             JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
  killed = tmp_path / "killed"
  child = subprocess.Popen([sys.executable, str(RUNNER), str(killed), *OVERRIDES], cwd=REPO, env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  # Meanwhile, the same run uninterrupted in this process.
  config = tiny_config(*OVERRIDES)
  train(config, tmp_path / "reference", SyntheticBatches(config), progress=False)
  reference = _losses(tmp_path / "reference")
  deadline = time.time() + 300
  while _logged_steps(killed / "metrics.jsonl") < 5 and child.poll() is None and time.time() < deadline:
    time.sleep(0.05)
  assert child.poll() is None, f"the run ended before it could be killed:\n{child.stdout.read()}"
  child.send_signal(signal.SIGKILL)
  child.wait()
  restarted = subprocess.run([sys.executable, str(RUNNER), str(killed), *OVERRIDES], cwd=REPO, env=env,
                             capture_output=True, text=True, timeout=300)
  assert restarted.returncode == 0, restarted.stdout + restarted.stderr
  assert "resuming" in restarted.stdout and "finished at step 8" in restarted.stdout, restarted.stdout
  assert _losses(killed) == reference  # bitwise: the same floats, every logged step
  assert sorted(reference) == list(range(1, 9))


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path):
  config = tiny_config("vision.enabled=false", "data.use_images=false", "train.steps=6", "train.checkpoint_every=1",
                       "train.warmup_steps=0", "train.learning_rate=1e30", "train.grad_clip_norm=0")
  with pytest.raises(TrainingDiverged, match="last good checkpoint is step") as caught:
    train(config, tmp_path, SyntheticBatches(config), progress=False)
  checkpoints = RunCheckpoints(tmp_path, keep=3)
  latest = checkpoints.latest_step()
  assert latest is not None and f"step {latest} " in str(caught.value)
  logged = _losses(tmp_path)
  assert all(np.isfinite(v) for v in logged.values()) and max(logged) == latest
  # The kept checkpoint restores to finite weights.
  from mvlad_jax.models.mvlad import MVLAD
  from mvlad_jax.sharding import make_mesh
  from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
  from mvlad_jax.train.state import abstract_train_state
  mesh = make_mesh(config.mesh)
  _, abstract, _ = abstract_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable_filter(config),
                                        make_optimizer(config.train, 6), mesh, config.mesh.logical_axis_rules)
  state, iterator_state, saved = checkpoints.restore(latest, abstract)
  checkpoints.close()
  assert iterator_state == {"position": latest} and saved == config
  assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state.params))
