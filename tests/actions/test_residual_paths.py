"""A residual codebook (action.mode = "residual") on every path from data to metres: the prepared split's codes are
the residuals to each keyframe's constant velocity, and `mvlad evaluate` and the Planner give ego-frame metres (a
centroid plus the keyframe's constant-velocity extrapolation, computed here in numpy from the store's columns)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from flax import nnx

from mvlad_jax import cli
from mvlad_jax.actions.codebook import Codebook, save_codebook
from mvlad_jax.checkpoint import save_checkpoint
from mvlad_jax.config import load_config
from mvlad_jax.data.pipeline import PreparedSource, builder_from_config
from mvlad_jax.data.prepare import prepare
from mvlad_jax.data.store import Store
from mvlad_jax.data.synth import synthesize
from mvlad_jax.errors import ConfigError
from mvlad_jax.models.mvlad import MVLAD

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "tiny.py"
GRID = np.stack(np.meshgrid(np.linspace(-3.0, 3.0, 8), np.linspace(-2.0, 2.0, 8), indexing="ij"), -1).reshape(-1, 2)


def _numpy_cv(store: Store) -> np.ndarray:
  """k * (origin - last past pose) where that pose is valid, else k * (speed * 0.5 s, 0): [keyframes, 6, 2]."""
  past, valid, state = store.column("past_waypoints"), store.column("past_valid"), store.column("ego_state")
  out = np.zeros((len(past), 6, 2))
  for i in range(len(past)):
    step = -past[i, -1].astype(np.float64) if valid[i, -1] else np.array([float(state[i, 0]) * 0.5, 0.0])
    out[i] = np.arange(1, 7)[:, None] * step
  return out


@pytest.fixture(scope="module")
def setup(tmp_path_factory, tiny_tokenizer_dir):
  tmp = tmp_path_factory.mktemp("residual")
  root = synthesize(tmp / "world", 2, seed=1, num_keyframes=8, val_fraction=0.5, image_scale=0.05)
  prepare(root, "v1.0-synth", "val", tmp / "prepared")
  save_codebook(Codebook(GRID, "residual"), tmp / "CODEBOOK.npz")
  overrides = [f"data.prepared_dir={tmp / 'prepared'}", f"data.tokenizer_dir={tiny_tokenizer_dir}",
               f"action.codebook_path={tmp / 'CODEBOOK.npz'}", "action.mode=residual", "decode.batch_size=8",
               "data.eval_split=val", "action.num_codes=64"]
  return tmp, load_config(CONFIG, overrides), overrides


def test_prepared_codes_are_the_residuals_to_constant_velocity(setup):
  tmp, config, _ = setup
  store = Store(tmp / "prepared" / "val.store")
  source = PreparedSource(tmp / "prepared", "val", stage=1, require_full_future=False, use_qa=False)
  source.encode_actions(builder_from_config(config).encode_actions)
  residual = store.column("future_waypoints").astype(np.float64) - _numpy_cv(store)
  want = ((residual[..., None, :] - GRID) ** 2).sum(-1).argmin(-1)
  np.testing.assert_array_equal(source.action_codes, want)


@pytest.mark.slow  # a decoder compilation each for evaluate and the planner
def test_evaluate_and_planner_give_ego_frame_metres(setup):
  tmp, config, overrides = setup
  save_checkpoint(tmp / "ckpt", config, MVLAD(config, rngs=nnx.Rngs(0)), kind="mvlad")
  out = tmp / "run" / "metrics.json"
  assert cli.main(["evaluate", "--config", str(CONFIG), "--checkpoint", str(tmp / "ckpt"), "--split", "val",
                   "--out", str(out), "--no-latency", *[f"--config.{o}" for o in overrides]]) == 0
  predictions = json.loads((tmp / "run" / "metrics.predictions.json").read_text())
  store = Store(tmp / "prepared" / "val.store")
  cv = _numpy_cv(store)
  residuals = []
  for i in range(len(store)):
    residuals.append(np.asarray(predictions[store.text("sample_token", i)]) - cv[i])
  residuals = np.concatenate(residuals)  # each a grid centroid: the CV extrapolation was added back
  assert np.min(np.linalg.norm(residuals[:, None] - GRID[None], axis=-1), axis=1).max() < 1e-4
  assert np.abs(cv).max() > 1.0  # the world moves: the extrapolation is not a zero that would hide a missing add

  from mvlad_jax.planner import EgoState, Planner
  planner = Planner.from_checkpoint(tmp / "ckpt", config)
  past = store.column("past_waypoints")[3]
  ego = EgoState(past, float(store.column("ego_state")[3, 0]), past_valid=store.column("past_valid")[3])
  images = {c: np.zeros((16, 16, 3), np.uint8) for c in config.vision.cameras}
  result = planner.plan(images, ego, 2)
  want = GRID[result.action_codes[0]] + _numpy_cv(store)[3]
  np.testing.assert_allclose(result.waypoints[0], want, atol=1e-4)


def test_unknown_mode_is_a_config_error():
  with pytest.raises(ConfigError, match="action.mode"):
    load_config(CONFIG, ["action.mode=residuals"])
