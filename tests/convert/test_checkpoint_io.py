"""Checkpoint folders: restore into a mesh's shardings, and refuse a config that describes other parameters."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from mvlad_jax import checkpoint, sharding
from mvlad_jax.checkpoint import load_checkpoint, save_checkpoint
from mvlad_jax.config import Config, LLaDAConfig, LoRAConfig, MeshConfig
from mvlad_jax.errors import CheckpointError
from mvlad_jax.models.llada import LLaDA

CONFIG = Config(
    model=LLaDAConfig(vocab_size=64, d_model=32, num_layers=2, num_heads=4, num_kv_heads=4, mlp_hidden_size=48,
                      extra_vocab_size=4, param_dtype="bfloat16", compute_dtype="float32", remat="none"),
    lora=LoRAConfig(enabled=True, rank=4), mesh=MeshConfig(shape=(2, 2, 2)))


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
  path = tmp_path_factory.mktemp("ck") / "model"
  model = LLaDA(CONFIG.model, CONFIG.lora, rngs=nnx.Rngs(0))
  default = checkpoint.PART_BYTES
  checkpoint.PART_BYTES = 20_000  # several parts even for this tiny model
  try:
    save_checkpoint(path, CONFIG, model)
  finally:
    checkpoint.PART_BYTES = default
  assert len(list((path / checkpoint.STATE_DIR).glob("part-*"))) > 3
  return path, model


def test_restores_into_mesh_shardings(saved):
  path, model = saved
  mesh = sharding.make_mesh(CONFIG.mesh)
  config, loaded = load_checkpoint(path, mesh=mesh)
  assert config == CONFIG
  kernel = loaded.layers.ff_proj.kernel[...]
  assert kernel.dtype == jnp.bfloat16 and tuple(kernel.sharding.spec) == (None, "fsdp", "tensor")
  assert tuple(loaded.layers.ff_proj.lora_a[...].sharding.spec)[:2] == (None, "fsdp")
  for (p, a), (_, b) in zip(nnx.to_flat_state(nnx.state(loaded)), nnx.to_flat_state(nnx.state(model))):
    np.testing.assert_array_equal(np.asarray(a[...]), np.asarray(b[...]), err_msg=str(p))


@pytest.mark.parametrize("change,named", [
    (dict(lora=LoRAConfig(enabled=False)), "lora"),
    (dict(model=dataclasses.replace(CONFIG.model, mlp_hidden_size=40)), "shape"),
    (dict(model=dataclasses.replace(CONFIG.model, param_dtype="float32")), "dtype"),
])
def test_other_parameters_are_refused_by_name(saved, change, named):
  path, _ = saved
  with pytest.raises(CheckpointError, match=named):
    load_checkpoint(path, config=dataclasses.replace(CONFIG, **change))
