"""Failure: a NaN loss stops with the last good checkpoint intact (SIGKILL and restart: test_faults.py's kill soak)."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from mvlad_jax.train.checkpoint import RunCheckpoints
from mvlad_jax.train.loop import TrainingDiverged, train

from tests.helpers.train import SyntheticBatches, tiny_config

def _losses(workdir: Path) -> dict[int, float]:
  records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
  steps = [r["step"] for r in records]
  assert steps == sorted(set(steps)), steps
  return {r["step"]: r["loss"] for r in records}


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
