"""HF <-> ours conversion: logits against transformers' Llama, bit-exact round trips, the real 8B indexes."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import mvlad_jax
from mvlad_jax import cli
from mvlad_jax.checkpoint import save_checkpoint
from mvlad_jax.config import Config, LLaDAConfig, LoRAConfig
from mvlad_jax.convert import mapping
from mvlad_jax.convert.dispatch import hf_to_jax, jax_to_hf
from mvlad_jax.convert.hf_config import llada_config_from_hf
from mvlad_jax.models.llada import LLaDA

from tests.helpers.hf import llada_key, read_tensors, reference_logits, torch_reference, write_hf_folder


@pytest.fixture(scope="module")
def reference():
  return torch_reference(seed=0)


@pytest.fixture(scope="module")
def ids():
  return np.random.default_rng(0).integers(0, 80, size=(2, 9)).astype(np.int32)


@pytest.mark.parametrize("layout,shards", [("llada", 3), ("llama", 1)])
def test_converted_fp32_logits_match_transformers(tmp_path, reference, ids, layout, shards):
  hf = write_hf_folder(reference, tmp_path / "hf", layout, "float32", shards=shards)
  assert (hf / "model.safetensors.index.json").exists() == (shards > 1)
  assert cli.main(["convert", "hf-to-jax", "--hf-dir", str(hf), "--out", str(tmp_path / "ck"), "--quiet"]) == 0
  config, model = mvlad_jax.load_checkpoint(tmp_path / "ck")
  assert config.model.num_layers == 2 and config.model.param_dtype == "float32"
  want = reference_logits(reference, ids)
  np.testing.assert_allclose(np.asarray(model(jnp.asarray(ids))), want, atol=1e-4, rtol=0)
  # Padding: real tokens followed by pads give the logits of the unpadded sequence.
  mask = np.ones_like(ids, bool)
  mask[0, 5:] = False
  padded = np.asarray(model(jnp.asarray(ids), jnp.asarray(mask)))
  np.testing.assert_allclose(padded[0, :5], reference_logits(reference, ids[:1, :5])[0], atol=1e-4, rtol=0)


def test_bf16_checkpoint_converts_exactly_and_stays_close(tmp_path, reference, ids):
  hf = write_hf_folder(reference, tmp_path / "hf", "llada", "bfloat16", shards=2)
  hf_to_jax(hf, tmp_path / "ck", progress=False)
  config, model = mvlad_jax.load_checkpoint(tmp_path / "ck")
  assert config.model.param_dtype == "bfloat16" and model.layers.q_proj.kernel[...].dtype == jnp.bfloat16
  want = reference_logits(reference, ids)
  ours = np.asarray(model(jnp.asarray(ids)))
  assert np.abs(ours - want).max() < 0.05 * np.abs(want).max()
  # HF -> ours -> HF is bit-identical.
  jax_to_hf(tmp_path / "ck", tmp_path / "back", max_shard_bytes=40_000, progress=False)
  assert (tmp_path / "back" / "model.safetensors.index.json").exists()
  assert_same_tensors(read_tensors(hf), read_tensors(tmp_path / "back"))


def test_round_trips_are_bit_identical_and_llama_layout_exports_as_llada(tmp_path, reference):
  llada = write_hf_folder(reference, tmp_path / "a", "llada", "float32")
  hf_to_jax(llada, tmp_path / "ck", progress=False)
  jax_to_hf(tmp_path / "ck", tmp_path / "a2", progress=False)
  assert_same_tensors(read_tensors(llada), read_tensors(tmp_path / "a2"))
  exported = json.loads((tmp_path / "a2" / "config.json").read_text())
  original = json.loads((llada / "config.json").read_text())
  for key in ("d_model", "n_layers", "n_heads", "n_kv_heads", "mlp_hidden_size", "embedding_size", "rope_theta",
              "rms_norm_eps", "mask_token_id", "eos_token_id", "torch_dtype", "block_type", "weight_tying"):
    assert exported[key] == original[key], key
  assert exported["auto_map"]["AutoModel"] == "modeling_llada.LLaDAModelLM"
  # The llama-style layout reads into the same parameters and exports under the original names.
  llama = write_hf_folder(reference, tmp_path / "b", "llama", "float32", shards=2)
  hf_to_jax(llama, tmp_path / "ck2", progress=False)
  jax_to_hf(tmp_path / "ck2", tmp_path / "b2", progress=False)
  renamed = {llada_key(k): v for k, v in read_tensors(llama).items()}
  assert_same_tensors(renamed, read_tensors(tmp_path / "b2"))


def test_export_merges_lora_and_keeps_extra_rows(tmp_path):
  config = Config(model=LLaDAConfig(vocab_size=64, d_model=32, num_layers=2, num_heads=4, num_kv_heads=4,
                                    mlp_hidden_size=48, extra_vocab_size=6, param_dtype="float32",
                                    compute_dtype="float32", remat="none", mask_token_id=3, eos_token_id=1,
                                    bos_token_id=0),
                  lora=LoRAConfig(enabled=True, rank=4, alpha=8.0))
  model = LLaDA(config.model, config.lora, rngs=nnx.Rngs(0))
  model.layers.q_proj.lora_b[...] = 0.5 * jnp.ones_like(model.layers.q_proj.lora_b[...])
  ids = jnp.array([[5, 64, 69, 2, 7]], jnp.int32)
  want = np.asarray(model(ids))
  save_checkpoint(tmp_path / "ck", config, model)
  jax_to_hf(tmp_path / "ck", tmp_path / "hf", progress=False)
  hf_config = json.loads((tmp_path / "hf" / "config.json").read_text())
  assert hf_config["embedding_size"] == 70
  hf_to_jax(tmp_path / "hf", tmp_path / "ck2", progress=False)
  back_config, back = mvlad_jax.load_checkpoint(tmp_path / "ck2")
  assert back_config.model.vocab_size == 64 and back_config.model.extra_vocab_size == 6
  assert not back_config.lora.enabled
  np.testing.assert_allclose(np.asarray(back(ids)), want, atol=1e-5)


def test_real_llada_indexes_match_the_mapping_for_the_8b_config(shared_data):
  for folder, max_length in (("reasoning-diffusion/LLaDA-8B-Instruct", 4096),
                             ("LLaDA-V/train/llada_v_prepare/files", 16384)):
    root = shared_data / folder
    keys = set(json.loads((root / "model.safetensors.index.json").read_text())["weight_map"])
    layout = mapping.detect_layout(keys)
    model_config, extra = llada_config_from_hf(json.loads((root / "config.json").read_text()), layout, folder)
    assert extra == 0
    assert model_config == LLaDAConfig(compute_dtype="bfloat16", max_sequence_length=max_length)
    expected = {key for table in mapping.LAYOUTS[layout] for _, _, key in table.hf_keys(model_config.num_layers)}
    assert keys == expected, folder


def assert_same_tensors(a: dict, b: dict) -> None:
  assert sorted(a) == sorted(b)
  for key in a:
    assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
    assert a[key].tobytes() == b[key].tobytes(), key
