"""SigLIP tower parity with transformers' SiglipVisionModel, pooling vs torch, camera order (image preprocessing:
tests/data/test_images.py)."""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from flax import nnx
from transformers import SiglipVisionConfig, SiglipVisionModel

from mvlad_jax.config import MeshConfig, VisionConfig
from mvlad_jax.convert import siglip
from mvlad_jax.data import images as image_lib
from mvlad_jax.errors import ConfigError, DataError
from mvlad_jax.models import vision
from mvlad_jax import sharding

# 30 px / patch 8 -> a 3 x 3 grid with 6 px dropped, as 384 / 14 drops 6 px; pool 2 then overhangs (ceil mode).
TINY = VisionConfig(image_size=30, patch_size=8, hidden_size=32, intermediate_size=48, num_layers=3, num_heads=4,
                    layer_norm_eps=1e-5, feature_layer=-1, pool=2, projector_hidden_size=40,
                    cameras=("CAM_FRONT", "CAM_BACK"), param_dtype="float32", compute_dtype="float32", remat="none")


def hf_model(config: VisionConfig, seed: int = 0) -> SiglipVisionModel:
  """A random tiny SiglipVisionModel whose norms and biases are perturbed away from their init (1 and 0)."""
  torch.manual_seed(seed)
  model = SiglipVisionModel(SiglipVisionConfig(
      hidden_size=config.hidden_size, intermediate_size=config.intermediate_size,
      num_hidden_layers=config.num_layers, num_attention_heads=config.num_heads, image_size=config.image_size,
      patch_size=config.patch_size, layer_norm_eps=config.layer_norm_eps, vision_use_head=False))
  with torch.no_grad():
    for name, p in model.named_parameters():
      if name.endswith("bias"):
        p.copy_(0.3 * torch.randn_like(p))
      elif "layer_norm" in name or "layernorm" in name:
        p.copy_(1.0 + 0.3 * torch.randn_like(p))
  return model.eval()


@nnx.jit
def run(module: nnx.Module, x: jax.Array) -> jax.Array:
  return module(x)


def tower_from_hf(model: SiglipVisionModel, config: VisionConfig) -> vision.SiglipVisionTower:
  tower = vision.SiglipVisionTower(config, rngs=nnx.Rngs(0))
  siglip.load_hf_tensors(tower, {k: v.detach().numpy() for k, v in model.state_dict().items()})
  return tower


@pytest.mark.parametrize("feature_layer", [-1, 2])
def test_tower_matches_transformers(feature_layer):
  config = dataclasses.replace(TINY, feature_layer=feature_layer)
  model = hf_model(config)
  tower = tower_from_hf(model, config)
  pixels = np.random.default_rng(1).uniform(-1, 1, (2, 30, 30, 3)).astype(np.float32)
  with torch.no_grad():
    out = model(torch.from_numpy(pixels).permute(0, 3, 1, 2), output_hidden_states=True)
  want = out.last_hidden_state if feature_layer == -1 else out.hidden_states[feature_layer]
  got = np.asarray(run(tower, pixels))
  assert got.shape == (2, 9, 32) and got.dtype == np.float32
  np.testing.assert_array_less(np.abs(got - want.numpy()).max(), 1e-4)
  # The features must depend on the layer (guards against comparing the same thing twice).
  assert np.abs(out.last_hidden_state.numpy() - out.hidden_states[2].numpy()).max() > 1e-2


@pytest.mark.parametrize("grid,pool", [(3, 2), (4, 2), (5, 3), (4, 1)])
def test_average_pool_matches_torch_ceil_mode(grid, pool):
  x = np.random.default_rng(grid).normal(size=(2, grid * grid, 6)).astype(np.float32)
  got = np.asarray(vision.average_pool_grid(jnp.asarray(x), grid, pool))
  t = torch.from_numpy(x).reshape(2, grid, grid, 6).permute(0, 3, 1, 2)
  want = torch.nn.functional.avg_pool2d(t, pool, pool, ceil_mode=True).permute(0, 2, 3, 1).reshape(2, -1, 6)
  np.testing.assert_allclose(got, want.numpy(), rtol=1e-6, atol=1e-6)


