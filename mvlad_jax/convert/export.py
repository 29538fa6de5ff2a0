"""`mvlad convert export --workdir W --out CKPT`: a training run's weights as a model checkpoint folder.

The step's parameters (latest, or ``--step``) become an "mvlad" checkpoint (mvlad_jax.checkpoint format) with the
run's config: loadable with ``mvlad_jax.load_checkpoint`` and convertible to Hugging Face with ``mvlad convert
jax-to-hf``. With ``--merge-lora`` every adapter is folded into its kernel first and the stored config says
lora.enabled = false: plain weights that compute what the adapted model computes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from mvlad_jax.config import read_config_json
from mvlad_jax.errors import CheckpointError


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
