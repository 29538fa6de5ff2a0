"""Vision conversion: HF SigLIP folders (and LLaDA-V) -> our checkpoints -> HF, against transformers' own models."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file, save_file
from transformers import SiglipConfig, SiglipModel, SiglipVisionConfig, SiglipVisionModel

import mvlad_jax
from mvlad_jax.convert import dispatch, siglip
from mvlad_jax.errors import CheckpointError

VISION = dict(hidden_size=32, intermediate_size=48, num_hidden_layers=2, num_attention_heads=4, image_size=30,
              patch_size=8, layer_norm_eps=1e-5)


def perturbed(model: torch.nn.Module, seed: int) -> torch.nn.Module:
  """Norms and biases moved off their init (1 and 0) so a swapped or dropped one shows."""
  torch.manual_seed(seed)
  with torch.no_grad():
    for name, p in model.named_parameters():
      if name.endswith("bias"):
        p.copy_(0.3 * torch.randn_like(p))
      elif "norm" in name:
        p.copy_(1.0 + 0.3 * torch.randn_like(p))
  return model.eval()


def all_tensors(folder) -> dict[str, np.ndarray]:
  out = {}
  for path in sorted(folder.glob("*.safetensors")):
    out.update(load_file(path))
  return out


@pytest.fixture(scope="module")
def siglip_folder(tmp_path_factory):
  """A transformers-5 SiglipVisionModel with its pooling head, saved in two shards."""
  torch.manual_seed(0)
  model = perturbed(SiglipVisionModel(SiglipVisionConfig(**VISION)), seed=1)
  folder = tmp_path_factory.mktemp("hf") / "siglip"
  model.save_pretrained(folder, max_shard_size="40KB")
  assert (folder / "model.safetensors.index.json").is_file()
  return folder, model


def test_siglip_folder_converts_loads_and_round_trips(siglip_folder, tmp_path):
  folder, model = siglip_folder
  config = dispatch.hf_to_jax(folder, tmp_path / "ckpt", progress=False, kind="siglip")
  assert (config.vision.num_layers, config.vision.feature_layer, config.vision.param_dtype) == (2, -1, "float32")
  loaded_config, tower = mvlad_jax.load_checkpoint(tmp_path / "ckpt")
  assert loaded_config.vision == config.vision
  pixels = np.random.default_rng(0).uniform(-1, 1, (2, 30, 30, 3)).astype(np.float32)
  with torch.no_grad():
    want = model(torch.from_numpy(pixels).permute(0, 3, 1, 2)).last_hidden_state.numpy()
  got = np.asarray(tower(pixels))
  assert got.shape == want.shape == (2, 9, 32)
  assert np.abs(got - want).max() < 1e-4
  # A fresh process that never imported the converters loads it too (the kind is known to mvlad_jax.checkpoint).
  np.save(tmp_path / "pixels.npy", pixels)
  script = ("import sys, numpy as np, mvlad_jax; _, t = mvlad_jax.load_checkpoint(sys.argv[1]); "
            "np.save(sys.argv[3], np.asarray(t(np.load(sys.argv[2]))))")
  subprocess.run([sys.executable, "-c", script, str(tmp_path / "ckpt"), str(tmp_path / "pixels.npy"),
                  str(tmp_path / "fresh.npy")], check=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
  np.testing.assert_array_equal(np.load(tmp_path / "fresh.npy"), got)

  dispatch.jax_to_hf(tmp_path / "ckpt", tmp_path / "back", progress=False)
  original, back = all_tensors(folder), all_tensors(tmp_path / "back")
  assert sorted(back) == sorted(original)  # the pooling head is carried through
  for key, value in original.items():
    assert back[key].dtype == value.dtype and back[key].shape == value.shape, key
    assert back[key].tobytes() == value.tobytes(), key
  reloaded = SiglipVisionModel.from_pretrained(tmp_path / "back").eval()
  with torch.no_grad():
    again = reloaded(torch.from_numpy(pixels).permute(0, 3, 1, 2))
    pooled = model(torch.from_numpy(pixels).permute(0, 3, 1, 2)).pooler_output
  np.testing.assert_array_equal(again.last_hidden_state.numpy(), want)
  np.testing.assert_array_equal(again.pooler_output.numpy(), pooled.numpy())


def test_siglip_model_folder_keeps_the_vision_tower_only(tmp_path):
  torch.manual_seed(2)
  text = dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2, vocab_size=50,
              bos_token_id=0, eos_token_id=1, pad_token_id=1)
  model = SiglipModel(SiglipConfig(vision_config=dict(VISION, vision_use_head=False), text_config=text))
  model = perturbed(model, seed=3)
  model.save_pretrained(tmp_path / "hf")
  assert any(k.startswith("text_model.") for k in all_tensors(tmp_path / "hf"))
  dispatch.hf_to_jax(tmp_path / "hf", tmp_path / "ckpt", progress=False, kind="siglip")
  _, tower = mvlad_jax.load_checkpoint(tmp_path / "ckpt")
  pixels = np.random.default_rng(1).uniform(-1, 1, (1, 30, 30, 3)).astype(np.float32)
  with torch.no_grad():
    want = model.vision_model(torch.from_numpy(pixels).permute(0, 3, 1, 2)).last_hidden_state.numpy()
  assert np.abs(np.asarray(tower(pixels)) - want).max() < 1e-4
  dispatch.jax_to_hf(tmp_path / "ckpt", tmp_path / "back", progress=False)
  original = all_tensors(tmp_path / "hf")
  back = all_tensors(tmp_path / "back")
  assert sorted("vision_model." + k for k in back) == sorted(k for k in original if k.startswith("vision_model."))
  for key, value in back.items():
    assert value.tobytes() == original["vision_model." + key].tobytes(), key


def test_bfloat16_folder_round_trips_bit_identical(tmp_path):
  torch.manual_seed(4)
  model = perturbed(SiglipVisionModel(SiglipVisionConfig(**VISION, vision_use_head=False)), 5).to(torch.bfloat16)
  model.save_pretrained(tmp_path / "hf")
  config = dispatch.hf_to_jax(tmp_path / "hf", tmp_path / "ckpt", progress=False, kind="siglip")
  assert (config.vision.param_dtype, config.vision.compute_dtype) == ("bfloat16", "bfloat16")
  dispatch.jax_to_hf(tmp_path / "ckpt", tmp_path / "back", progress=False)
  original, back = all_tensors(tmp_path / "hf"), all_tensors(tmp_path / "back")
  assert sorted(back) == sorted(original)
  for key, value in original.items():
    assert str(back[key].dtype) == "bfloat16" and back[key].tobytes() == value.tobytes(), key
  assert json.loads((tmp_path / "back" / "config.json").read_text())["vision_use_head"] is False


def _single_file_folder(tmp_path, name="hf"):
  torch.manual_seed(6)
  model = SiglipVisionModel(SiglipVisionConfig(**VISION, vision_use_head=False))
  model.save_pretrained(tmp_path / name)
  return tmp_path / name


@pytest.mark.parametrize("damage,message", [
    ("drop", "missing tensor 'encoder.layers.1.mlp.fc2.bias'"),
    ("shape", "'encoder.layers.0.self_attn.q_proj.weight' has shape"),
    ("stray", "unexpected tensor 'extra.weight'"),
    ("layers", "num_hidden_layers 3"),
])
def test_bad_folders_are_refused_without_output(tmp_path, damage, message):
  folder = _single_file_folder(tmp_path)
  tensors = load_file(folder / "model.safetensors")
  if damage == "drop":
    del tensors["encoder.layers.1.mlp.fc2.bias"]
  elif damage == "shape":
    tensors["encoder.layers.0.self_attn.q_proj.weight"] = np.zeros((32, 16), np.float32)
  elif damage == "stray":
    tensors["extra.weight"] = np.zeros((2,), np.float32)
  else:
    config = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps(dict(config, num_hidden_layers=3)))
  save_file(tensors, folder / "model.safetensors")
  with pytest.raises(CheckpointError, match=message.replace("(", r"\(")):
    dispatch.hf_to_jax(folder, tmp_path / "ckpt", progress=False, kind="siglip")
  assert not (tmp_path / "ckpt").exists()
  assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ckpt")]


def test_dispatch_converts_vision_folders_and_leaves_others(tmp_path, siglip_folder):
  assert dispatch.detect(siglip_folder[0]) == "siglip"
  assert dispatch.hf_to_jax(siglip_folder[0], tmp_path / "ckpt", progress=False).vision.num_layers == 2
  dispatch.jax_to_hf(tmp_path / "ckpt", tmp_path / "back", progress=False)
  assert (tmp_path / "back" / "model.safetensors").is_file()
  folder = tmp_path / "llada_like"
  folder.mkdir()
  save_file({"model.embed_tokens.weight": np.zeros((4, 2), np.float32)}, folder / "model.safetensors")
  assert dispatch.detect(folder) == "llada"  # not a vision folder: it goes to the LLaDA converter
  with pytest.raises(CheckpointError, match="config.json"):
    dispatch.hf_to_jax(folder, tmp_path / "other", progress=False)
  assert not (tmp_path / "other").exists()


# ----------------------------------------------------------------------------------------------------------------------
# LLaDA-V: llama-style backbone + SigLIP tower (last layer dropped) + mlp2x_gelu projector in one folder


@pytest.fixture(scope="module")
def llada_v_folder(tmp_path_factory):
  from transformers import LlamaConfig, LlamaForCausalLM

  torch.manual_seed(7)
  llama = LlamaForCausalLM(LlamaConfig(hidden_size=16, intermediate_size=24, num_hidden_layers=2,
                                       num_attention_heads=2, num_key_value_heads=2, vocab_size=40,
                                       max_position_embeddings=64, tie_word_embeddings=False))
  tower = perturbed(SiglipVisionModel(SiglipVisionConfig(**dict(VISION, num_hidden_layers=3), vision_use_head=False)),
                    seed=8)
  projector = perturbed(torch.nn.Sequential(torch.nn.Linear(32, 20), torch.nn.GELU(), torch.nn.Linear(20, 16)), 9)
  tensors = {k: v.detach().numpy().copy() for k, v in llama.state_dict().items()}
  # LLaDA-V drops SigLIP's last layer: only layers 0 and 1 are stored.
  tensors.update({"model.vision_tower.vision_tower.vision_model." + k: v.detach().numpy().copy()
                  for k, v in tower.state_dict().items() if not k.startswith("encoder.layers.2.")})
  tensors.update({"model.mm_projector." + k: v.detach().numpy().copy() for k, v in projector.state_dict().items()})
  tensors["model.image_newline"] = np.random.default_rng(0).normal(size=16).astype(np.float32)
  folder = tmp_path_factory.mktemp("hf") / "llada_v"
  folder.mkdir()
  save_file(tensors, folder / "model.safetensors")
  config = {"architectures": ["LLaDAModelLM"], "model_type": "llada", "hidden_size": 16, "intermediate_size": 24,
            "num_hidden_layers": 2, "num_attention_heads": 2, "num_key_value_heads": 2, "vocab_size": 40,
            "max_position_embeddings": 64, "rms_norm_eps": 1e-5, "rope_theta": 10000.0, "hidden_act": "silu",
            "tie_word_embeddings": False, "attention_bias": False, "torch_dtype": "float32",
            "mm_projector_type": "mlp2x_gelu", "mm_hidden_size": 32,
            "vision_config": dict(VISION, num_hidden_layers=2, model_type="siglip_vision_model")}
  (folder / "config.json").write_text(json.dumps(config))
  return folder, tower, projector, tensors


def test_llada_v_folder_converts_to_one_mvlad_checkpoint(llada_v_folder, tmp_path):
  from mvlad_jax.convert import llada_v

  folder, tower, projector, tensors = llada_v_folder
  assert dispatch.detect(folder) == "llada_v"
  config = dispatch.hf_to_jax(folder, tmp_path / "ckpt", progress=False, kind="llada_v")
  assert (config.vision.num_layers, config.vision.feature_layer, config.model.num_layers) == (2, 2, 2)
  assert (config.vision.projector_hidden_size, config.model.d_model) == (20, 16)
  _, model = mvlad_jax.load_checkpoint(tmp_path / "ckpt")
  np.testing.assert_array_equal(np.asarray(model.backbone.text_embed[...]), tensors["model.embed_tokens.weight"])
  # Vision tokens = LLaDA-V's features (hidden_states[2] of the 3-layer SigLIP: the stored layers, no post-LN),
  # ceil-mode 2x2 pooling, its projector, + our camera rows.
  cams = len(config.vision.cameras)
  images = np.random.default_rng(3).uniform(-1, 1, (1, cams, 30, 30, 3)).astype(np.float32)
  with torch.no_grad():
    feats = tower(torch.from_numpy(images[0]).permute(0, 3, 1, 2), output_hidden_states=True).hidden_states[2]
    grid = feats.reshape(cams, 3, 3, 32).permute(0, 3, 1, 2)
    pooled = torch.nn.functional.avg_pool2d(grid, 2, 2, ceil_mode=True).permute(0, 2, 3, 1)
    want = projector(pooled.reshape(cams, 4, 32)).numpy() + np.asarray(model.vision.camera_embed[...])[:, None]
  got = np.asarray(model.vision(images))
  assert got.shape == (1, cams * 4, 16)
  assert np.abs(got[0] - want.reshape(cams * 4, 16)).max() < 1e-4

  dispatch.jax_to_hf(tmp_path / "ckpt", tmp_path / "back", max_shard_bytes=20_000, progress=False)
  assert (tmp_path / "back" / "model.safetensors.index.json").is_file()
  back = all_tensors(tmp_path / "back")
  assert sorted(set(back) - set(tensors)) == [llada_v.CAMERA_EMBED_KEY]
  for key, value in tensors.items():
    assert back[key].tobytes() == value.tobytes(), key
  # Our export converts again to the same checkpoint (camera rows included).
  again = dispatch.hf_to_jax(tmp_path / "back", tmp_path / "again", progress=False, kind="llada_v")
  assert again.vision == config.vision and again.model == config.model
  _, model2 = mvlad_jax.load_checkpoint(tmp_path / "again")
  np.testing.assert_array_equal(np.asarray(model2.vision.camera_embed[...]), np.asarray(model.vision.camera_embed[...]))


def test_llada_v_missing_tensor_is_refused(llada_v_folder, tmp_path):
  from mvlad_jax.convert import llada_v

  folder, _, _, tensors = llada_v_folder
  bad = dict(tensors)
  del bad["model.layers.1.mlp.up_proj.weight"]
  (tmp_path / "hf").mkdir()
  save_file(bad, tmp_path / "hf" / "model.safetensors")
  (tmp_path / "hf" / "config.json").write_text((folder / "config.json").read_text())
  with pytest.raises(CheckpointError, match="model.layers.1.mlp.up_proj.weight"):
    dispatch.hf_to_jax(tmp_path / "hf", tmp_path / "ckpt", progress=False, kind="llada_v")
  assert not (tmp_path / "ckpt").exists()


def test_convert_cli_handles_vision_folders(siglip_folder, tmp_path, capsys):
  from mvlad_jax import cli

  ckpt, back = str(tmp_path / "ckpt"), str(tmp_path / "back")
  assert cli.main(["convert", "hf-to-jax", "--hf-dir", str(siglip_folder[0]), "--out", ckpt, "--quiet"]) == 0
  assert cli.main(["convert", "jax-to-hf", "--checkpoint", ckpt, "--out", back, "--quiet"]) == 0
  assert sorted(all_tensors(tmp_path / "back")) == sorted(all_tensors(siglip_folder[0]))
  broken = tmp_path / "broken"
  broken.mkdir()
  tensors = all_tensors(siglip_folder[0])
  del tensors["post_layernorm.bias"]
  save_file(tensors, broken / "model.safetensors")
  (broken / "config.json").write_text((siglip_folder[0] / "config.json").read_text())
  capsys.readouterr()
  assert cli.main(["convert", "hf-to-jax", "--hf-dir", str(broken), "--out", str(tmp_path / "no"), "--quiet"]) == 2
  error = capsys.readouterr().err.strip()
  assert error.count("\n") == 0 and "missing tensor 'post_layernorm.bias'" in error
  assert not (tmp_path / "no").exists()


def test_trained_mvlad_with_lora_and_action_rows_exports_as_llada_v(tmp_path):
  """A tiny MVLAD (LoRA on, 64 action rows, 6 cameras) saved as a checkpoint -> LLaDA-V folder -> MVLAD again: the
  same vision tokens and the same merged backbone logits."""
  import jax
  import jax.numpy as jnp
  from flax import nnx

  from mvlad_jax.checkpoint import save_checkpoint
  from mvlad_jax.config import load_config
  from mvlad_jax.convert import llada_v
  from mvlad_jax.models.mvlad import MVLAD

  config = load_config(Path(__file__).resolve().parents[2] / "configs" / "tiny.py")
  model = MVLAD(config, rngs=nnx.Rngs(0))
  lora_b = [v for p, v in nnx.to_flat_state(nnx.state(model)) if p[-1] == "lora_b"]
  assert lora_b
  for variable in lora_b:  # adapters away from their zero init, so merging matters
    variable[...] = 0.05 * jax.random.normal(jax.random.key(1), variable[...].shape, variable[...].dtype)
  save_checkpoint(tmp_path / "ckpt", config, model, kind="mvlad")
  dispatch.jax_to_hf(tmp_path / "ckpt", tmp_path / "hf", progress=False)
  hf = json.loads((tmp_path / "hf" / "config.json").read_text())
  assert hf["mvlad_extra_vocab_size"] == 64 and hf["vocab_size"] == 512 + 64
  again = dispatch.hf_to_jax(tmp_path / "hf", tmp_path / "again", progress=False, kind="llada_v")
  assert again.vision.cameras == config.vision.cameras and again.model.extra_vocab_size == 64
  _, restored = mvlad_jax.load_checkpoint(tmp_path / "again")
  images = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (1, 6, 64, 64, 3)).astype(np.float32))
  np.testing.assert_allclose(np.asarray(restored.vision(images)), np.asarray(model.vision(images)), atol=1e-5)
  tokens = jnp.asarray([[0, 5, 9, 512 + 3, 512 + 60, 1]], jnp.int32)
  np.testing.assert_allclose(np.asarray(restored.backbone(tokens)), np.asarray(model.backbone(tokens)), atol=1e-4)
