"""`mvlad_jax.load_checkpoint` takes what docs/api.md says (issue 13 item 11): ``mesh=`` and ``config=``, so a bf16
checkpoint runs in fp32 through the public API."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

import mvlad_jax
from mvlad_jax import sharding
from mvlad_jax.checkpoint import save_checkpoint
from mvlad_jax.config import Config, LLaDAConfig, LoRAConfig, MeshConfig
from mvlad_jax.models.llada import LLaDA

CONFIG = Config(
    model=LLaDAConfig(vocab_size=64, d_model=32, num_layers=2, num_heads=4, num_kv_heads=4, mlp_hidden_size=48,
                      param_dtype="bfloat16", compute_dtype="bfloat16", remat="none"),
    lora=LoRAConfig(enabled=False), mesh=MeshConfig(shape=(2, 2, 2)))


def test_bf16_checkpoint_runs_in_fp32_and_on_a_mesh(tmp_path):
  save_checkpoint(tmp_path / "ck", CONFIG, LLaDA(CONFIG.model, CONFIG.lora, rngs=nnx.Rngs(0)))
  ids = jnp.asarray(np.random.default_rng(0).integers(0, 64, (2, 12)), jnp.int32)
  stored, bf16 = mvlad_jax.load_checkpoint(tmp_path / "ck")
  assert stored.model.compute_dtype == "bfloat16"  # a bf16 checkpoint computes in bf16 by default
  fp32_config = dataclasses.replace(CONFIG, model=dataclasses.replace(CONFIG.model, compute_dtype="float32"))
  config, fp32 = mvlad_jax.load_checkpoint(tmp_path / "ck", config=fp32_config)
  assert config.model.compute_dtype == "float32"
  # The same stored bf16 weights, computed in float32: identical parameters, different (unrounded) logits.
  for a, b in zip(jax.tree.leaves(nnx.state(bf16, nnx.Param)), jax.tree.leaves(nnx.state(fp32, nnx.Param))):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  low, high = np.asarray(bf16(ids)), np.asarray(fp32(ids))
  assert 0 < np.abs(low - high).max() < 0.5
  mesh = sharding.make_mesh(CONFIG.mesh)
  _, sharded = mvlad_jax.load_checkpoint(tmp_path / "ck", mesh=mesh, config=fp32_config)
  assert sharded.text_embed[...].sharding.mesh.shape == mesh.shape
  np.testing.assert_allclose(np.asarray(sharded(ids)), high, rtol=1e-5, atol=1e-5)
