"""Decoder benchmarks (docs/benchmarks.md "## Decoding"), all on one CPU in one run, random weights.

1. per-step cost of the while_loop decoder against a bare jitted forward of the same model (mid config);
2. forward passes until the trajectory is complete: action_priority against global_confidence, same model and steps;
3. prefix cache with ~1,000 condition tokens (mid config): time-to-trajectory with against without, and the token
   agreement it costs;
4. the whole decode against an LLaDA-style Python loop over the same steps with the same weights in PyTorch
   (transformers LlamaForCausalLM, zeros 4-D mask, logits_to_keep = the suffix), tiny and mid configs, with the
   agreement of the decoded tokens (same decode, so ~100% up to float near-ties);
5. samples/s against batch size (tiny config).

Usage: .venv/bin/python benchmarks/bench_decode.py [--repeats 3] [--skip-torch] [--only N [N ...]]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from flax import nnx  # noqa: E402
from transformers import LlamaConfig, LlamaForCausalLM  # noqa: E402

from mvlad_jax.config import Config, DecodeConfig, LLaDAConfig, LoRAConfig, load_config  # noqa: E402
from mvlad_jax.diffusion.decode import make_decoder  # noqa: E402
from mvlad_jax.diffusion.forward import build_forward, make_forward  # noqa: E402
from mvlad_jax.layout import SequenceLayout  # noqa: E402
from mvlad_jax.models.mvlad import MVLAD  # noqa: E402
from timing import best_times  # noqa: E402  (benchmarks/timing.py)

REPO = Path(__file__).resolve().parents[1]
NUM_ACTIONS = 6


@dataclasses.dataclass(frozen=True)
class Setup:
  name: str
  model: LLaDAConfig
  condition: int  # I
  reasoning: int  # R

  @property
  def config(self) -> Config:
    """The vision-blind MVLAD of this backbone without LoRA, with this setup's slots."""
    base = load_config(REPO / "configs" / "tiny.py", ["vision.enabled=false", "data.use_images=false", "train.stage=2"])
    return dataclasses.replace(
        base, model=self.model, lora=LoRAConfig(enabled=False),
        action=dataclasses.replace(base.action, num_codes=self.model.extra_vocab_size, num_waypoints=NUM_ACTIONS),
        data=dataclasses.replace(base.data, max_instruction_tokens=self.condition,
                                 max_reasoning_tokens=self.reasoning))

  @property
  def layout(self) -> SequenceLayout:
    return SequenceLayout.from_config(self.config)

  @property
  def length(self) -> int:
    return self.condition + NUM_ACTIONS + self.reasoning


def tiny_setup() -> Setup:
  config = load_config(REPO / "configs" / "tiny.py")
  return Setup("tiny", config.model, config.data.max_instruction_tokens, config.data.max_reasoning_tokens)


def mid_setup(condition: int = 96) -> Setup:
  model = LLaDAConfig(vocab_size=8192, d_model=384, num_layers=4, num_heads=6, num_kv_heads=6, mlp_hidden_size=1152,
                      rope_theta=10000.0, max_sequence_length=2048, extra_vocab_size=256, mask_token_id=3,
                      eos_token_id=1, bos_token_id=0, param_dtype="float32", compute_dtype="float32", remat="none")
  return Setup(f"mid-I{condition}", model, condition, 64)


