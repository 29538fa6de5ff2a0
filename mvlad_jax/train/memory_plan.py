"""`mvlad plan-memory --config FILE --devices N [--target cpu|tpu-v5p|tpu-v5e|tpu-v6e] [--json] [--no-cost]`.

Compiles the real train step ahead of time for N devices, with abstract state and batch (ShapeDtypeStructs carrying
their NamedShardings: no weight is materialised), and prints XLA's per-device memory analysis: arguments (state +
batch), temporaries, outputs, aliased (donated) bytes and their total. TPU targets compile for real TPU chips through
libtpu's topology description (`pip install ".[tpu]"`), so their figures are the chip's own; the cpu target compiles
for N virtual CPU devices and is an estimate for GPUs (XLA:CPU keeps some bf16 temporaries in fp32 and schedules for
latency, not memory, so it tends to over-estimate).

It also reports the step's FLOPs and bytes accessed from XLA's cost analysis of the compiled program
(mvlad_jax.train.flops.step_cost, which corrects for loops) and the time per step they imply at a stated fraction
of the target chip's peak (flops.step_time_estimate; the cpu target is costed on an H100). `mvlad train --dry-run`
reports the same figures through ``plan``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from mvlad_jax.config import Config, load_config
from mvlad_jax.errors import ConfigError
from mvlad_jax.layout import SequenceLayout

TARGETS = ("cpu", "tpu-v5p", "tpu-v5e", "tpu-v6e")
# Per-chip HBM, to say whether a plan fits (bytes).
HBM_BYTES = {"tpu-v5p": 95 * 2 ** 30, "tpu-v5e": 16 * 2 ** 30, "tpu-v6e": 32 * 2 ** 30}
# Topologies by chip count: v5p counts chips on a 3-D torus, v5e / v6e on a 2-D one.
TOPOLOGIES = {
    "tpu-v5p": {1: "v5p:1x1x1", 2: "v5p:1x2x1", 4: "v5p:2x2x1", 8: "v5p:2x2x2", 16: "v5p:2x2x4", 32: "v5p:2x4x4"},
    "tpu-v5e": {1: "v5e:1x1", 4: "v5e:2x2", 8: "v5e:2x4", 16: "v5e:4x4", 32: "v5e:4x8", 64: "v5e:8x8"},
    "tpu-v6e": {1: "v6e:1x1", 4: "v6e:2x2", 8: "v6e:2x4", 16: "v6e:4x4", 32: "v6e:4x8", 64: "v6e:8x8"},
}


def request_cpu_devices(target: str, count: int) -> None:
  """Checks --devices and, for the cpu target, has JAX start that many CPU devices (call before its backend starts;
  an XLA_FLAGS device count, as the tests set, wins)."""
  if count < 1:
    raise ConfigError(f"--devices must be >= 1, got {count}")
  if target == "cpu" and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    import jax
    jax.config.update("jax_num_cpu_devices", count)


def target_devices(target: str, count: int) -> list:
  """``count`` devices to compile for: virtual CPU devices, or the chips of a TPU topology description."""
  import jax
  if target == "cpu":
    devices = jax.devices("cpu")
    if len(devices) < count:
      raise ConfigError(f"--devices {count}: this process has {len(devices)} CPU devices (start it with "
                        f"XLA_FLAGS=--xla_force_host_platform_device_count={count}; `mvlad plan-memory` does so itself)")
    return devices[:count]
  if count not in TOPOLOGIES[target]:
    raise ConfigError(f"--devices {count} for {target}: supported chip counts are {sorted(TOPOLOGIES[target])}")
  try:
    from jax.experimental import topologies
    topology = topologies.get_topology_desc(platform="tpu", topology_name=TOPOLOGIES[target][count])
  except Exception as e:  # libtpu missing or unable to describe the topology
    raise ConfigError(f"{target}: cannot describe a TPU topology ({type(e).__name__}: {str(e).splitlines()[0]}); "
                      'install the optional extra: pip install ".[tpu]"') from None
  return list(topology.devices)


def abstract_batch(config: Config, mesh) -> dict:
  """ShapeDtypeStructs of one global batch, sharded as the train step expects."""
  import jax
  import jax.numpy as jnp

  from mvlad_jax.train.step import batch_shardings

  b, T = config.train.global_batch_size, SequenceLayout.from_config(config).length
  shapes = {key: ((b, T), jnp.int32 if key == "token_ids" else jnp.bool_)
            for key in ("token_ids", "attention_mask", "action_mask", "reasoning_mask")}
  size = config.vision.image_size
  shapes["images"] = ((b, len(config.vision.cameras), size, size, 3), jnp.uint8)
  return {key: jax.ShapeDtypeStruct(*shapes[key], sharding=sharding)
          for key, sharding in batch_shardings(config, mesh).items()}


def compile_step(config: Config, devices: list):
  """(compiled train step, abstract TrainState, mesh) for ``devices``, with abstract state and batch: nothing is
  materialised."""
  from mvlad_jax.sharding import activate, make_mesh
  from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
  from mvlad_jax.train.state import abstract_train_state
  from mvlad_jax.models.mvlad import MVLAD
  from mvlad_jax.train.step import make_train_step

  mesh = make_mesh(config.mesh, devices)
  rules = config.mesh.logical_axis_rules
  steps = max(config.train.steps, 1)
  tx = make_optimizer(config.train, steps)
  trainable = trainable_filter(config)
  graphdef, abstract, shardings = abstract_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable, tx, mesh,
                                                       rules)
  step = make_train_step(config, graphdef, trainable, tx, mesh, shardings, steps)
  with activate(mesh, rules):
    compiled = step.lower(abstract, abstract_batch(config, mesh)).compile()
  return compiled, abstract, mesh


def plan(config: Config, devices: list, target: str = "cpu", *, cost: bool = True) -> dict:
  """Compiles the train step for ``devices`` and returns XLA's per-device memory figures (bytes) and, with
  ``cost``, the step's FLOPs and bytes accessed from XLA's cost analysis (flops.step_cost) and the time they imply
  on ``target`` at flops.ESTIMATE_FRACTION of its peak (flops.step_time_estimate)."""
  from mvlad_jax.models.mvlad import num_vision_tokens
  from mvlad_jax.train import flops
  from mvlad_jax.train.state import count_parameters

  started = time.perf_counter()
  compiled, abstract, mesh = compile_step(config, devices)
  seconds = time.perf_counter() - started
  memory = compiled.memory_analysis()
  if memory is None:
    raise ConfigError("this backend gives no memory analysis for compiled programs")
  arguments, temporaries = int(memory.argument_size_in_bytes), int(memory.temp_size_in_bytes)
  outputs, aliased = int(memory.output_size_in_bytes), int(memory.alias_size_in_bytes)
  n_trainable, n_frozen = count_parameters(abstract)
  token_region = SequenceLayout.from_config(config).length
  result = {
      "config": config.name, "devices": len(devices), "device_kind": devices[0].device_kind,
      "mesh": {k: int(v) for k, v in mesh.shape.items()},
      "global_batch_size": config.train.global_batch_size, "grad_accum_steps": config.train.grad_accum_steps,
      "sequence_length": num_vision_tokens(config) + token_region, "remat": config.model.remat,
      "trainable_parameters": n_trainable, "frozen_parameters": n_frozen,
      "argument_bytes": arguments, "temp_bytes": temporaries, "output_bytes": outputs, "alias_bytes": aliased,
      "generated_code_bytes": int(getattr(memory, "generated_code_size_in_bytes", 0)),
      # Donated outputs reuse their argument buffers: count them once.
      "per_device_bytes": arguments + temporaries + outputs - aliased,
      "compile_seconds": round(seconds, 1),
  }
  if cost:
    started = time.perf_counter()
    per_device = flops.step_cost(config, lambda variant: compile_step(variant, devices)[0])
    result.update({
        "per_device_step_flops": per_device["flops"], "step_flops": per_device["flops"] * len(devices),
        "per_device_bytes_accessed": per_device["bytes_accessed"],
        "model_step_flops": flops.step_flops(config, token_region),
        **flops.step_time_estimate(per_device["flops"], per_device["bytes_accessed"], target),
        "cost_compile_seconds": round(time.perf_counter() - started, 1),
    })
  return result


def format_plan(result: dict, target: str) -> str:
  gb = lambda n: f"{n / 1e9:8.2f} GB"  # noqa: E731
  lines = [
      f"{result['config']} on {result['devices']} x {result['device_kind']} ({target}), mesh {result['mesh']}",
      f"  global batch {result['global_batch_size']} (accumulation {result['grad_accum_steps']}), "
      f"sequence {result['sequence_length']} tokens, remat {result['remat']}",
      f"  parameters: {result['trainable_parameters']:,} trainable, {result['frozen_parameters']:,} frozen",
      f"  arguments   {gb(result['argument_bytes'])}   (state + batch, per device)",
      f"  temporaries {gb(result['temp_bytes'])}",
      f"  outputs     {gb(result['output_bytes'])}   (of which {gb(result['alias_bytes']).strip()} alias donated "
      "arguments)",
      f"  total       {gb(result['per_device_bytes'])}   per device (compiled in {result['compile_seconds']} s)",
  ]
  if target in HBM_BYTES:
    share = result["per_device_bytes"] / HBM_BYTES[target]
    lines.append(f"  {100 * share:.0f}% of the chip's {HBM_BYTES[target] / 2 ** 30:.0f} GiB HBM")
  if "step_flops" in result:
    lines += [
        f"  FLOPs/step  {result['step_flops']:.3e}   (XLA cost analysis, all devices; model FLOPs "
        f"{result['model_step_flops']:.3e} without remat), {result['per_device_bytes_accessed'] / 1e9:.1f} GB "
        "accessed per device",
        f"  time/step   {result['estimated_step_seconds']:.2f} s   at {100 * result['peak_fraction']:.0f}% of the peak of "
        f"{result['peak']} ({result['peak_flops'] / 1e12:.0f} TFLOP/s bf16, "
        f"{result['peak_bandwidth'] / 1e12:.2f} TB/s HBM): compute {result['compute_seconds']:.2f} s, memory "
        f"{result['memory_seconds']:.2f} s",
    ]
  return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
  from mvlad_jax.cli import add_config_argument

  add_config_argument(parser, required=True)
  parser.add_argument("--devices", type=int, required=True, help="number of devices (chips) to plan for")
  parser.add_argument("--target", choices=TARGETS, default="cpu", help="what to compile for (default cpu)")
  parser.add_argument("--json", action="store_true", help="end with one JSON line (per_device_bytes, ...)")
  parser.add_argument("--no-cost", action="store_true",
                      help="memory only: skip the FLOPs / step-time estimate (three more compiles of 1-2 layer variants)")


def main(args: argparse.Namespace) -> int:
  request_cpu_devices(args.target, args.devices)
  config = load_config(args.config, args.config_overrides)
  result = plan(config, target_devices(args.target, args.devices), args.target, cost=not args.no_cost)
  result["target"] = args.target
  if args.target in HBM_BYTES:
    result["hbm_bytes"] = HBM_BYTES[args.target]
  print(format_plan(result, args.target))
  if args.json:
    print(json.dumps(result))
  return 0
