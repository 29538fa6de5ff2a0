"""`mvlad convert export`: a training run's weights as a model checkpoint that computes what the run's model does."""

import subprocess
import sys

import jax
import numpy as np
import pytest
from flax import nnx

import mvlad_jax
from mvlad_jax.config import MeshConfig
from mvlad_jax.convert.export import export_workdir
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
