"""The one driver `mvlad convert` calls: a Hugging Face folder or our checkpoint -> the converter of its kind.

A converter module (llada, siglip, llada_v) is its mapping tables plus ``KIND``, ``plan(hf_dir)`` (checks a folder,
returns an engine.ImportPlan) and ``export_plan(source)`` (steps, config.json, dtype); the engine runs either.
HF folders are told apart by their keys (``detect``): a SigLIP tower under LLaDA-V's prefix is "llada_v", under any
other known prefix "siglip", otherwise a LLaDA backbone layout (mapping.LAYOUTS) is "llada". Checkpoints are told
apart by the kind checkpoint.json records ("llada", "siglip", "mvlad" = LLaDA-V).

`mvlad convert export --workdir W --out CKPT` (``export_workdir``): a training run's weights as a model checkpoint
folder. The step's parameters (latest, or ``--step``) become an "mvlad" checkpoint (mvlad_jax.checkpoint format)
with the run's config: loadable with ``mvlad_jax.load_checkpoint`` and convertible to Hugging Face with ``mvlad
convert jax-to-hf``. With ``--merge-lora`` every adapter is folded into its kernel first and the stored config says
lora.enabled = false: plain weights that compute what the adapted model computes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from mvlad_jax import checkpoint
from mvlad_jax.config import Config, read_config_json
from mvlad_jax.convert import engine, llada, llada_v, mapping, siglip
from mvlad_jax.errors import CheckpointError

HF_KINDS = {"llada": llada, "siglip": siglip, "llada_v": llada_v}
CHECKPOINT_KINDS = {llada.KIND: llada, siglip.KIND: siglip, llada_v.KIND: llada_v}


def detect(hf_dir: str | Path) -> str | None:
  """"llada_v", "siglip" or "llada" for the weights in ``hf_dir``, or None when no known key is there."""
  keys = set(engine.tensor_table(Path(hf_dir)))
  prefix = siglip.detect_tower_prefix(keys)
  if prefix is not None:
    return "llada_v" if prefix == siglip.LLADA_V_TOWER_PREFIX else "siglip"
  return "llada" if mapping.detect_layout(keys) else None


def hf_to_jax(hf_dir: str | Path, out: str | Path, progress: bool = True, kind: str | None = None) -> Config:
  """Converts ``hf_dir`` (as ``kind``, default: detected) to our checkpoint at ``out``; returns its config.
  An unknown folder goes to the LLaDA converter, whose error lists the keys it looks for."""
  hf_dir = engine.hf_folder(hf_dir)
  converter = HF_KINDS[kind or detect(hf_dir) or "llada"]
  return engine.import_folder(converter.plan(hf_dir), out, str(hf_dir), progress)


def jax_to_hf(checkpoint_dir: str | Path, out: str | Path, max_shard_bytes: int = engine.DEFAULT_SHARD_BYTES,
              progress: bool = True) -> None:
  """Writes our checkpoint as the Hugging Face folder of its kind at ``out``."""
  config, kind = checkpoint.read_meta(Path(checkpoint_dir))  # one of checkpoint.KINDS: each has its exporter
  source = engine.Source(Path(checkpoint_dir), config, kind)
  steps, hf_config, dtype = CHECKPOINT_KINDS[kind].export_plan(source)
  engine.export_checkpoint(source, out, steps, hf_config, dtype, max_shard_bytes, progress)


def summary(kind: str, config: Config) -> str:
  """What `mvlad convert hf-to-jax` prints about the checkpoint it wrote."""
  m = config.model
  if kind != "llada":
    return config.name
  return (f"{m.num_layers} layers, d_model {m.d_model}, vocab {m.vocab_size}"
          f"{f' + {m.extra_vocab_size} extra' if m.extra_vocab_size else ''}, {m.param_dtype}")


def export_workdir(workdir: str | Path, out: str | Path, *, step: int | None = None, merge_lora: bool = False) -> int:
  """Writes ``out`` from ``workdir``'s checkpoint at ``step`` (default latest); returns the step exported."""
  import jax

  from mvlad_jax.checkpoint import save_checkpoint
  from mvlad_jax.config import MeshConfig
  from mvlad_jax.evaluate.model_loading import load_training_step
  from mvlad_jax.models.lora import merge_lora as merge
  from mvlad_jax.sharding import activate, make_mesh

  workdir = Path(workdir)
  if not (workdir / "config.json").is_file() or not (workdir / "checkpoints").is_dir():
    raise CheckpointError(f"{workdir}: not a training workdir (needs config.json and checkpoints/)")
  config = read_config_json(workdir / "config.json")
  if step is not None and not (workdir / "checkpoints" / str(step)).is_dir():
    raise CheckpointError(f"{workdir}/checkpoints has no step {step}")
  mesh = make_mesh(MeshConfig(shape=(1, 1, 1)), jax.local_devices()[:1])
  with activate(mesh, config.mesh.logical_axis_rules):
    model, step = load_training_step(workdir, step, config, mesh)
    if merge_lora:
      merge(model)
      config = dataclasses.replace(config, lora=dataclasses.replace(config.lora, enabled=False))
    save_checkpoint(out, config, model, kind="mvlad")
  return step
