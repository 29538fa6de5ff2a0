"""Everything that needs an accelerator, in one command (<= 8 min on one H100 / H200), writing DIR/device_check.json
and DIR/device_check.md (docs/benchmarks.md "GPU" says what has been run where).

  .venv/bin/python benchmarks/device_check.py --out DIR [--smoke] [--only parity,attention,train,decode,kmeans]

Checks (each compares to its peer in the same run):
  parity     forward logits and the diffusion loss of the tiny and a mid MVLAD on the accelerator against the same
             weights and batch on this host's CPU, fp32 (matmuls at "highest" precision, no TF32) and bf16
  attention  model.attention=cudnn (jax.nn.dot_product_attention, cuDNN flash attention) and, when it imports,
             the Pallas GPU flash kernel, against the XLA attention at 1,470 and 4,608 tokens (LLaDA-8B heads,
             bf16): max difference and best-of time of each
  train      one bf16 LoRA train step of a ~1.2 B LLaDA-shaped config (d 2048, 16 layers, MLP 8192, LoRA r 64 on all
             seven projections) at 1,470 tokens, batch 8: step time, tokens/s, MFU against the vendor bf16 dense
             peak of mvlad_jax/train/flops.py (H100 / H200 SXM: 989 TFLOP/s)
  decode     the 8B-shaped MVLAD (LLaDA-8B + SigLIP2-so400m, random bf16 weights, six 384 px cameras pooled 2x2,
             32 denoising steps): time-to-trajectory (plan-only decode) and time to the full output (actions +
             reasoning) at batch 1 and 8, with and without the prefix cache, against the paper's 1.72 s per plan on
             an A100
  kmeans     the action codebook's K-Means (mvlad_jax/actions/kmeans.py) on 10 M points x 1,024 codes, 10 Lloyd
             iterations from the same initial centroids, on the accelerator against the host's CPU devices (one per
             core); first call (with compilation) and a second, timed call
--smoke runs every check with tiny shapes on the CPU in seconds (the accelerator side is then the CPU too: it shows
the script works, not any figure); tests/test_device_check.py runs it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from timing import best_times  # noqa: E402  (benchmarks/timing.py; turns the compilation cache on)

from mvlad_jax.config import load_config  # noqa: E402

CHECKS = ("parity", "attention", "train", "decode", "kmeans")
PAPER_PLAN_SECONDS_A100 = 1.72
# Tolerances of the parity check: max |a - b| / max |b| over the logits; absolute on the loss.
TOLERANCE = {"float32": 2e-4, "bfloat16": 3e-2}


def accelerator() -> jax.Device:
  return jax.devices()[0]


def cpu() -> jax.Device:
  return jax.devices("cpu")[0]


def synthetic_batch(config, batch_size: int, seed: int = 0) -> dict[str, np.ndarray]:
  """A decode/train batch with the token layout [instruction | actions | reasoning] and random cameras."""
  rng = np.random.default_rng(seed)
  instruction, actions = config.data.max_instruction_tokens, config.action.num_waypoints
  reasoning = config.data.max_reasoning_tokens
  length = instruction + actions + reasoning
  token_ids = rng.integers(7, min(config.model.vocab_size, 30000), (batch_size, length)).astype(np.int32)
  token_ids[:, instruction:instruction + actions] = config.model.vocab_size + rng.integers(
      0, config.action.num_codes, (batch_size, actions))
  attention_mask = np.ones((batch_size, length), bool)
  for row, prompt in enumerate(rng.integers(instruction // 2, instruction, batch_size)):
    attention_mask[row, prompt:instruction] = False
  action_mask = np.zeros((batch_size, length), bool)
  action_mask[:, instruction:instruction + actions] = True
  reasoning_mask = np.zeros((batch_size, length), bool)
  reasoning_mask[:, instruction + actions:] = True
  batch = {"token_ids": token_ids, "attention_mask": attention_mask, "action_mask": action_mask,
           "reasoning_mask": reasoning_mask}
  if config.vision.enabled:
    size = config.vision.image_size
    batch["images"] = rng.integers(0, 256, (batch_size, len(config.vision.cameras), size, size, 3)).astype(np.uint8)
  return batch


# --smoke: configs/tiny.py shrunk further (one layer, two 32 px cameras), so every check compiles in about a second.
SMOKE = ["model.num_layers=1", "vision.num_layers=1", "vision.image_size=32", "vision.patch_size=8",
         "vision.cameras=CAM_FRONT,CAM_BACK", "data.max_instruction_tokens=24", "data.max_reasoning_tokens=8"]
MID = ["model.d_model=1024", "model.num_layers=8", "model.num_heads=16", "model.num_kv_heads=16",
       "model.mlp_hidden_size=2816", "vision.num_layers=4", "data.max_instruction_tokens=160"]


def _configs(smoke: bool) -> dict:
  if smoke:
    return {"tiny": load_config("configs/tiny.py", SMOKE)}
  return {"tiny": load_config("configs/tiny.py"), "mid": load_config("configs/tiny.py", MID)}


# ---- parity ----
def check_parity(smoke: bool) -> list[dict]:
  from flax import nnx

  from mvlad_jax.diffusion.loss import diffusion_loss, sample_mask
  from mvlad_jax.layout import SequenceLayout
  from mvlad_jax.models.mvlad import MVLAD

  rows = []
  for name, base in _configs(smoke).items():
    if base is None:
      continue
    for dtype in ("float32", "bfloat16"):
      config = dataclasses.replace(base, model=dataclasses.replace(base.model, param_dtype="float32",
                                                                   compute_dtype=dtype))
      with jax.default_device(cpu()):
        model = MVLAD(config, rngs=nnx.Rngs(0))
      graphdef, state = nnx.split(model)
      batch = synthetic_batch(config, 2)
      masked, p_mask = sample_mask(jax.random.key(1), jnp.asarray(batch["action_mask"] | batch["reasoning_mask"]),
                                   1e-3)

      def run(state, batch, masked, p_mask):
        model = nnx.merge(graphdef, state)
        text, action = model.logits(batch)
        # synthetic_batch always has the reasoning slot: the stage-2 layout
        loss, _ = diffusion_loss(model, batch, masked, p_mask, SequenceLayout.from_config(config, stage=2))
        return text, action, loss

      outputs, jitted = {}, jax.jit(run)
      for where, device in (("cpu", cpu()), ("device", accelerator())):
        args = jax.device_put((state, batch, masked, p_mask), device)
        with jax.default_matmul_precision("highest"):
          outputs[where] = [np.asarray(x, np.float64) for x in jitted(*args)]
      (t0, a0, l0), (t1, a1, l1) = outputs["cpu"], outputs["device"]
      rel = max(np.abs(t1 - t0).max() / np.abs(t0).max(), np.abs(a1 - a0).max() / max(np.abs(a0).max(), 1e-12))
      rows.append({"config": name, "compute_dtype": dtype, "logits_max_rel_diff": float(rel),
                   "loss_cpu": float(l0), "loss_device": float(l1), "loss_abs_diff": float(abs(l1 - l0)),
                   "tolerance": TOLERANCE[dtype],
                   "ok": bool(rel <= TOLERANCE[dtype] and abs(l1 - l0) <= TOLERANCE[dtype] * max(1.0, abs(l0)))})
  return rows


# ---- attention ----
def _pallas_flash():
  try:
    from jax.experimental.pallas.ops.gpu import attention as pallas_attention
  except Exception as e:  # noqa: BLE001  (not in this jax, or no GPU Triton)
    return None, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
  return pallas_attention.mha, ""


def check_attention(smoke: bool, repeats: int) -> list[dict]:
  from mvlad_jax.models.attention import attention, fused_attention

  on_gpu = accelerator().platform == "gpu"
  heads, dim = (4, 16) if smoke else (32, 128)
  rows = []
  for tokens in ((64, 96) if smoke else (1470, 4608)):
    rng = np.random.default_rng(0)
    q, k, v = (jnp.asarray(rng.standard_normal((1, tokens, heads, dim)), jnp.bfloat16) for _ in range(3))
    mask = np.ones((1, tokens), bool)
    mask[0, -tokens // 10:] = False
    mask = jnp.asarray(mask)
    kinds = {"xla": jax.jit(lambda q, k, v, m: attention(q, k, v, m, kind="xla"))}
    notes = {}
    if on_gpu:
      kinds["cudnn"] = jax.jit(lambda q, k, v, m: attention(q, k, v, m, kind="cudnn"))
      mha, why = _pallas_flash()
      if mha is not None:  # no key mask in the Pallas kernel: compared against XLA without padding
        kinds["pallas_flash (no mask)"] = jax.jit(lambda q, k, v, m: mha(q, k, v, None, sm_scale=dim ** -0.5))
      else:
        notes["pallas_flash"] = why
    else:  # the fused path that runs anywhere, so that --smoke exercises it
      kinds["dot_product_attention(xla)"] = jax.jit(lambda q, k, v, m: fused_attention(q, k, v, m, "xla"))
      notes["cudnn"] = "skipped: needs a GPU"
    fns = {}
    for name, fn in kinds.items():
      call = (lambda fn=fn, m=(None if "no mask" in name else mask): jax.block_until_ready(fn(q, k, v, m)))
      try:  # a kernel that does not compile for this shape or device is reported, not fatal
        call()
      except Exception as e:  # noqa: BLE001
        notes[name] = f"failed: {type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
        continue
      fns[name] = call
    best, results = best_times(fns, repeats)
    reference = np.asarray(results["xla"], np.float32)
    unmasked = np.asarray(jax.jit(lambda q, k, v: attention(q, k, v, None))(q, k, v), np.float32)
    for name in fns:
      ref = unmasked if "no mask" in name else reference
      diff = float(np.abs(np.asarray(results[name], np.float32) - ref).max())
      rows.append({"tokens": tokens, "heads": heads, "head_dim": dim, "kind": name, "ms": best[name] * 1e3,
                   "max_abs_diff_vs_xla": diff, "ok": diff <= 2e-2})
    for name, why in notes.items():
      rows.append({"tokens": tokens, "kind": name, "skipped": why})
  return rows


# ---- train ----
def check_train(smoke: bool, repeats: int) -> dict:
  from mvlad_jax.models.mvlad import MVLAD
  from mvlad_jax.sharding import make_mesh
  from mvlad_jax.train.flops import device_peak_flops, step_flops
  from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
  from mvlad_jax.train.state import init_train_state
  from mvlad_jax.train.step import global_batch, make_train_step

  common = ["vision.enabled=false", "mesh.shape=1,1,1", "train.trainable=action_rows", "train.steps=10",
            "train.stage=2"]
  if smoke:
    config = load_config("configs/tiny.py", SMOKE + common + ["train.global_batch_size=2"])
  else:
    config = load_config("configs/llada8b.py:stage2", common + [
        "model.d_model=2048", "model.num_layers=16", "model.num_heads=16", "model.num_kv_heads=16",
        "model.mlp_hidden_size=8192", "data.max_instruction_tokens=1336", "data.max_reasoning_tokens=128",
        "train.global_batch_size=8", "lora.rank=64", "lora.alpha=64"])
  devices = [accelerator()]
  mesh = make_mesh(config.mesh, devices)
  trainable = trainable_filter(config)
  tx = make_optimizer(config.train, 10)
  graphdef, state, shardings = init_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable, tx, mesh,
                                                config.mesh.logical_axis_rules, seed=0)
  step = make_train_step(config, graphdef, trainable, tx, mesh, shardings, 10)
  batch = global_batch(config, mesh, synthetic_batch(config, config.train.global_batch_size))
  start = time.perf_counter()
  state, metrics = step(state, batch)
  jax.block_until_ready(metrics)
  first = time.perf_counter() - start
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    state, metrics = step(state, batch)
    jax.block_until_ready(metrics)
    times.append(time.perf_counter() - start)
  seconds = min(times)
  tokens = config.train.global_batch_size * batch["token_ids"].shape[1]
  flops = step_flops(config, batch["token_ids"].shape[1])
  peak = device_peak_flops(devices[0])
  params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state.params))
  frozen = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state.frozen))
  return {"device": devices[0].device_kind, "tokens_per_sample": int(batch["token_ids"].shape[1]),
          "batch": config.train.global_batch_size, "trainable_parameters": params, "frozen_parameters": frozen,
          "first_step_s": first, "step_s": seconds, "tokens_per_s": tokens / seconds, "model_tflop_per_step":
          flops / 1e12, "peak_tflops": None if peak is None else peak / 1e12,
          "mfu": None if peak is None else flops / seconds / peak, "loss": float(metrics["loss"])}


# ---- decode ----
def check_decode(smoke: bool, repeats: int) -> list[dict]:
  from flax import nnx

  from mvlad_jax.evaluate.decoding import BatchDecoder
  from mvlad_jax.models.mvlad import MVLAD, num_vision_tokens
  from mvlad_jax.sharding import make_mesh

  if smoke:
    config = load_config("configs/tiny.py", SMOKE + ["lora.enabled=false", "mesh.shape=1,1,1", "decode.steps=4"])
  else:
    config = load_config("configs/llada8b.py:stage2", ["lora.enabled=false", "mesh.shape=1,1,1", "decode.steps=32",
                                                       "model.remat=none", "vision.remat=none"])
  mesh = make_mesh(config.mesh, [accelerator()])
  with jax.default_device(accelerator()):
    model = MVLAD(config, rngs=nnx.Rngs(0))  # random weights in their bf16 storage dtype (8B: ~17 GB)
  rows = []
  for batch_size in ((1,) if smoke else (1, 8)):
    for prefix_cache in (False, True):
      run_config = dataclasses.replace(config, decode=dataclasses.replace(
          config.decode, batch_size=batch_size, prefix_cache=prefix_cache))
      decoder = BatchDecoder(run_config, model, mesh)
      batch = synthetic_batch(run_config, batch_size)
      for plan_only in (True, False):
        first = decoder(batch, jax.random.key(0), plan_only=plan_only).seconds  # compiles
        seconds = min(decoder(batch, jax.random.key(0), plan_only=plan_only).seconds for _ in range(repeats))
        rows.append({"batch": batch_size, "prefix_cache": prefix_cache, "output": "plan" if plan_only else "full",
                     "vision_tokens": num_vision_tokens(config), "first_call_s": first, "seconds": seconds,
                     "seconds_per_sample": seconds / batch_size,
                     "vs_paper_a100_plan": (PAPER_PLAN_SECONDS_A100 / seconds) if plan_only and batch_size == 1
                     else None})
  return rows


# ---- kmeans ----
def check_kmeans(smoke: bool) -> list[dict]:
  from mvlad_jax.actions.kmeans import default_mesh, fit_kmeans

  points, codes, iters = (20_000, 16, 5) if smoke else (10_000_000, 1024, 10)
  rng = np.random.default_rng(0)
  forward = rng.gamma(2.0, 6.0, points)
  data = np.stack([forward, rng.normal(0, 0.3 + 0.08 * forward)], 1).astype(np.float32)
  init = data[rng.choice(points, codes, replace=False)]  # the same start on both sides: only Lloyd is timed
  rows = []
  for where, devices in (("device", [accelerator()]), ("cpu", jax.devices("cpu"))):
    mesh = default_mesh(devices)
    fit = lambda: fit_kmeans(data, codes, max_iter=iters, tol=0.0, init=init, mesh=mesh)  # noqa: E731
    start = time.perf_counter()
    fit()
    first = time.perf_counter() - start
    start = time.perf_counter()
    result = fit()
    seconds = time.perf_counter() - start
    rows.append({"where": where, "devices": len(devices), "kind": devices[0].device_kind, "points": points,
                 "codes": codes, "iterations": iters, "first_call_s": first, "seconds": seconds,
                 "inertia": float(result.inertia)})
  rows[0]["speedup_vs_cpu"] = rows[1]["seconds"] / rows[0]["seconds"]
  return rows


def markdown(report: dict) -> str:
  lines = [f"# device_check ({'smoke, CPU' if report['smoke'] else report['device']})", "",
           f"{report['device']}, jax {report['jax']}, {report['date']}; total {report['total_s']:.0f} s", ""]
  for name in CHECKS:
    if name not in report:
      continue
    rows = report[name] if isinstance(report[name], list) else [report[name]]
    keys = sorted({k for row in rows for k in row}, key=lambda k: list(rows[0]).index(k) if k in rows[0] else 99)
    lines += [f"## {name}", "", "| " + " | ".join(keys) + " |", "|" + " --- |" * len(keys)]
    for row in rows:
      cells = [(f"{row[k]:.4g}" if isinstance(row.get(k), float) else str(row.get(k, ""))) for k in keys]
      lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
  return "\n".join(lines)


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", required=True, help="folder for device_check.json and device_check.md")
  parser.add_argument("--smoke", action="store_true", help="tiny shapes on the CPU, in seconds")
  parser.add_argument("--only", default=",".join(CHECKS))
  parser.add_argument("--repeats", type=int, default=3)
  args = parser.parse_args()
  only = [c for c in args.only.split(",") if c]
  unknown = [c for c in only if c not in CHECKS]
  if unknown:
    parser.error(f"--only: unknown check(s) {unknown} (known: {', '.join(CHECKS)})")
  if args.smoke:
    jax.config.update("jax_platforms", "cpu")
  elif accelerator().platform == "cpu":
    print("device_check: no accelerator found (jax.devices() is the CPU); use --smoke for the CPU run",
          file=sys.stderr)
    sys.exit(2)
  repeats = 1 if args.smoke else args.repeats
  report = {"smoke": args.smoke, "device": accelerator().device_kind, "platform": accelerator().platform,
            "jax": jax.__version__, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
  start = time.perf_counter()
  runners = {"parity": lambda: check_parity(args.smoke), "attention": lambda: check_attention(args.smoke, repeats),
             "train": lambda: check_train(args.smoke, repeats), "decode": lambda: check_decode(args.smoke, repeats),
             "kmeans": lambda: check_kmeans(args.smoke)}
  for name in only:
    t = time.perf_counter()
    report[name] = runners[name]()
    report[f"{name}_s"] = time.perf_counter() - t
    print(f"{name}: {time.perf_counter() - t:.1f} s", flush=True)
  report["total_s"] = time.perf_counter() - start
  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  from mvlad_jax.fileio import atomic_write_json, atomic_write_text

  atomic_write_json(out / "device_check.json", report)
  atomic_write_text(out / "device_check.md", markdown(report))
  print(markdown(report))


if __name__ == "__main__":
  main()