def test_token_budget():
  so400m = VisionConfig()
  assert vision.grid_size(so400m) == 27
  assert vision.tokens_per_camera(so400m) == 196
  assert vision.tokens_per_camera(dataclasses.replace(so400m, pool=1)) == 729
  assert vision.tokens_per_camera(TINY) == 4


def test_multi_camera_encoder_layout_and_camera_embedding():
  model = hf_model(TINY)
  encoder = vision.MultiCameraEncoder(TINY, d_model=24, rngs=nnx.Rngs(0))
  encoder.tower = tower_from_hf(model, TINY)
  rng = np.random.default_rng(2)
  images = rng.uniform(-1, 1, (3, 2, 30, 30, 3)).astype(np.float32)
  tokens = np.asarray(run(encoder, jnp.asarray(images)))
  assert tokens.shape == (3, 2 * 4, 24) and encoder.num_tokens == 8
  # Reference: HF features, torch ceil-mode pooling, the projector in numpy (exact GELU), + camera rows.
  with torch.no_grad():
    feats = model(torch.from_numpy(images.reshape(6, 30, 30, 3)).permute(0, 3, 1, 2)).last_hidden_state
  grid = feats.reshape(6, 3, 3, 32).permute(0, 3, 1, 2)
  pooled = torch.nn.functional.avg_pool2d(grid, 2, 2, ceil_mode=True).permute(0, 2, 3, 1).reshape(6, 4, 32)
  w = nnx.to_pure_dict(nnx.state(encoder.projector))
  h = torch.from_numpy(pooled.numpy() @ np.asarray(w["fc1"]["kernel"]) + np.asarray(w["fc1"]["bias"]))
  h = torch.nn.functional.gelu(h).numpy()
  want = (h @ np.asarray(w["fc2"]["kernel"]) + np.asarray(w["fc2"]["bias"])).reshape(3, 2, 4, 24)
  want = want + np.asarray(encoder.camera_embed[...])[None, :, None]
  np.testing.assert_allclose(tokens, want.reshape(3, 8, 24), atol=1e-4)


def test_encoder_rejects_bad_images():
  encoder = vision.MultiCameraEncoder(TINY, d_model=8, rngs=nnx.Rngs(0))
  with pytest.raises(DataError, match="2 cameras"):
    encoder(jnp.zeros((1, 3, 30, 30, 3)))
  with pytest.raises(DataError, match="30, 30, 3"):
    encoder(jnp.zeros((1, 2, 32, 32, 3)))
  with pytest.raises(DataError, match="30, 30, 3"):
    encoder(jnp.zeros((1, 2, 30, 30, 4)))
  with pytest.raises(DataError, match="NHWC"):
    encoder.tower(jnp.zeros((1, 3, 30, 30)))


def test_config_errors():
  with pytest.raises(ConfigError, match="out of the fixed order"):
    vision.MultiCameraEncoder(dataclasses.replace(TINY, cameras=("CAM_BACK", "CAM_FRONT")), 8, rngs=nnx.Rngs(0))
  with pytest.raises(ConfigError, match="unknown camera"):
    image_lib.validate_camera_config(("CAM_FRONT", "CAM_TOP"))
  with pytest.raises(ConfigError, match="feature_layer"):
    vision.validate_vision_config(dataclasses.replace(TINY, feature_layer=4))
  image_lib.validate_camera_config(image_lib.NUSCENES_CAMERAS)
  image_lib.validate_camera_config(("CAM_FRONT",))


def test_sharded_build_and_call_on_mesh():
  mesh = sharding.make_mesh(MeshConfig(shape=(2, 2, 2)))
  rules = MeshConfig().logical_axis_rules
  config = dataclasses.replace(TINY, hidden_size=32, intermediate_size=48, projector_hidden_size=40)
  with sharding.activate(mesh, rules):
    encoder = vision.MultiCameraEncoder(config, d_model=24, rngs=nnx.Rngs(0))
    kernel = encoder.tower.encoder.fc1.kernel
    assert kernel.get_metadata()["out_sharding"] == ("layers", "vision_embed", "vision_mlp")
    assert kernel[...].sharding.spec == jax.sharding.PartitionSpec(None, "fsdp", "tensor")
    tokens = run(encoder, jnp.zeros((2, 2, 30, 30, 3)))
  assert tokens.shape == (2, 8, 24) and np.isfinite(np.asarray(tokens)).all()


