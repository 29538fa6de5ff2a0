"""`mvlad train --config FILE --dry-run [--json] [--target T] [--devices N]`: what a run will do, without training.

Reports the samples by kind and the stage-2 mix (train.loop.sample_mix, the same selection the run reads), steps per
epoch and in total (train.loop.total_steps: epochs over drive keyframes), tokens per step by modality, parameters by
group (trainable or frozen, the dtype the train state holds them in, the dtype of their AdamW moments), the forward
passes the decoder gives the actions (diffusion.decode.action_step_budget), and, from the AOT compile of the real step
on N devices of the target (train.memory_plan.plan, the same code as `mvlad plan-memory`): per-device memory, FLOPs
per step from XLA's cost analysis and the estimated time per step and in total at a stated fraction of a stated peak.

It works with no dataset present: the counts (and the step counts that depend on them) are null, with the reason.
A config with data.synth_if_missing gets its synthetic world built in the cache first, so the counts are real.
Nothing is written besides that cache.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from mvlad_jax.config import Config
from mvlad_jax.errors import ConfigError, MvladError
from mvlad_jax.layout import SequenceLayout

DEFAULT_DEVICES = 4  # the paper's 4 x H100; also a valid v5p topology (2x2x1)


def parameter_groups(abstract_state, model_state) -> tuple[dict, dict]:
  """(trainable, frozen): group -> {params, param_dtype, moment_dtype}; ``abstract_state`` is the TrainState of
  ShapeDtypeStructs, ``model_state`` the model's own (declared) parameter dtypes, for the ``declared_dtype`` field."""
  import jax
  import optax

  from mvlad_jax.tree_paths import flatten

  def group(path: str) -> str:
    if "lora_a" in path or "lora_b" in path:
      return "lora"
    for key, label in (("extra_", "action_rows"), ("projector", "projector"), ("camera_embed", "camera_embed")):
      if key in path:
        return label
    return "vision" if path.startswith("vision") else "backbone"

  declared = {key: str(x.dtype) for key, x in flatten(model_state).items()}
  adam = [s for s in jax.tree.leaves(abstract_state.opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
          if isinstance(s, optax.ScaleByAdamState)]
  moments = {key: str(x.dtype) for key, x in flatten(adam[0].mu).items()} if adam else {}
  out: tuple[dict, dict] = ({}, {})
  for index, part in enumerate((abstract_state.params, abstract_state.frozen)):
    for key, leaf in flatten(part).items():
      entry = out[index].setdefault(group(key), {"params": 0, "param_dtype": set(), "moment_dtype": set(),
                                                  "declared_dtype": set()})
      entry["params"] += int(np.prod(leaf.shape))
      entry["param_dtype"].add(str(leaf.dtype))
      entry["declared_dtype"].add(declared.get(key, str(leaf.dtype)))
      if index == 0:
        entry["moment_dtype"].add(moments.get(key, "none"))
  for groups in out:
    for entry in groups.values():
      for field in ("param_dtype", "moment_dtype", "declared_dtype"):
        entry[field] = "+".join(sorted(entry[field])) or None
  return out


def data_counts(config: Config, quiet: bool) -> tuple[Config, dict | None, str | None]:
  """(config with usable data paths, sample_mix or None, why None)."""
  from mvlad_jax.train.loop import sample_mix, train_source
  from mvlad_jax.data.synth import ensure_data

  data = config.data
  prepared = Path(data.prepared_dir) / f"{data.train_split}.store" if data.prepared_dir else None
  if not (prepared and prepared.is_dir()) and not data.synth_if_missing:
    where = data.prepared_dir or "data.prepared_dir is empty"
    return config, None, f"no prepared data ({where}); counts need `mvlad data prepare` output"
  try:
    config = ensure_data(config, quiet=quiet)
    return config, sample_mix(train_source(config)), None
  except MvladError as e:
    return config, None, str(e)


def tokens_per_step(config: Config) -> dict[str, int]:
  from mvlad_jax.models.mvlad import num_vision_tokens

  b, layout = config.train.global_batch_size, SequenceLayout.from_config(config)
  out = {"vision": b * num_vision_tokens(config), "instruction": b * layout.instruction_tokens,
         "action": b * layout.num_actions, "reasoning": b * layout.reasoning_tokens}
  out["total"] = sum(out.values())
  return out


def dry_run(config: Config, *, target: str = "cpu", devices: int = DEFAULT_DEVICES, quiet: bool = True
            ) -> dict[str, Any]:
  """Everything ``mvlad train --dry-run`` prints, as one dict (see the module docstring)."""
  from flax import nnx

  from mvlad_jax.diffusion.decode import action_step_budget
  from mvlad_jax.models.mvlad import MVLAD
  from mvlad_jax.train.loop import total_steps
  from mvlad_jax.sharding import make_mesh
  from mvlad_jax.train.memory_plan import plan, target_devices
  from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
  from mvlad_jax.train.state import abstract_model, abstract_train_state, pure

  config, mix, why = data_counts(config, quiet)
  layout = SequenceLayout.from_config(config)
  batch = config.train.global_batch_size
  result: dict[str, Any] = {"config": config.name, "stage": config.train.stage, "sample_mix": mix}
  if mix is None:
    result["counts_unavailable"] = why
  result["steps_per_epoch"] = mix["drive"] // batch if mix else None
  if config.train.epochs > 0:
    result.update(total_steps=total_steps(config, mix["drive"]) if mix else None, epochs=config.train.epochs)
  else:
    result["total_steps"] = config.train.steps
  result.update(global_batch_size=batch, tokens_per_step=tokens_per_step(config),
                action_decode_steps=action_step_budget(config.decode, layout.num_actions, layout.reasoning_tokens),
                decode={"policy": config.decode.policy, "steps": config.decode.steps,
                        "action_steps": config.decode.action_steps})
  chips = target_devices(target, devices)
  memory = plan(config, chips, target)
  mesh = make_mesh(config.mesh, chips)
  factory = lambda rngs: MVLAD(config, rngs=rngs)  # noqa: E731
  declared = pure(nnx.state(abstract_model(factory, mesh, config.mesh.logical_axis_rules), nnx.Param))
  _, abstract, _ = abstract_train_state(factory, trainable_filter(config), make_optimizer(config.train, 10), mesh,
                                        config.mesh.logical_axis_rules)
  result["trainable"], result["frozen"] = parameter_groups(abstract, declared)
  result.update({key: memory[key] for key in (
      "per_device_bytes", "argument_bytes", "temp_bytes", "output_bytes", "alias_bytes", "step_flops",
      "per_device_step_flops", "per_device_bytes_accessed", "model_step_flops", "estimated_step_seconds",
      "compute_seconds", "memory_seconds", "peak", "peak_flops", "peak_bandwidth", "peak_fraction", "compile_seconds",
      "cost_compile_seconds", "mesh", "sequence_length")})
  result["target"], result["devices"], result["device_kind"] = target, len(mesh.devices.flat), memory["device_kind"]
  steps = result["total_steps"]
  result["estimated_total_hours"] = None if steps is None else steps * memory["estimated_step_seconds"] / 3600
  return result


def format_dry_run(r: dict[str, Any]) -> str:
  gb = lambda n: f"{n / 1e9:.2f} GB"  # noqa: E731
  mix = r["sample_mix"]
  lines = [f"{r['config']} (stage {r['stage']}): dry run, nothing trained"]
  if mix is None:
    lines.append(f"  samples: unknown ({r['counts_unavailable']})")
  else:
    lines.append(f"  samples: {mix['drive']:,} drive keyframes ({mix['nux']:,} with Nu-X reasoning targets), "
                 f"{mix['qa']:,} QA ({100 * mix['qa_fraction']:.1f}% of samples; max_qa_per_keyframe "
                 f"{mix['max_qa_per_keyframe']}); excluded {mix['excluded']}")
  epochs = f" = {r['epochs']} epochs x {r['steps_per_epoch']:,} (over drive keyframes)" \
      if r.get("epochs") and r["steps_per_epoch"] is not None else ""
  total = f"unknown ({r['epochs']} epochs over the drive keyframes)" if r["total_steps"] is None \
      else f"{r['total_steps']:,}"
  lines.append(f"  steps: {total}{epochs}, global batch {r['global_batch_size']}")
  t = r["tokens_per_step"]
  lines.append(f"  tokens/step: {t['total']:,} (vision {t['vision']:,}, instruction {t['instruction']:,}, action "
               f"{t['action']:,}, reasoning {t['reasoning']:,}); sequence {r['sequence_length']}")
  for kind in ("trainable", "frozen"):
    for group, e in sorted(r[kind].items()):
      moments = f", moments {e['moment_dtype']}" if kind == "trainable" else ""
      lines.append(f"  {kind:9s} {group:12s} {e['params']:>15,} params, held in {e['param_dtype']} (model "
                   f"{e['declared_dtype']}){moments}")
  d = r["decode"]
  lines.append(f"  decoding: the actions get {r['action_decode_steps']} forward passes ({d['policy']}, {d['steps']} "
               f"steps, action_steps {d['action_steps']})")
  lines.append(f"  memory: {gb(r['per_device_bytes'])} per device on {r['devices']} x {r['device_kind']} "
               f"({r['target']}), mesh {r['mesh']} (arguments {gb(r['argument_bytes'])}, temporaries "
               f"{gb(r['temp_bytes'])})")
  lines.append(f"  FLOPs/step: {r['step_flops']:.3e} (XLA cost analysis of the compiled step, all devices)")
  hours = "" if r["estimated_total_hours"] is None else f", {r['estimated_total_hours']:.1f} h in total"
  lines.append(f"  time: {r['estimated_step_seconds']:.2f} s/step{hours}, at {100 * r['peak_fraction']:.0f}% of the "
               f"peak of {r['peak']} ({r['peak_flops'] / 1e12:.0f} TFLOP/s bf16, {r['peak_bandwidth'] / 1e12:.2f} "
               "TB/s HBM)")
  return "\n".join(lines)


def main(config: Config, args: argparse.Namespace) -> int:
  from mvlad_jax.train.memory_plan import TARGETS, request_cpu_devices

  target = args.target or "cpu"
  if target not in TARGETS:
    raise ConfigError(f"--target must be one of {', '.join(TARGETS)}, got {target!r}")
  devices = args.devices or DEFAULT_DEVICES
  request_cpu_devices(target, devices)
  result = dry_run(config, target=target, devices=devices, quiet=args.json or args.no_progress)
  print(json.dumps(result) if args.json else format_dry_run(result))
  return 0
