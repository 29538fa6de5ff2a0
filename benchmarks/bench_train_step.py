"""Train-step throughput of a mid-size vision-blind MVLAD: our jitted step vs a PyTorch reference, same process.

Reference: transformers' LlamaModel (LLaDA's math with a 4-D additive mask that only hides padding keys, i.e.
bidirectional attention) + peft LoRA on the seven projections, frozen base, trainable action rows in the embedding and
the head, the same masked-diffusion loss (CE / p_mask at masked targets, normalised by the target count, logits only
at the target positions through the action head) and the same optimiser (clip + AdamW). Both run in turn on the same
batches, and each step's best time is kept, so load from other work hits both alike. Also: the achieved model FLOP/s
against a measured matmul peak. Usage:

  .venv/bin/python benchmarks/bench_train_step.py [--d-model 512 --layers 4 --seq 256 --batch 4 --rank 16 --repeats 5]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from mvlad_jax.config import load_config  # noqa: E402
from mvlad_jax.models.mvlad import MVLAD  # noqa: E402
from mvlad_jax.sharding import make_mesh  # noqa: E402
from mvlad_jax.train.flops import measure_matmul_peak, step_flops  # noqa: E402
from mvlad_jax.train.optimizer import make_optimizer, trainable_filter  # noqa: E402
from mvlad_jax.train.state import init_train_state  # noqa: E402
from mvlad_jax.train.step import global_batch, make_train_step  # noqa: E402


def mid_config(args):
  d, heads = args.d_model, args.d_model // 64
  return load_config("configs/tiny.py", [
      "vision.enabled=false", "data.use_images=false", f"model.d_model={d}", f"model.num_layers={args.layers}",
      f"model.num_heads={heads}", f"model.num_kv_heads={heads}", f"model.mlp_hidden_size={3 * d}",
      f"model.vocab_size={args.vocab}", "model.extra_vocab_size=256", "action.num_codes=256",
      f"lora.rank={args.rank}", f"lora.alpha={2.0 * args.rank}", f"data.max_instruction_tokens={args.seq - 6}",
      f"train.global_batch_size={args.batch}", "train.trainable=action_rows", "train.warmup_steps=0",
      "mesh.shape=1,1,1"])


def make_batches(config, count: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
  rng = np.random.default_rng(seed)
  b, I, Na, V = config.train.global_batch_size, config.data.max_instruction_tokens, 6, config.model.vocab_size
  out = []
  for _ in range(count):
    ids = rng.integers(7, V, (b, I + Na)).astype(np.int32)
    ids[:, I:] = V + rng.integers(0, config.action.num_codes, (b, Na))
    attention = np.ones((b, I + Na), bool)
    for row in range(b):
      attention[row, int(rng.integers(I // 2, I)):I] = False
    action = np.zeros((b, I + Na), bool)
    action[:, I:] = True
    out.append(dict(token_ids=ids, attention_mask=attention, action_mask=action,
                    reasoning_mask=np.zeros_like(action)))
  return out


class TorchReference(torch.nn.Module):
  def __init__(self, config):
    super().__init__()
    from peft import LoraConfig, get_peft_model
    from transformers import LlamaConfig, LlamaModel
    m = config.model
    llama = LlamaModel(LlamaConfig(
        vocab_size=8, hidden_size=m.d_model, intermediate_size=m.mlp_hidden_size, num_hidden_layers=m.num_layers,
        num_attention_heads=m.num_heads, num_key_value_heads=m.num_kv_heads, rms_norm_eps=m.rms_norm_eps,
        rope_theta=m.rope_theta, max_position_embeddings=m.max_sequence_length, attention_bias=False,
        mlp_bias=False, attn_implementation="sdpa"))
    targets = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
    self.body = get_peft_model(llama, LoraConfig(r=config.lora.rank, lora_alpha=config.lora.alpha,
                                                 target_modules=targets, lora_dropout=0.0))
    self.text_embed = torch.nn.Parameter(torch.randn(m.vocab_size, m.d_model) * 0.02, requires_grad=False)
    self.extra_embed = torch.nn.Parameter(torch.randn(m.extra_vocab_size, m.d_model) * 0.02)
    self.extra_head = torch.nn.Parameter(torch.randn(m.d_model, m.extra_vocab_size) * 0.02)
    self.vocab, self.mask_id, self.eps = m.vocab_size, m.mask_token_id, config.train.mask_eps

  def loss(self, batch: dict[str, torch.Tensor], generator: torch.Generator) -> torch.Tensor:
    ids, attention, action = batch["token_ids"], batch["attention_mask"], batch["action_mask"]
    b = ids.shape[0]
    p_mask = (1 - self.eps) * torch.rand(b, generator=generator) + self.eps
    masked = (torch.rand(ids.shape, generator=generator) < p_mask[:, None]) & action
    noisy = torch.where(masked, torch.full_like(ids, self.mask_id), ids)
    is_extra = noisy >= self.vocab
    x = torch.where(is_extra[..., None], self.extra_embed[(noisy - self.vocab).clamp(min=0)],
                    self.text_embed[noisy.clamp(max=self.vocab - 1)])
    additive = torch.zeros(b, 1, ids.shape[1], ids.shape[1])
    additive.masked_fill_(~attention[:, None, None, :], torch.finfo(torch.float32).min)
    hidden = self.body(inputs_embeds=x, attention_mask=additive).last_hidden_state
    positions = action.nonzero()[:, 1].reshape(b, -1)  # [b, N_a]
    at_targets = torch.gather(hidden, 1, positions[..., None].expand(-1, -1, hidden.shape[-1]))
    logits = at_targets @ self.extra_head
    labels = (torch.gather(ids, 1, positions) - self.vocab).long()
    ce = torch.nn.functional.cross_entropy(logits.flatten(0, 1), labels.flatten(), reduction="none").view(b, -1)
    n_target = action.sum(1).float()
    counted = torch.gather(masked, 1, positions).float()
    return ((ce * counted).sum(1) / p_mask / n_target).mean()


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--d-model", type=int, default=512)
  parser.add_argument("--layers", type=int, default=4)
  parser.add_argument("--vocab", type=int, default=4096)
  parser.add_argument("--seq", type=int, default=256)
  parser.add_argument("--batch", type=int, default=4)
  parser.add_argument("--rank", type=int, default=16)
  parser.add_argument("--repeats", type=int, default=5)
  args = parser.parse_args()
  config = mid_config(args)
  batches = make_batches(config, args.repeats + 1)
  tokens = config.train.global_batch_size * args.seq

  mesh = make_mesh(config.mesh, jax.devices()[:1])
  tx = make_optimizer(config.train, 1000)
  trainable = trainable_filter(config)
  graphdef, state, shardings = init_train_state(lambda rngs: MVLAD(config, rngs=rngs), trainable, tx, mesh,
                                                config.mesh.logical_axis_rules, seed=0)
  jax_step = make_train_step(config, graphdef, trainable, tx, mesh, shardings, 1000)
  jax_batches = [global_batch(config, mesh, b) for b in batches]
  holder = {"state": state}

  def run_jax(batch):
    holder["state"], metrics = jax_step(holder["state"], batch)
    jax.block_until_ready(metrics["loss"])

  torch.manual_seed(0)
  reference = TorchReference(config)
  trainable_torch = [p for p in reference.parameters() if p.requires_grad]
  optimizer = torch.optim.AdamW(trainable_torch, lr=config.train.learning_rate, weight_decay=0.0)
  generator = torch.Generator().manual_seed(0)
  torch_batches = [{k: torch.from_numpy(v) for k, v in b.items()} for b in batches]

  def run_torch(batch):
    optimizer.zero_grad(set_to_none=True)
    loss = reference.loss(batch, generator)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(trainable_torch, config.train.grad_clip_norm)
    optimizer.step()

  n_jax = sum(x.size for x in jax.tree.leaves(state.params))
  n_torch = sum(p.numel() for p in trainable_torch)
  print(f"mid config: d_model {args.d_model}, {args.layers} layers, seq {args.seq}, batch {args.batch}, LoRA r "
        f"{args.rank}; trainable parameters JAX {n_jax:,} / PyTorch {n_torch:,}")
  compile_start = time.perf_counter()
  run_jax(jax_batches[0])
  compile_seconds = time.perf_counter() - compile_start
  run_torch(torch_batches[0])
  best = {"jax": float("inf"), "torch": float("inf")}
  for n in range(1, args.repeats + 1):
    for name, fn, batch in (("jax", run_jax, jax_batches[n]), ("torch", run_torch, torch_batches[n])):
      start = time.perf_counter()
      fn(batch)
      best[name] = min(best[name], time.perf_counter() - start)
  flops = step_flops(config, args.seq)
  peak = measure_matmul_peak(size=1024, seconds=1.0)
  print(f"JAX step     {best['jax'] * 1e3:8.1f} ms  {tokens / best['jax']:9.0f} tokens/s  "
        f"{flops / best['jax'] / 1e9:6.1f} GFLOP/s ({100 * flops / best['jax'] / peak:.0f}% of the measured "
        f"{peak / 1e9:.1f} GFLOP/s fp32 matmul peak); compile {compile_seconds:.1f} s")
  print(f"PyTorch step {best['torch'] * 1e3:8.1f} ms  {tokens / best['torch']:9.0f} tokens/s  "
        f"{flops / best['torch'] / 1e9:6.1f} GFLOP/s")
  print(f"ratio JAX / PyTorch tokens/s: {best['torch'] / best['jax']:.2f}x (model FLOPs per step {flops / 1e9:.1f} G)")


if __name__ == "__main__":
  main()