@pytest.mark.parametrize("source", ["default", "llada8b_stage1"])
def test_full_so400m_tower_shapes_match_transformers(source):
  """SigLIP2-so400m (the default VisionConfig, 27 layers) and the 8B stage config (LLaDA-V's 26 stored layers)
  against HF's model on the meta device: every mapped tensor's shape and the parameter count (412,987,248 for the
  full tower without its pooling head)."""
  from mvlad_jax.config import load_config
  from mvlad_jax.convert.mapping import TRANSFORMS
  repo = Path(__file__).resolve().parents[2]
  config = VisionConfig() if source == "default" else load_config(repo / "configs" / f"{source}.py").vision
  with torch.device("meta"):
    hf = SiglipVisionModel(SiglipVisionConfig(
        hidden_size=1152, intermediate_size=4304, num_hidden_layers=config.num_layers, num_attention_heads=16,
        image_size=384, patch_size=14, vision_use_head=False))
  hf_shapes = {k: tuple(v.shape) for k, v in hf.state_dict().items()}
  tower = nnx.eval_shape(lambda: vision.SiglipVisionTower(config, rngs=nnx.Rngs(0)))
  ours = {"/".join(map(str, p)): v for p, v in nnx.to_flat_state(nnx.state(tower, nnx.Param))}
  keys = set()
  for entry, layer, key in siglip.tower_table("").hf_keys(config.num_layers):
    shape = tuple(ours[entry.ours].shape)[0 if layer is None else 1:]
    assert tuple(TRANSFORMS[entry.transform].hf_shape(shape)) == hf_shapes[key], key
    keys.add(key)
  assert keys == set(hf_shapes)
  total = sum(int(np.prod(v.shape)) for v in ours.values())
  assert total == sum(p.numel() for p in hf.parameters())
  assert total == {27: 412_987_248, 26: 412_987_248 - 15_239_504}[config.num_layers]
  assert ours["encoder/fc1/kernel"].dtype == jnp.bfloat16


def test_remat_gradients_match_torch_autograd_and_bfloat16_path():
  model = hf_model(TINY)
  pixels = np.random.default_rng(4).uniform(-1, 1, (2, 30, 30, 3)).astype(np.float32)
  out = model(torch.from_numpy(pixels).permute(0, 3, 1, 2)).last_hidden_state
  (out ** 2).sum().backward()
  want = out.detach().numpy()
  remat = tower_from_hf(model, dataclasses.replace(TINY, remat="full"))
  grads = nnx.jit(nnx.grad(lambda tower, x: jnp.sum(tower(x) ** 2)))(remat, pixels)
  for layer in range(TINY.num_layers):
    fc1 = model.encoder.layers[layer].mlp.fc1.weight.grad.numpy().T  # torch [out, in] -> our kernel [in, out]
    np.testing.assert_allclose(np.asarray(grads["encoder"]["fc1"]["kernel"][layer]), fc1, rtol=1e-3, atol=1e-4)
    q_bias = model.encoder.layers[layer].self_attn.q_proj.bias.grad.numpy()
    np.testing.assert_allclose(np.asarray(grads["encoder"]["query"]["bias"][layer]), q_bias, rtol=1e-3, atol=1e-4)
  patch = model.embeddings.patch_embedding.weight.grad.numpy().transpose(2, 3, 1, 0)
  np.testing.assert_allclose(np.asarray(grads["patch_kernel"]), patch, rtol=1e-3, atol=1e-4)
  bf16 = tower_from_hf(model, dataclasses.replace(TINY, param_dtype="bfloat16", compute_dtype="bfloat16"))
  assert bf16.encoder.query.kernel[...].dtype == jnp.bfloat16
  got = np.asarray(run(bf16, pixels))
  assert got.dtype == np.float32
  # bf16 keeps 8 mantissa bits: post-layernorm outputs of unit scale land within a few 1e-2 of fp32.
  assert np.abs(got - want).max() < 0.15 and np.abs(got - want).mean() < 0.02
