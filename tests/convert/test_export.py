"""`mvlad convert export`: a training run's weights as a model checkpoint that computes what the run's model does
(the ego encoder included, and through a Hugging Face folder and back)."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest
from flax import nnx

import mvlad_jax
import mvlad_jax.models.mvlad
from mvlad_jax.config import MeshConfig
from mvlad_jax.convert.dispatch import export_workdir
from mvlad_jax.errors import CheckpointError
from mvlad_jax.evaluate.model_loading import load_model
from mvlad_jax.models.lora import LoRAParam
from mvlad_jax.sharding import activate, make_mesh
from mvlad_jax.train.loop import train

from tests.helpers.train import SyntheticBatches, make_batch, tiny_config


def _logits(model, batch):
  text, action = model.logits({k: jax.numpy.asarray(v) for k, v in batch.items()})
  return np.asarray(text), np.asarray(action)


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
  workdir = tmp_path_factory.mktemp("run")
  config = tiny_config("train.steps=3", "train.checkpoint_every=3", "train.learning_rate=1e-2")
  train(config, workdir, SyntheticBatches(config), progress=False)
  return config, workdir


@pytest.mark.parametrize("merge", [False, True])
def test_export_computes_what_the_run_computes(trained_run, tmp_path, merge):
  config, workdir = trained_run
  assert export_workdir(workdir, tmp_path / "ckpt", merge_lora=merge) == 3
  mesh = make_mesh(MeshConfig(shape=(1, 1, 1)), jax.local_devices()[:1])
  with activate(mesh, config.mesh.logical_axis_rules):
    reference = load_model(workdir, config, mesh)
  _, exported = mvlad_jax.load_checkpoint(tmp_path / "ckpt")
  batch = make_batch(config, np.random.default_rng(1), batch_size=2)
  for ours, ref in zip(_logits(exported, batch), _logits(reference, batch)):
    np.testing.assert_allclose(ours, ref, atol=1e-4 if merge else 0)
  has_lora = bool(jax.tree.leaves(nnx.state(exported, LoRAParam)))
  assert has_lora is not merge  # merged: plain weights only, and the stored config says so
  assert mvlad_jax.load_checkpoint(tmp_path / "ckpt")[0].lora.enabled is not merge


def test_export_errors_name_the_folder(trained_run, tmp_path):
  _, workdir = trained_run
  with pytest.raises(CheckpointError, match="not a training workdir"):
    export_workdir(tmp_path, tmp_path / "out")
  with pytest.raises(CheckpointError, match="no step 99"):
    export_workdir(workdir, tmp_path / "out", step=99)
  out = subprocess.run([sys.executable, "-m", "mvlad_jax.cli", "convert", "export", "--workdir", str(tmp_path),
                        "--out", str(tmp_path / "out")], capture_output=True, text=True)
  assert out.returncode == 2 and "not a training workdir" in out.stderr and not (tmp_path / "out").exists()


def _with_ego(config, batch, rng):
  """The ego-encoder inputs a data.ego_state="embed" batch carries (slots attended, as sequences.py lays them)."""
  b, features = len(batch["token_ids"]), mvlad_jax.models.mvlad.ego_feature_count(config)
  I, k = config.data.max_instruction_tokens, config.data.ego_slots
  batch["attention_mask"][:, I - k:I] = True
  batch["condition_mask"][:, I - k:I] = True
  batch["ego_features"] = rng.normal(size=(b, features)).astype(np.float32)
  batch["ego_valid"] = (rng.uniform(size=(b, features)) > 0.2).astype(np.float32)
  return batch


class EgoBatches(SyntheticBatches):
  def __next__(self):
    return _with_ego(self.config, super().__next__(), np.random.default_rng(self.position))


EGO = ("data.ego_state=embed", "data.ego_slots=3", "train.trainable=backbone,action_rows,ego_encoder")


@pytest.mark.slow  # a training run of its own (a train-step compilation)
def test_export_carries_the_ego_encoder(tmp_path):
  """A run with the ego encoder trained: the export holds its trained arrays and computes the run's hidden states."""
  config = tiny_config(*EGO, "vision.enabled=false", "data.use_images=false", "lora.enabled=false",
                       "train.steps=2", "train.checkpoint_every=2", "train.learning_rate=1e-2")
  train(config, tmp_path / "run", EgoBatches(config), progress=False)
  assert export_workdir(tmp_path / "run", tmp_path / "ckpt") == 2
  mesh = make_mesh(MeshConfig(shape=(1, 1, 1)), jax.local_devices()[:1])
  with activate(mesh, config.mesh.logical_axis_rules):
    reference = load_model(tmp_path / "run", config, mesh)
    fresh = mvlad_jax.models.mvlad.MVLAD(config, rngs=nnx.Rngs(config.train.seed))
  stored, exported = mvlad_jax.load_checkpoint(tmp_path / "ckpt")
  assert stored.data.ego_state == "embed" and stored.data.ego_slots == 3
  for name in ("w1", "b1", "w2", "b2"):
    ours = np.asarray(getattr(exported.ego_encoder, name)[...])
    np.testing.assert_array_equal(ours, np.asarray(getattr(reference.ego_encoder, name)[...]))
    assert np.abs(ours - np.asarray(getattr(fresh.ego_encoder, name)[...])).max() > 0  # trained, not re-initialised
  batch = {k: jax.numpy.asarray(v) for k, v in _with_ego(config, make_batch(config, np.random.default_rng(4), 2),
                                                         np.random.default_rng(5)).items()}
  np.testing.assert_array_equal(np.asarray(exported.hidden(batch)), np.asarray(reference.hidden(batch)))