def make_batch(setup: Setup, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
  """Every condition token attended (the zeros 4-D mask of the PyTorch side); actions then reasoning."""
  rng = np.random.default_rng(seed)
  positions = np.arange(setup.length)
  action = (positions >= setup.condition) & (positions < setup.condition + NUM_ACTIONS)
  return dict(token_ids=rng.integers(7, setup.model.vocab_size, (batch, setup.length)).astype(np.int32),
              attention_mask=np.ones((batch, setup.length), bool),
              action_mask=np.broadcast_to(action, (batch, setup.length)).copy(),
              reasoning_mask=np.broadcast_to(positions >= setup.condition + NUM_ACTIONS, (batch, setup.length)).copy())


class Bench:
  """One model with random weights, its jitted decoders (by config) and its bare forward."""

  def __init__(self, setup: Setup, seed: int = 0, text_head_scale: float = 1.0):
    self.setup = setup
    mvlad = MVLAD(setup.config, rngs=nnx.Rngs(seed))
    self.model = mvlad.backbone  # the LLaDA backbone (what the PyTorch side copies)
    self.model.lm_head[...] = self.model.lm_head[...] * text_head_scale
    self.graphdef, self.state = nnx.split(mvlad)
    self._decoders = {}
    graphdef = self.graphdef

    @jax.jit
    def forward(state, tokens, mask):  # the decoder's forward alone: suffix logits
      return make_forward(graphdef, state, {"token_ids": tokens, "attention_mask": mask})(tokens)

    self.forward = forward

  def decoder(self, config: DecodeConfig):
    if config not in self._decoders:
      build = build_forward(self.graphdef, cached=config.prefix_cache)
      self._decoders[config] = make_decoder(build, config, self.setup.layout)
    return self._decoders[config]

  def run(self, config: DecodeConfig, batch: dict):
    out = self.decoder(config)(self.state, {k: jnp.asarray(v) for k, v in batch.items()}, jax.random.key(0))
    return jax.block_until_ready(out)

  def torch_model(self) -> LlamaForCausalLM:
    """transformers Llama with our weights copied in (action rows appended to embedding and head)."""
    c = self.setup.model
    ref = LlamaForCausalLM(LlamaConfig(
        vocab_size=c.vocab_size + c.extra_vocab_size, hidden_size=c.d_model, intermediate_size=c.mlp_hidden_size,
        num_hidden_layers=c.num_layers, num_attention_heads=c.num_heads, num_key_value_heads=c.num_kv_heads,
        rope_theta=c.rope_theta, rms_norm_eps=c.rms_norm_eps, tie_word_embeddings=False, attention_bias=False,
        max_position_embeddings=c.max_sequence_length)).eval().float()
    m, n = self.model, c.num_layers
    weights = {"model.embed_tokens.weight": np.concatenate([m.text_embed[...], m.extra_embed[...]]),
               "lm_head.weight": np.concatenate([m.lm_head[...], m.extra_head[...]], axis=1).T,
               "model.norm.weight": m.final_norm.scale[...]}
    layers = m.layers
    for i in range(n):
      p = f"model.layers.{i}."
      weights[p + "input_layernorm.weight"] = layers.attn_norm.scale[...][i]
      weights[p + "post_attention_layernorm.weight"] = layers.ff_norm.scale[...][i]
      for ours, theirs in (("q_proj", "self_attn.q_proj"), ("k_proj", "self_attn.k_proj"),
                           ("v_proj", "self_attn.v_proj")):
        kernel = np.asarray(getattr(layers, ours).kernel[...][i])  # [d, heads, head_dim]
        weights[p + theirs + ".weight"] = kernel.reshape(c.d_model, -1).T
      weights[p + "self_attn.o_proj.weight"] = np.asarray(layers.attn_out.kernel[...][i]).reshape(-1, c.d_model).T
      weights[p + "mlp.gate_proj.weight"] = np.asarray(layers.ff_proj.kernel[...][i]).T
      weights[p + "mlp.up_proj.weight"] = np.asarray(layers.up_proj.kernel[...][i]).T
      weights[p + "mlp.down_proj.weight"] = np.asarray(layers.ff_out.kernel[...][i]).T
    state = {k: torch.tensor(np.asarray(v, np.float32)) for k, v in weights.items()}
    missing, unexpected = ref.load_state_dict(state, strict=False)
    assert not unexpected and all("rotary" in k for k in missing), (missing, unexpected)
    return ref


def transfer_counts(num: int, steps: int) -> list[int]:
  steps = max(1, min(steps, num))
  base, remainder = divmod(num, steps)
  return [base + (i < remainder) for i in range(steps)]


@torch.no_grad()
def torch_decode(ref: LlamaForCausalLM, setup: Setup, batch: dict, steps: int) -> tuple[np.ndarray, int]:
  """LLaDA generate()-style Python loop, action_priority with the fixed schedule, greedy; returns tokens, passes."""
  c, start = setup.model, setup.condition
  x = torch.from_numpy(batch["token_ids"]).long()
  action = torch.from_numpy(batch["action_mask"])[:, start:]
  reasoning = torch.from_numpy(batch["reasoning_mask"])[:, start:]
  x[:, start:][action | reasoning] = c.mask_token_id
  b, length = x.shape
  zeros = torch.zeros(b, 1, length, length)
  num_actions, num_reasoning = int(action[0].sum()), int(reasoning[0].sum())
  first = (steps * num_actions + (num_actions + num_reasoning) // 2) // (num_actions + num_reasoning)
  first = min(max(first, 1), max(steps - 1, 1))
  passes = 0
  for stage, stage_steps in ((action, first), (reasoning, max(steps - first, 1))):
    for count in transfer_counts(int(stage[0].sum()), stage_steps):
      logits = ref(input_ids=x, attention_mask=zeros, logits_to_keep=length - start).logits  # [b, T - I, V + N]
      passes += 1
      text = logits[..., :c.vocab_size].clone()
      text[..., c.mask_token_id] = -torch.inf
      text_p, text_x = torch.softmax(text, -1).max(-1)
      act_p, act_x = torch.softmax(logits[..., c.vocab_size:], -1).max(-1)
      proposal = torch.where(action, act_x + c.vocab_size, text_x)
      confidence = torch.where(action, act_p, text_p)
      candidates = stage & (x[:, start:] == c.mask_token_id)
      confidence = torch.where(candidates, confidence, -torch.inf)
      for j in range(b):
        chosen = torch.topk(confidence[j], k=count).indices
        x[j, start + chosen] = proposal[j, chosen]
  return x.numpy(), passes


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--repeats", type=int, default=3)
  parser.add_argument("--skip-torch", action="store_true")
  parser.add_argument("--only", type=int, nargs="+", choices=range(1, 6), metavar="N",
                      help="run only these sections (1 step cost, 2 passes, 3 prefix cache, 4 torch, 5 samples/s)")
  args = parser.parse_args()
  torch.set_num_threads(os.cpu_count() or 1)
  print(f"{os.cpu_count()} CPU cores (shared with other work), jax {jax.__version__}, torch {torch.__version__}")

  sections = set(args.only or range(1, 6)) - ({4} if args.skip_torch else set())
  steps = 16
  full = DecodeConfig(policy="action_priority", steps=steps)
  mid = Bench(mid_setup()) if sections & {1, 2, 4} else None
  tiny = Bench(tiny_setup()) if sections & {3, 4, 5} else None

  if 1 in sections:
    batch = make_batch(mid.setup, 4)
    tokens, mask = jnp.asarray(batch["token_ids"]), jnp.asarray(batch["attention_mask"])
    graphdef = mid.graphdef

    @jax.jit
    def looped_forward(state, tokens, mask):  # the bare forward inside a fori_loop: the loop's own cost
      def body(i, total):
        text, action = make_forward(graphdef, state, {"token_ids": tokens, "attention_mask": mask})(
            tokens.at[:, -1].set(i))
        return total + text.sum() + action.sum()  # every logit is used, so none of the head is dead code
      return jax.lax.fori_loop(0, steps, body, 0.0)

    def forwards():
      for _ in range(steps):
        out = mid.forward(mid.state, tokens, mask)
      return jax.block_until_ready(out)

    ratios, loop_ratios = [], []
    for _ in range(args.repeats + 4):  # per-round ratios: the load of other work drifts between rounds
      times, results = best_times({"decode": lambda: mid.run(full, batch), "forwards": forwards,
                                   "looped": lambda: jax.block_until_ready(looped_forward(mid.state, tokens, mask))},
                                  1)
      passes = int(results["decode"].total_steps.max())
      ratios.append(times["decode"] / passes / (times["forwards"] / steps))
      loop_ratios.append(times["looped"] / times["forwards"])
    print(f"\n[1] {mid.setup.name} (d {mid.setup.model.d_model}, {mid.setup.model.num_layers} layers, vocab "
          f"{mid.setup.model.vocab_size}+{mid.setup.model.extra_vocab_size}, T {mid.setup.length}), batch 4, "
          f"{passes} steps; last round: decode {times['decode'] * 1e3:.0f} ms, {steps} bare forwards "
          f"{times['forwards'] * 1e3:.0f} ms")
    print(f"    per-step cost decoder / bare jitted forward: median {np.median(ratios):.3f}x over {len(ratios)} rounds "
          f"(min {min(ratios):.3f}, max {max(ratios):.3f}); the bare forward inside a fori_loop alone: median "
          f"{np.median(loop_ratios):.3f}x")

  if 2 in sections:
    print(f"\n[2] forward passes until the trajectory is complete (batch 32, {steps} steps, 6 actions + 64 reasoning):")
    batch32 = make_batch(mid.setup, 32, seed=1)
    for bench, label in ((mid, "random weights"), (Bench(mid_setup(), text_head_scale=4.0), "text head x4")):
      for name, config in (("action_priority (proportional)", dataclasses.replace(full, action_steps=-1)),
                           ("action_priority (action_steps=3)", dataclasses.replace(full, action_steps=3)),
                           ("global_confidence", DecodeConfig(policy="global_confidence", steps=steps)),
                           ("semi_ar (block 32)", DecodeConfig(policy="semi_ar", steps=steps, block_length=32))):
        out = bench.run(config, batch32)
        to_plan = np.asarray(out.steps_to_trajectory)
        print(f"  {label:15s} {name:34s} mean {to_plan.mean():5.2f}  min {to_plan.min():2d}  max {to_plan.max():2d}"
              f"  of {int(np.asarray(out.total_steps).max())} total")

  if 3 in sections:
    long = Bench(mid_setup(condition=1000))
    batch = make_batch(long.setup, 2, seed=2)
    plan = DecodeConfig(policy="action_priority", steps=64, action_steps=6, plan_only=True)
    cached_plan = dataclasses.replace(plan, prefix_cache=True)
    times, results = best_times({"exact": lambda: long.run(plan, batch),
                                 "cached": lambda: long.run(cached_plan, batch)}, args.repeats)
    agree = float(np.mean(np.asarray(results["exact"].action_codes) == np.asarray(results["cached"].action_codes)))
    print(f"\n[3] prefix cache, {long.setup.name} (T {long.setup.length}), batch 2, plan-only, 6 action steps: "
          f"time-to-trajectory exact {times['exact'] * 1e3:.0f} ms, cached {times['cached'] * 1e3:.0f} ms, ratio "
          f"{times['cached'] / times['exact']:.3f}x; action-token agreement {agree:.1%}")
    tiny_batch = make_batch(tiny.setup, 64, seed=3)
    exact_cfg = DecodeConfig(policy="action_priority", steps=16)
    exact_out = tiny.run(exact_cfg, tiny_batch)
    target = tiny_batch["action_mask"] | tiny_batch["reasoning_mask"]
    for refresh in (False, True):
      cached_out = tiny.run(dataclasses.replace(exact_cfg, prefix_cache=True, prefix_cache_refresh=refresh), tiny_batch)
      same = np.asarray(exact_out.token_ids)[target] == np.asarray(cached_out.token_ids)[target]
      same_actions = np.asarray(exact_out.action_codes) == np.asarray(cached_out.action_codes)
      print(f"    full decode, {tiny.setup.name} (I {tiny.setup.condition}), batch 64, 16 steps, refresh {refresh}: "
            f"token agreement with the exact decode {same.mean():.1%} (actions {same_actions.mean():.1%})")

  if 4 in sections:
    print("\n[4] whole decode (action_priority, fixed, greedy) against a PyTorch LLaDA-style loop, same weights; "
          "torch at 1 and 2 threads, the speed-up against the faster:")
    for bench, steps_, size, repeats in ((tiny, 8, 1, args.repeats), (tiny, 8, 4, args.repeats),
                                         (tiny, 8, 16, args.repeats), (tiny, 8, 64, args.repeats), (mid, 16, 4, 2)):
      ref = bench.torch_model()
      batch = make_batch(bench.setup, size, seed=4)
      # The peer splits the steps between the stages in proportion to their targets (LLaDA's rule): so does ours
      # here (action_steps=-1); the default since issue 13 (action_steps=0) gives every action its own step.
      config = DecodeConfig(policy="action_priority", steps=steps_, action_steps=-1)
      fns = {"ours": lambda: bench.run(config, batch)}
      for threads in (1, 2):
        fns[f"torch x{threads}"] = (lambda t: lambda: (torch.set_num_threads(t),
                                                       torch_decode(ref, bench.setup, batch, steps_))[1])(threads)
      times, results = best_times(fns, repeats)
      torch_name = min((k for k in times if k != "ours"), key=times.get)
      theirs, passes = results[torch_name]
      agreement = np.mean(np.asarray(results["ours"].token_ids) == theirs)
      print(f"  {bench.setup.name:8s} batch {size:2d}, {passes} passes: ours {times['ours'] * 1e3:7.1f} ms, torch x1 "
            f"{times['torch x1'] * 1e3:7.1f} ms, torch x2 {times['torch x2'] * 1e3:7.1f} ms, speed-up "
            f"{times[torch_name] / times['ours']:.2f}x; token agreement {agreement:.1%}")
    torch.set_num_threads(os.cpu_count() or 1)

  if 5 in sections:
    print("\n[5] samples/s against batch size (tiny, action_priority, 8 steps, full output):")
    config = DecodeConfig(policy="action_priority", steps=8)
    for size in (1, 4, 16, 32, 64):
      batch = make_batch(tiny.setup, size, seed=5)
      seconds = best_times({"decode": lambda: tiny.run(config, batch)}, args.repeats)[0]["decode"]
      print(f"  batch {size:3d}: {seconds * 1e3:7.1f} ms/decode, {size / seconds:8.1f} samples/s")


if __name__ == "__main__":
  main()
