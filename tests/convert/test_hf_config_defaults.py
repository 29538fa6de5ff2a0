"""A config.json that leaves out a field whose default differs between LLaDA-8B and the official modeling code is
refused with one line naming it (issue 13 item 10): filling in LLaDA-8B's value would silently build another model
than LLaDA's own code builds from the same file (no rope_theta: 5e5 here, 1e4 there; no layer_norm_type: RMSNorm
here, LayerNorm there; no weight_tying: untied here, tied there)."""

import pytest

from mvlad_jax.config import LLaDAConfig
from mvlad_jax.convert.hf_config import hf_config_from_llada, llada_config_from_hf
from mvlad_jax.errors import CheckpointError

LLADA_KEYS = ("rope_theta", "layer_norm_type", "weight_tying", "include_bias", "block_type", "activation_type", "rope")


def _llada_json() -> dict:
  return hf_config_from_llada(LLaDAConfig(), "bfloat16")


def _llama_json() -> dict:
  return {"hidden_size": 4096, "num_hidden_layers": 32, "num_attention_heads": 32, "num_key_value_heads": 32,
          "intermediate_size": 12288, "vocab_size": 126464, "max_position_embeddings": 4096, "rms_norm_eps": 1e-5,
          "rope_theta": 500000.0, "hidden_act": "silu", "tie_word_embeddings": False, "torch_dtype": "bfloat16"}


def test_complete_files_convert_to_llada_8b():
  assert llada_config_from_hf(_llada_json(), "llada", "x")[0] == LLaDAConfig()
  assert llada_config_from_hf(_llama_json(), "llama", "x")[0] == LLaDAConfig()


@pytest.mark.parametrize("key", LLADA_KEYS)
def test_missing_field_with_a_different_official_default_is_refused(key):
  hf = _llada_json()
  del hf[key]
  with pytest.raises(CheckpointError, match=f"config.json has no '{key}'") as info:
    llada_config_from_hf(hf, "llada", "/m/config.json")
  assert "\n" not in str(info.value) and str(info.value).startswith("/m/config.json: ")


@pytest.mark.parametrize("key", ["rope_theta", "rms_norm_eps"])
def test_llama_layout_missing_field_is_refused(key):
  hf = _llama_json()
  del hf[key]
  with pytest.raises(CheckpointError, match=f"no '{key}'"):
    llada_config_from_hf(hf, "llama", "x")


def test_rope_theta_in_rope_parameters_counts():
  hf = _llama_json()
  del hf["rope_theta"]
  hf["rope_parameters"] = {"rope_type": "default", "rope_theta": 500000.0}
  assert llada_config_from_hf(hf, "llama", "x")[0].rope_theta == 500000.0