@pytest.mark.parametrize("route", [False, True])
def test_ego_encoder_round_trips_through_hugging_face(tmp_path, route):
  """An MVLAD with vision and the ego encoder (with and without the route input) -> LLaDA-V folder
  (+ model.mvlad_ego_encoder.*) -> MVLAD: the same encoder arrays and settings; an export from before the route
  input (no route_input key) still loads, as a model without it."""
  from mvlad_jax.checkpoint import save_checkpoint
  from mvlad_jax.convert import dispatch

  config = tiny_config(*EGO, "data.ego_hidden=16", f"data.route_input={str(route).lower()}")
  model = mvlad_jax.models.mvlad.MVLAD(config, rngs=nnx.Rngs(0))
  save_checkpoint(tmp_path / "ckpt", config, model, kind="mvlad")
  dispatch.jax_to_hf(tmp_path / "ckpt", tmp_path / "hf", progress=False)
  hf = json.loads((tmp_path / "hf" / "config.json").read_text())
  assert hf["mvlad_ego_encoder"] == {"slots": 3, "features": 26 if route else 14, "hidden": 16,
                                     "instruction_tokens": 24, "past_steps": 4, "route_input": int(route)}
  again = dispatch.hf_to_jax(tmp_path / "hf", tmp_path / "again", progress=False, kind="llada_v")
  assert (again.data.ego_state, again.data.ego_slots, again.data.ego_hidden, again.data.route_input) == (
      "embed", 3, 16, route)
  _, restored = mvlad_jax.load_checkpoint(tmp_path / "again")
  for name in ("w1", "b1", "w2", "b2"):
    np.testing.assert_array_equal(np.asarray(getattr(restored.ego_encoder, name)[...]),
                                  np.asarray(getattr(model.ego_encoder, name)[...]))
  if not route:
    del hf["mvlad_ego_encoder"]["route_input"]
    (tmp_path / "hf" / "config.json").write_text(json.dumps(hf))
    assert not dispatch.hf_to_jax(tmp_path / "hf", tmp_path / "old", progress=False, kind="llada_v").data.route_input
  hf["mvlad_ego_encoder"]["slots"] = "three"
  (tmp_path / "hf" / "config.json").write_text(json.dumps(hf))
  with pytest.raises(CheckpointError, match="mvlad_ego_encoder"):
    dispatch.hf_to_jax(tmp_path / "hf", tmp_path / "bad", progress=False, kind="llada_v")
  assert not (tmp_path / "bad").exists()
