"""Hugging Face LLaDA folders <-> our "llada" checkpoint (the backbone alone), through mvlad_jax.convert.engine.

Import reads config.json and safetensors (sharded with model.safetensors.index.json, or a single model.safetensors)
in either layout of mapping.LAYOUTS ("llada": GSAI-ML/LLaDA-8B-Instruct's own names; "llama": LLaDA-V's renaming).
Every check happens before anything is written: the index names only files that exist and keys those files hold;
the keys are exactly the layout's; each tensor's shape follows from config.json and its dtype is config.json's
torch_dtype. Export writes the original "llada" layout with LLaDA's own config.json (loadable by its modeling
code), LoRA merged; extra (action) rows are appended to wte / ff_out in the base dtype and counted by
hf_config.EXTRA_VOCAB_KEY, so importing splits them off again.
"""

from __future__ import annotations

from pathlib import Path

from mvlad_jax.config import Config, LLaDAConfig, LoRAConfig
from mvlad_jax.convert import engine, mapping
from mvlad_jax.convert.hf_config import hf_config_from_llada, llada_config_from_hf, read_hf_config
from mvlad_jax.errors import CheckpointError

KIND = "llada"
EXPORT_LAYOUT = "llada"


def extra_rows(model: LLaDAConfig, prefix: str = "") -> dict[str, str]:
  """Our parameter -> the one holding its extra rows, when the model has extra (action) rows."""
  if not model.extra_vocab_size:
    return {}
  return {prefix + path: prefix + extra for path, extra in mapping.EXTRA_ROWS.items()}


def plan(hf_dir: Path) -> engine.ImportPlan:
  """Checks a LLaDA folder; returns what to write."""
  hf_config = read_hf_config(engine.hf_folder(hf_dir))
  tensors = engine.tensor_table(hf_dir)
  layout = mapping.detect_layout(set(tensors))
  if layout is None:
    known = ", ".join(tables[0].detect for tables in mapping.LAYOUTS.values() if tables)
    raise CheckpointError(f"{hf_dir}: unknown layout (none of the keys {known} is present)")
  model, _ = llada_config_from_hf(hf_config, layout, str(hf_dir / "config.json"))
  config = Config(name=f"converted-{hf_dir.name}", model=model, lora=LoRAConfig(enabled=False))
  tables = [(table, model.num_layers) for table in mapping.LAYOUTS[layout]]
  expected = {key for table, n in tables for _, _, key in table.hf_keys(n)}
  engine.check_keys(tensors, expected, str(hf_dir),
                    note=f", layout {layout}; config.json says {model.num_layers} layers")
  engine.check_dtypes(tensors, tensors, model.param_dtype)
  ours = engine.abstract_params(config, KIND)
  steps = engine.plan(tables, ours, str(hf_dir), tensors, extra_rows(model))
  return engine.ImportPlan(config, KIND, steps, tensors, ours)


def export_plan(source: engine.Source) -> tuple[list[engine.Step], dict, str]:
  """(steps, config.json, dtype) of the original LLaDA layout for a "llada" checkpoint."""
  model = source.config.model
  steps = engine.plan([(t, model.num_layers) for t in mapping.LAYOUTS[EXPORT_LAYOUT]], source.params,
                      str(source.dir), extra=extra_rows(model))
  return steps, hf_config_from_llada(model, model.param_dtype), model.param_dtype
