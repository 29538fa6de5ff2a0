"""The converter's jax-free LLaDA parameter table (mapping.llada_params) is exactly what the model builds
(nnx.eval_shape of models.llada.LLaDA): every path, shape and dtype, with and without LoRA and action rows."""

import dataclasses

import numpy as np
import pytest
from flax import nnx

from mvlad_jax import checkpoint
from mvlad_jax.config import Config, LLaDAConfig, LoRAConfig
from mvlad_jax.convert.mapping import llada_params

GQA = LLaDAConfig(vocab_size=64, d_model=32, num_layers=3, num_heads=4, num_kv_heads=2, mlp_hidden_size=48,
                  param_dtype="bfloat16")


@pytest.mark.parametrize("model, lora", [
    (GQA, LoRAConfig(enabled=False)),
    (dataclasses.replace(GQA, extra_vocab_size=5, param_dtype="float32"), LoRAConfig(enabled=False)),
    (dataclasses.replace(GQA, extra_vocab_size=3), LoRAConfig(enabled=True, rank=4)),
    (GQA, LoRAConfig(enabled=True, rank=2, targets=("q_proj", "ff_out"), dtype="bfloat16")),
])
def test_table_is_the_models_parameters(model, lora):
  built = checkpoint.abstract_model(Config(name="t", model=model, lora=lora), "llada")
  want = {"/".join(map(str, p)): (tuple(v.shape), np.dtype(v.dtype).name)
          for p, v in nnx.to_flat_state(nnx.state(built, nnx.Param))}
  assert {path: (p.shape, p.dtype) for path, p in llada_params(model, lora).items()} == want
